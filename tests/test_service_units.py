"""fts-guidance building blocks: modes, config, controller, neighbour table, streamer, the
request/status API (pure: no sockets), and the package boundary of the test doubles."""

from __future__ import annotations

import itertools
import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest

from guidance.errors import ConfigError
from guidance.law import FLAG_BRAKE, Neighbours, make_law
from guidance.params import LawParams
from guidance.sensing import SensingError
from guidance.service import api, modes
from guidance.service.config import eps_s_warnings, load_service_config
from guidance.service.controller import FLAG_INACTIVE, FLAG_RESTARTED, Controller
from guidance.service.envelope import Limits
from guidance.service.link import TYPE_MASK_VEL_ACCEL, LocalSetpoint, PositionSample
from guidance.service.neighbours import NeighbourTable, StaleRule
from guidance.service.service import Service, State
from guidance.service.streamer import Streamer
from guidance.testing.fakelink import FakeLink
from guidance.testing.memorybus import MemoryBus, MemoryHub
from guidance.wire import NeighbourState
from tests.helpers import wait_for

EXAMPLE = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
LAW = make_law(LawParams(w_av=(0.0, 0.0), delta_w=0.5))


def no_neighbours(r: tuple[float, float]) -> tuple[Neighbours, bool]:
    return Neighbours.empty(1), False


# --- modes ---------------------------------------------------------------------------------


def test_px4_mode_numbers() -> None:
    assert modes.engage_mode("px4") == 6 << 16  # OFFBOARD
    assert modes.hold_mode("px4") == (4 << 16) | (3 << 24)  # AUTO.LOITER
    assert modes.mode_name("px4", modes.hold_mode("px4")) == "AUTO.LOITER"
    assert modes.is_engaged("px4", 6 << 16)
    assert not modes.is_engaged("px4", (4 << 16) | (5 << 24))  # AUTO.RTL
    assert modes.do_set_mode_params("px4", modes.hold_mode("px4")) == (1.0, 4.0, 3.0)


def test_ardupilot_mode_numbers() -> None:
    assert modes.engage_mode("ardupilot") == 4  # GUIDED
    assert modes.hold_mode("ardupilot") == 17  # BRAKE
    assert modes.hold_mode("ardupilot", "loiter") == 5
    assert modes.do_set_mode_params("ardupilot", 4) == (1.0, 4.0, 0.0)


# --- config --------------------------------------------------------------------------------


def test_example_config_loads() -> None:
    cfg, _ = load_service_config(EXAMPLE)
    assert cfg.fleet.name == "demo" and len(cfg.vehicles) == 4
    assert cfg.vehicle("v3").origin_offset_m == (0.0, 0.0, 0.0)
    assert cfg.position_hz == cfg.law.control_rate_hz


def test_unknown_key_names_file_and_line(tmp_path: Path) -> None:
    text = EXAMPLE.read_text().replace("  stale_s: 0.3", "  stale_sec: 0.3")
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_service_config(p)
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "stale_sec" in t)
    assert "neighbours.stale_sec" in str(ei.value) and f"bad.yaml:{line}" in str(ei.value)
    assert "did you mean 'stale_s'" in str(ei.value)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("fleet.name=a/b", "fleet.name"),
        ("timeouts.sample_s=-1", "timeouts.sample_s"),
        ("sensing.pos_bound_m=9", "sensing.pos_bound_m"),
        ("law.d_s=2", "law.d_s"),
        ("vehicles=[]", "vehicles"),
        ("rates.setpoint_hz=fast", "rates.setpoint_hz"),
    ],
)
def test_bad_values_are_config_errors(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_service_config(EXAMPLE, [override])
    assert ei.value.key.startswith(key)


def test_goal_outside_geofence_in_config_refused() -> None:
    with pytest.raises(ConfigError, match="geofence"):
        load_service_config(EXAMPLE, ["fleet.geofence.north_max_m=100"])


def test_eps_s_check_warns_when_latency_not_covered() -> None:
    cfg, w = load_service_config(EXAMPLE)
    assert eps_s_warnings(cfg) == [] and not any("eps_s" in x for x in w)
    cfg, w = load_service_config(EXAMPLE, ["neighbours.latency_s=0.5"])
    assert any("does not cover" in x for x in w)


# --- controller ----------------------------------------------------------------------------


def make_controller(**kw: object) -> Controller:
    args: dict[str, object] = {
        "goal_m": (50.0, 0.0),
        "offset_ned_m": (100.0, -20.0, -2.0),
        "down_target_fleet_m": -20.0,
    }
    args.update(kw)
    return Controller(LAW, **args)  # type: ignore[arg-type]


def test_frames_and_altitude_hold() -> None:
    c = make_controller()
    r = c.tick(PositionSample(1000, -100.0, 20.0, -10.0), no_neighbours, active=True)
    assert r is not None and r.flags & FLAG_RESTARTED
    assert r.y_m == (0.0, 0.0) and r.down_m == -12.0  # fleet = local + offset
    # band at fleet down -20 is local down -18; local down is -10: climb (v_down < 0), clipped
    assert r.setpoint.vel_ned_mps[2] == -2.0
    assert c.vertical_mps(-18.5) == pytest.approx(0.5)  # 0.5 m above the band: descend


def test_duplicate_out_of_order_gap_and_reboot() -> None:
    c = make_controller()
    assert c.tick(PositionSample(1000, 0, 0, -18), no_neighbours, True) is not None
    assert c.tick(PositionSample(1020, 0, 0, -18), no_neighbours, True).dt_s == 0.02  # type: ignore[union-attr]
    assert c.tick(PositionSample(1020, 0, 0, -18), no_neighbours, True) is None
    assert c.tick(PositionSample(1010, 0, 0, -18), no_neighbours, True) is None
    assert c.tick(PositionSample(1040, math.nan, 0, -18), no_neighbours, True) is None
    r = c.tick(PositionSample(3000, 0, 0, -18), no_neighbours, True)  # 1.96 s gap > 0.5 s
    assert r is not None and r.flags & FLAG_RESTARTED
    r = c.tick(PositionSample(100, 0, 0, -18), no_neighbours, True)  # clock went back 2.9 s
    assert r is None or r.flags & FLAG_RESTARTED
    assert c.counters["duplicate"] == 1 and c.counters["out_of_order"] >= 1
    assert c.counters["nonfinite_sample"] == 1 and c.counters["gap_restart"] == 1


def test_inactive_streams_zero_velocity_and_observer_sees_no_command() -> None:
    c = make_controller(offset_ned_m=(0.0, 0.0, 0.0))
    for k in range(20):
        r = c.tick(PositionSample(1000 + 20 * k, 0.0, 0.0, -20.0), no_neighbours, active=False)
        assert r is not None
        assert r.setpoint.vel_ned_mps == (0.0, 0.0, 0.0) and r.flags & FLAG_INACTIVE
    assert r.u_hat_mps == (0.0, 0.0)


def test_active_heads_to_goal_and_setpoint_is_continuous() -> None:
    """Velocity setpoint u_hat + w_av starts at 0 (u_hat(0) = 0) and grows by <= a_max dt."""
    c = make_controller(offset_ned_m=(0.0, 0.0, 0.0))
    prev = 0.0
    pos = 0.0
    for k in range(100):
        r = c.tick(PositionSample(1000 + 20 * k, pos, 0.0, -20.0), no_neighbours, active=True)
        assert r is not None
        vn = r.setpoint.vel_ned_mps[0]
        assert abs(vn - prev) <= LAW.params.accel_max * 0.02 + 1e-9
        prev = vn
        pos += 0.02 * vn
    assert prev > 2.0  # heading north to the goal at 50 m


def test_brake_ramps_down_through_the_law() -> None:
    c = make_controller(offset_ned_m=(0.0, 0.0, 0.0))
    pos, v = 0.0, 0.0
    for k in range(150):
        r = c.tick(PositionSample(1000 + 20 * k, pos, 0.0, -20.0), no_neighbours, True)
        assert r is not None
        v = r.setpoint.vel_ned_mps[0]
        pos += 0.02 * v
    speeds = []
    for k in range(150, 400):
        r = c.tick(PositionSample(1000 + 20 * k, pos, 0.0, -20.0), no_neighbours, True, brake=True)
        assert r is not None and r.flags & FLAG_BRAKE
        speeds.append(r.setpoint.vel_ned_mps[0])
        pos += 0.02 * speeds[-1]
    assert speeds[0] > 1.0 and abs(speeds[-1]) < 0.1
    assert all(
        abs(b - a) <= LAW.params.accel_max * 0.02 + 1e-6 for a, b in itertools.pairwise(speeds)
    )


# --- neighbour table -----------------------------------------------------------------------


def state(vid: str, seq: int, stamp: float, n: float, e: float, vn: float = 0.0) -> bytes:
    return NeighbourState(vid, 0, seq, stamp, n, e, -20.0, vn, 0.0).encode()


def test_latest_wins_own_dropped_malformed_counted() -> None:
    t = NeighbourTable("me", 101.5, StaleRule())
    t.offer(state("a", 2, 10.0, 5.0, 0.0), 10.0)
    t.offer(state("a", 1, 9.9, 50.0, 0.0), 10.0)  # older: dropped
    t.offer(state("me", 1, 10.0, 1.0, 0.0), 10.0)
    for junk in (b"", b"\x01" * 5, state("b", 1, 10.0, 0, 0)[:-1] + b"\xff", b"\x09" + b"\0" * 60):
        t.offer(junk, 10.0)
    snap = t.snapshot((0.0, 0.0), 10.0)
    assert snap.ids == ("a",) and snap.neighbours.pos_m[0, 0, 0] == 5.0
    assert t.counters["old"] == 1 and t.counters["own"] == 1 and t.counters["rejected"] == 4


def test_range_gate() -> None:
    t = NeighbourTable("me", 30.0, StaleRule())
    t.offer(state("near", 1, 10.0, 29.0, 0.0), 10.0)
    t.offer(state("far", 1, 10.0, 31.0, 0.0), 10.0)
    snap = t.snapshot((0.0, 0.0), 10.0)
    assert snap.ids == ("near",) and snap.nearest_id == "near"


def test_staleness_rule_phases() -> None:
    rule = StaleRule(stale_s=0.3, hold_s=2.0, forget_s=10.0, max_speed_mps=10.0)
    t = NeighbourTable("me", 100.0, rule)
    t.offer(state("a", 1, 0.0, 50.0, 0.0, vn=-1.0), 0.0)
    fresh = t.snapshot((0.0, 0.0), 0.2)  # extrapolated with its velocity
    assert fresh.neighbours.pos_m[0, 0, 0] == pytest.approx(49.8) and fresh.n_stale == 0
    stale = t.snapshot((0.0, 0.0), 1.3)  # moved toward us by (1.3 - 0.3) x 10 m
    assert stale.neighbours.pos_m[0, 0, 0] == pytest.approx(50.0 - 1.3 - 10.0)
    assert stale.n_stale == 1 and not stale.lost_near
    lost = t.snapshot((0.0, 0.0), 3.0)  # beyond hold_s, could be within R_c: brake
    assert lost.lost_near == ("a",) and lost.ids == ()
    far = t.snapshot((500.0, 0.0), 3.0)  # 450 m away, at most 30 m closer: ignored
    assert far.lost_near == ()
    gone = t.snapshot((0.0, 0.0), 11.0)
    assert gone.lost_near == () and t.counters["forgotten"] == 1 and gone.n_known == 1
    assert t.snapshot((0.0, 0.0), 11.0).n_known == 0


def test_injected_error_is_bounded() -> None:
    err = SensingError("uniform", 2.0, 1.0, 1, 0, seed=3)
    t = NeighbourTable("me", 100.0, StaleRule(), err)
    for k in range(5):
        t.offer(state(f"v{k}", 1, 0.0, 10.0 * k + 5, 0.0), 0.0)
    for _ in range(50):
        snap = t.snapshot((0.0, 0.0), 0.0)
        truth = np.array([[10.0 * int(v[1:]) + 5, 0.0] for v in snap.ids])
        assert np.all(np.linalg.norm(snap.neighbours.pos_m[0] - truth, axis=1) <= 2.0 + 1e-12)
        assert np.all(np.linalg.norm(snap.neighbours.vel_mps[0], axis=1) <= 1.0 + 1e-12)


# --- streamer ------------------------------------------------------------------------------


def test_streamer_resends_then_brakes_when_stale() -> None:
    link = FakeLink()
    lim = Limits(speed_mps=20.0, accel_mps2=12.0, vz_mps=2.0, down_target_m=0.0, band_m=5.0)
    s = Streamer(link, rate_hz=50.0, stale_s=0.1, heartbeat_hz=10.0, limits=lim)
    before = set(threading.enumerate())
    s.start()
    (thread,) = (t for t in set(threading.enumerate()) - before if t.name == "setpoint-streamer")
    try:
        sp = LocalSetpoint((1.0, 2.0, 0.0), (0.1, 0.0, 0.0), TYPE_MASK_VEL_ACCEL)
        assert not s.submit(sp)  # not streaming yet: kept, not sent
        s.resume()
        wait_for(lambda: len(link.sent_of("setpoint")) >= 3, 5.0, "3 setpoints sent")
        assert link.sent_of("setpoint")[0] == sp
        wait_for(lambda: s.counters["stale_brake"] > 0, 5.0, "a stale brake")
        last = link.sent_of("setpoint")[-1]
        assert last.vel_ned_mps == (0.0, 0.0, 0.0) and last.acc_ned_mps2 == (0.0, 0.0, 0.0)
        s.pause()
        n = len(link.sent_of("setpoint"))
        # the heartbeat goes on
        wait_for(lambda: len(link.sent_of("heartbeat")) >= 3, 5.0, "3 heartbeats")
        assert len(link.sent_of("setpoint")) == n
        link.fail_sends = True  # a failing link is counted, the thread lives on
        s.resume()
        wait_for(lambda: s.counters["send_error"] > 0, 5.0, "a send error counted")
    finally:
        s.stop()
    assert not thread.is_alive()  # stop() ends the thread


# --- the request/status API (pure) ----------------------------------------------------------


@pytest.fixture
def goals() -> api.Goals:
    cfg, _ = load_service_config(EXAMPLE, ["records.dir=''"])
    return api.Goals(cfg, "v0")


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"north_m": NaN, "east_m": 0}', "not finite"),
        (b'{"north_m": 1e400, "east_m": 0}', "not finite"),
        (b'{"north_m": 5000, "east_m": 0}', "outside the geofence"),
        (b'{"north_m": 1}', "bad request"),
        (b"not json", "bad request"),
        (b"[1, 2]", "bad request"),
    ],
)
def test_bad_goals_refused_with_reason(goals: api.Goals, payload: bytes, reason: str) -> None:
    reply, changed = goals.request(payload)
    ack = json.loads(reply.encode())
    assert ack["accepted"] is False and reason in ack["reason"] and not changed
    assert goals.goal_m == (250.0, 0.0) and goals.counters["goal_refused"] == 1


def test_goal_spacing_warns_or_refuses(goals: api.Goals) -> None:
    reply, changed = goals.request(b'{"north_m": 10, "east_m": 240}')
    assert reply.accepted and changed and "Assumption 3" in reply.reason  # near v1's goal: warn
    assert goals.goal_m == (10.0, 240.0)
    assert json.loads(goals.announcement()) == {"north_m": 10.0, "east_m": 240.0}
    cfg, _ = load_service_config(EXAMPLE, ["fleet.strict_goal_spacing=true", "records.dir=''"])
    strict = api.Goals(cfg, "v0")
    reply, changed = strict.request(b'{"north_m": 10, "east_m": 240}')
    assert not reply.accepted and not changed and "v1" in reply.reason


def test_goal_announcements_update_spacing(goals: api.Goals) -> None:
    goals.on_announcement("fts/demo/goal/v9", b'{"north_m": 100, "east_m": 100}')
    goals.on_announcement("fts/demo/goal/v8", b"garbage")
    goals.on_announcement("fts/demo/goal/v0", b'{"north_m": 1, "east_m": 1}')  # our own: ignored
    assert goals.other_goals["v9"] == (100.0, 100.0) and "v0" not in goals.other_goals
    assert goals.counters["goal_announcement_rejected"] == 1
    reply, _ = goals.request(b'{"north_m": 110, "east_m": 100}')
    assert reply.accepted and "v9" in reply.reason  # the announced goal counts for Assumption 3


@pytest.mark.parametrize(
    ("payload", "accepted", "cmd", "reason"),
    [
        (b'{"cmd": "engage"}', True, "engage", "queued"),
        (b'{"cmd": "reset_stats"}', True, "reset_stats", "done"),
        (b'{"cmd": "land"}', False, None, "unknown cmd 'land'"),
        (b'{"command": "engage"}', False, None, "bad request"),
        (b"{", False, None, "bad request"),
    ],
)
def test_command_requests(payload: bytes, accepted: bool, cmd: str | None, reason: str) -> None:
    reply, action = api.command_request(payload)
    assert (reply.accepted, action) == (accepted, cmd) and reason in reply.reason


def test_status_is_json_before_any_sample() -> None:
    cfg, _ = load_service_config(EXAMPLE, ["records.dir=''"])
    svc = Service(cfg, "v0", FakeLink(), MemoryBus(MemoryHub()), law=LAW)
    st = json.loads(json.dumps(svc.status(), allow_nan=False))
    assert st["id"] == "v0" and st["position"] is None and st["goal"]["north_m"] == 250.0
    assert st["state"] == State.SETUP.value == "setup" and st["active"] is False
    assert st["loop_latency_us"] is None and st["link_age_s"]["heartbeat"] is None


def test_percentiles() -> None:
    p = api.percentiles([float(x) for x in range(100, 0, -1)])
    assert p == {"p50": 51.0, "p99": 100.0, "max": 100.0, "n": 100}


# --- records -------------------------------------------------------------------------------


def test_records_merge_into_a_run_the_plotting_code_reads(tmp_path: Path) -> None:
    from guidance.service.records import RunRecord
    from sim_bridge.figures import fig_min_distance, load_run
    from sim_bridge.journals import to_run_dir

    paths = []
    for i, east in enumerate((0.0, 10.0)):
        c = make_controller(offset_ned_m=(0.0, east, 0.0), goal_m=(30.0, east))
        rec = RunRecord(tmp_path / f"v{i}-run.csv")
        for k in range(200):
            r = c.tick(PositionSample(1000 + 20 * k, 0.1 * k, 0.0, -20.0), no_neighbours, True)
            assert r is not None
            rec.write(r, 1000.0 + 0.02 * k + 0.01 * i, True, c.goal_m)
        rec.close()
        paths.append(rec.path)
    out = to_run_dir(paths, tmp_path / "run", d_m=1.0)
    run = load_run(out)
    tr = run.traj
    assert tr.source == "fts-guidance" and not tr.positions_true
    assert tr.agent_ids == ("v0", "v1") and tr.pos_a_m.shape[1:] == (2, 2)
    assert np.allclose(tr.goals_m, [[30.0, 0.0], [30.0, 10.0]])
    assert np.allclose(tr.min_sep_m, 10.0, atol=0.05)
    assert tr.u_hat_mps is not None and np.isfinite(tr.u_hat_mps).all()
    assert tr.u_true_mps is None  # no simulator: no truth, and the record says so
    png = fig_min_distance(run, tmp_path / "min.png")
    assert png.stat().st_size > 1000


# --- bus: polled subscriptions ---------------------------------------------------------------


def test_zenoh_polled_subscription_waits_for_poll() -> None:
    """A polled subscription runs its handler only in poll(), in the caller's thread; the
    callback kind runs in Zenoh's. Two real sessions on loopback, scouting off."""
    import socket

    from guidance.service.bus import ZenohBus
    from guidance.zenoh_session import ZenohConfig

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    a = ZenohBus(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    b = ZenohBus(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        got: list[tuple[str, bytes, str]] = []
        pushed = threading.Event()

        def on_batch(keys: list[str], payloads: list[bytes]) -> None:
            name = threading.current_thread().name
            got.extend((k, p, name) for k, p in zip(keys, payloads, strict=True))

        a.subscribe_polled("t/polled/*", on_batch)
        a.subscribe("t/pushed/*", lambda k, p: pushed.set())

        def link_up() -> bool:
            b.publish("t/pushed/x", b"1")
            return pushed.wait(0.1)

        wait_for(link_up, 10.0, "the sessions to connect", every_s=0.0)
        for i in range(5):
            b.publish("t/polled/x", bytes([i]))
        assert got == []  # nothing ran on arrival
        n = [0]

        def polled_five() -> bool:
            n[0] += a.poll()
            return n[0] >= 5

        wait_for(polled_five, 10.0, "5 samples handled by poll()")
        assert n[0] == 5 and [p for _, p, _ in got] == [bytes([i]) for i in range(5)]
        assert {t for _, _, t in got} == {threading.current_thread().name}
        assert a.poll() == 0
    finally:
        b.close()
        a.close()
