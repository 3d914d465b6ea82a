"""fts-sim firmware logic on the in-memory transport with a manual clock (no sockets, no sleeps):
failsafe timings, setpoint rules per dialect, faults, frames, records."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from guidance.geo import GeoPoint, geodetic_to_ned
from sim_bridge.mavsim.config import LinkFaults, SimConfig, VehicleFaults
from sim_bridge.mavsim.server import SimServer, builtin_world
from sim_bridge.metrics import REQUIRED_KEYS
from sim_bridge.obstacles import ObstacleSpec
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec

from .mavsim_helpers import VEL_ACC_YAWRATE, VEL_ONLY, VEL_XY_ALT

NAN = float("nan")
ACC_ONLY = 0b0000_1100_0011_1111  # position and velocity ignored, yaw, yaw rate ignored
POS_ONLY = 0b0000_1101_1111_1000


class MemSim:
    """A SimServer on MemoryLinks, stepped by hand; client-side codec for injected packets."""

    def __init__(
        self, n: int = 1, record_dir: Path | None = None, world: Scenario | None = None, **kw: Any
    ) -> None:
        kw.setdefault("ekf_delay_s", 0.0)
        self.s = SimServer(
            world or builtin_world(n, calm=True), SimConfig(**kw), record_dir, transport="memory"
        )
        self.s.open()
        self.cli = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.s.step()

    def v(self, i: int = 0) -> Any:
        return self.s.vehicles[i]

    def inject(self, i: int, msg: Any, link: int = 0) -> None:
        self.s.vehicles[i].links[link].inject(msg.pack(self.cli), self.s.t_s)

    def cmd(self, i: int, command: int, *p: float, sysid: int | None = None) -> int:
        q = [*p, *([0.0] * (7 - len(p)))]
        self.inject(i, self.cli.command_long_encode(sysid or 1 + i, 1, command, 0, *q))
        acks = [m for m in self.out(i) if m.get_type() == "COMMAND_ACK" and m.command == command]
        assert acks, f"no COMMAND_ACK for {command}"
        return int(acks[-1].result)

    def sp(
        self,
        i: int,
        mask: int,
        frame: int = 1,
        pos: tuple[float, float, float] = (NAN, NAN, NAN),
        vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
        acc: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw: float = 0.0,
        yaw_rate: float = 0.0,
    ) -> None:
        self.inject(
            i,
            self.cli.set_position_target_local_ned_encode(
                0, 1 + i, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate
            ),
        )

    def out(self, i: int = 0, link: int = 0) -> list[Any]:
        return self.s.vehicles[i].links[link].sent_messages()

    def run(self, seconds: float, every: float | None = None, each: Any = None) -> None:
        n = round(seconds / self.s.dt_s)
        k_every = None if every is None else max(1, round(every / self.s.dt_s))
        for k in range(n):
            if k_every is not None and k % k_every == 0:
                each()
            self.s.step()

    def close(self) -> None:
        self.s.close()


@pytest.fixture
def ap() -> Any:
    m = MemSim(dialect="ardupilot", plant="autopilot")
    yield m
    m.close()


def airborne_guided(m: MemSim, alt_m: float = 5.0) -> None:
    assert m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
    assert m.cmd(0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert m.cmd(0, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m) == 0
    m.run(8.0)
    assert m.v().behaviour == "hold" and abs(m.v().z_m + alt_m) < 0.2


def test_ardupilot_guid_timeout_keeps_velocity_then_brakes_and_holds_facing_travel(
    ap: MemSim,
) -> None:
    airborne_guided(ap)
    v = ap.v()
    ap.sp(0, VEL_ONLY | 1024 | 2048, vel=(0.0, 3.0, 0.0))  # east, yaw and yaw rate ignored
    ap.run(2.9)
    assert v.vel_ne[1] == pytest.approx(3.0, abs=0.1)
    assert v.heading_rad == pytest.approx(math.pi / 2, abs=0.05)  # faces the direction of travel
    assert v.stats["guid_timeout"] == 0
    ap.run(0.3)  # GUID_TIMEOUT 3 s passed: braking at WPNAV_ACCEL
    assert v.stats["guid_timeout"] == 1
    assert 2.0 < v.vel_ne[1] < 3.0
    ap.run(3.0)
    assert math.hypot(*v.vel_ne) < 0.2 and v.behaviour == "hold"
    e0 = v.pos_ne[1]
    ap.run(2.0)
    assert abs(v.pos_ne[1] - e0) < 0.3  # holds
    hb = [m for m in ap.out() if m.get_type() == "HEARTBEAT"][-1]
    assert mavutil.mode_string_v10(hb) == "GUIDED"


def test_ardupilot_masks_vector_bits_frames_force(ap: MemSim) -> None:
    airborne_guided(ap)
    v = ap.v()
    ap.sp(0, VEL_ACC_YAWRATE, vel=(1.0, 0.0, 0.0))  # 1031 on 4.5: velocity + acceleration
    ap.sp(0, ACC_ONLY, acc=(0.5, 0.0, 0.0))  # acceleration alone (4.1+)
    ap.sp(0, POS_ONLY, pos=(10.0, 0.0, -5.0))  # position
    assert v.stats["sp_accepted"] == 3
    # Only VX_IGNORE set of the velocity bits: the whole velocity vector is ignored -> nothing left.
    ap.sp(0, 0b0000_1101_1100_1111 | 8, vel=(1.0, 1.0, 0.0))
    assert v.stats["sp_stop_invalid"] == 1
    ap.sp(0, VEL_ACC_YAWRATE | 512, vel=(1.0, 0.0, 0.0))  # force with acceleration: dropped
    assert v.stats["sp_dropped_force"] == 1
    ap.sp(
        0, POS_ONLY, frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED, pos=(2.0, 0.0, 0.0)
    )  # offset: fine
    assert v.stats["sp_accepted"] == 4
    assert v.sp is not None and v.sp.pos_ne is not None
    assert v.sp.pos_ne[0] == pytest.approx(v.pos_ne[0] + 2.0)
    ap.sp(0, POS_ONLY, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, pos=(2.0, 0.0, 0.0))
    assert v.stats["sp_dropped_frame"] == 1


def test_ardupilot_old_firmware_refuses_velocity_acceleration() -> None:
    m = MemSim(dialect="ardupilot", plant="autopilot", ardupilot_version="4.0.7")
    try:
        airborne_guided(m)
        m.sp(0, VEL_ONLY, vel=(2.0, 0.0, 0.0))
        m.run(1.5)
        assert m.v().vel_ne[0] > 1.5
        m.sp(0, VEL_ACC_YAWRATE, vel=(-2.0, 0.0, 0.0), acc=(-1.0, 0.0, 0.0))
        m.run(3.0)
        assert m.v().stats["sp_stop_invalid"] == 1
        assert abs(m.v().vel_ne[0]) < 0.3  # stopped (mode_guided.init): the command never applied
    finally:
        m.close()


def test_ardupilot_streams_nothing_until_asked_and_announces_origin_once() -> None:
    m = MemSim(dialect="ardupilot", ekf_delay_s=0.5)
    try:
        m.run(3.0)
        kinds = [x.get_type() for x in m.out()]
        assert set(kinds) == {"HEARTBEAT", "GPS_GLOBAL_ORIGIN", "HOME_POSITION"}
        assert kinds.count("GPS_GLOBAL_ORIGIN") == 1 and 2 <= kinds.count("HEARTBEAT") <= 4
        lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        assert m.cmd(0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e6 / 25.0) == 0
        m.out()
        m.run(2.0)
        assert sum(x.get_type() == "LOCAL_POSITION_NED" for x in m.out()) == pytest.approx(
            50, abs=1
        )
        assert all(x.get_type() != "LOCAL_POSITION_NED" for x in m.out(0, 1))  # per link
        # REQUEST_DATA_STREAM (legacy groups): POSITION at 10 Hz on the GCS link.
        m.inject(0, m.cli.request_data_stream_encode(1, 1, 6, 10, 1), link=1)
        m.run(1.0)
        kinds = [x.get_type() for x in m.out(0, 1)]
        assert kinds.count("GLOBAL_POSITION_INT") == pytest.approx(10, abs=1)
    finally:
        m.close()


@pytest.mark.parametrize(("action", "mode"), [("rtl", "RTL"), ("hold", "LOITER"), ("land", "LAND")])
def test_px4_offboard_loss_action(action: str, mode: str) -> None:
    m = MemSim(dialect="px4", px4_offboard_loss_action=action)
    try:
        climb = lambda: m.sp(0, VEL_XY_ALT, pos=(NAN, NAN, -8.0), vel=(1.0, 0.0, 0.0))  # noqa: E731
        m.run(0.5, 0.05, climb)
        assert m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert m.cmd(0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        m.run(6.0, 0.05, climb)
        v = m.v()
        assert v.mode == "OFFBOARD" and v.z_m < -6.0
        m.run(0.9)
        assert v.mode == "OFFBOARD"  # within COM_OF_LOSS_T
        m.run(0.2)
        assert v.mode == mode and v.stats["offboard_lost"] == 1
        z = v.z_m
        m.run(3.0)
        if action == "rtl":
            assert v.z_m < z - 3.0  # climbs towards RTL_RETURN_ALT
        elif action == "hold":
            assert abs(v.z_m - z) < 0.5
        else:
            assert v.z_m > z + 2.0
    finally:
        m.close()


def test_px4_offboard_needs_more_than_2hz() -> None:
    m = MemSim(dialect="px4")
    try:
        hover = lambda: m.sp(0, VEL_ONLY)  # noqa: E731
        m.run(2.0, 1.0, hover)  # 1 Hz stream
        m.run(0.4)
        assert (
            m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        )
        m.run(1.5, 0.2, hover)  # 5 Hz
        assert m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_ACCEPTED
        # SET_MODE (message 11) with PX4's encoding.
        m.inject(0, m.cli.set_mode_encode(1, 1, (4 << 16) | (3 << 24)))
        assert m.v().mode == "LOITER"
    finally:
        m.close()


def test_px4_masks_accepted_and_rejected() -> None:
    m = MemSim(dialect="px4")
    try:
        v = m.v()
        m.sp(0, ACC_ONLY, acc=(1.0, 0.0, 0.0))
        m.sp(0, POS_ONLY, pos=(1.0, 2.0, -3.0))
        m.sp(0, VEL_ONLY, vel=(1.0, 0.0, 0.0))
        assert v.stats["sp_accepted"] == 3
        m.sp(0, 0xFFF & ~512)  # everything ignored: not a setpoint at all
        assert v.stats["sp_rejected_empty"] == 1
        m.sp(0, POS_ONLY, pos=(1.0, NAN, -3.0))  # x without y: pairs required
        assert v.stats["sp_ignored_invalid"] == 1
        m.sp(0, POS_ONLY, frame=9, pos=(1.0, 2.0, -3.0))  # BODY_OFFSET_NED
        assert v.stats["sp_rejected_frame"] == 1
    finally:
        m.close()


def test_faults_nan_glitch_loss_blackout_delay() -> None:
    faults = {
        "0": VehicleFaults(glitches=((1.0, 2.0, 30.0, -5.0),), nan_windows=((3.0, 3.5),)),
        "1": VehicleFaults(link=LinkFaults(loss_out=1.0)),
        "2": VehicleFaults(link=LinkFaults(blackouts=((0.0, 2.0),))),
        "3": VehicleFaults(link=LinkFaults(delay_s=0.25)),
    }
    m = MemSim(4, dialect="px4", faults=faults)
    try:
        m.run(4.0)
        lp = [x for x in m.out(0) if x.get_type() == "LOCAL_POSITION_NED"]
        t_ms = np.array([x.time_boot_ms for x in lp]) / 1000.0
        xs = np.array([x.x for x in lp])
        ys = np.array([x.y for x in lp])
        glitch = (t_ms >= 1.0) & (t_ms < 2.0)
        nan = (t_ms >= 3.0) & (t_ms < 3.5)
        assert np.all(np.isnan(xs[nan]))
        assert np.allclose(xs[glitch], 30.0, atol=1e-6) and np.allclose(ys[glitch], -5.0, atol=1e-6)
        assert np.allclose(xs[~glitch & ~nan], 0.0, atol=1e-6)
        assert m.v(0).stats["nan_injected"] == nan.sum()
        assert m.out(1) == [] and m.v(1).links[0].stats["out_lost"] > 100
        out2 = [x for x in m.out(2) if x.get_type() == "LOCAL_POSITION_NED"]
        assert min(x.time_boot_ms for x in out2) >= 2000  # nothing during the blackout
        assert m.v(2).links[0].stats["out_blackout"] > 100
        # Commands during a blackout are not heard.
        m2 = MemSim(
            dialect="px4", faults={"0": VehicleFaults(link=LinkFaults(blackouts=((0.0, 5.0),)))}
        )
        m2.inject(0, m2.cli.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert not m2.v().armed and m2.v().links[0].stats["in_blackout"] == 1
        m2.close()
        # Delay: what leaves the link by time t was stamped at t - 0.25 s at the latest.
        last = max(x.time_boot_ms for x in m.out(3) if x.get_type() == "LOCAL_POSITION_NED")
        assert (m.s.t_s - 0.25) * 1000 - 40 <= last <= (m.s.t_s - 0.25) * 1000 + 1
        assert m.v(3).links[0].next_release_s() is not None
    finally:
        m.close()


def test_each_vehicle_has_its_own_origin_and_geo_gives_the_fleet_frame() -> None:
    m = MemSim(3, dialect="px4")
    try:
        m.run(1.0)
        o = m.s.origin
        for i, _v in enumerate(m.s.vehicles):
            msgs = m.out(i)
            lp = [x for x in msgs if x.get_type() == "LOCAL_POSITION_NED"][-1]
            org = [x for x in msgs if x.get_type() == "GPS_GLOBAL_ORIGIN"][-1]
            assert abs(lp.x) < 1e-6 and abs(lp.y) < 1e-6  # at its own home
            home = GeoPoint(org.latitude * 1e-7, org.longitude * 1e-7, org.altitude * 1e-3)
            n, e, _ = geodetic_to_ned(home, o)
            assert (n + lp.x, e + lp.y) == pytest.approx(m.s.world.agents[i].start, abs=0.02)
        homes = {(round(v.home.lat_deg, 7), round(v.home.lon_deg, 7)) for v in m.s.vehicles}
        assert len(homes) == 3
    finally:
        m.close()


def test_records_and_metrics(tmp_path: Path) -> None:
    sc = Scenario(
        name="mem",
        duration_s=60.0,
        agents=(
            AgentSpec("a", (0.0, 0.0), (0.0, 0.0), 5.0),
            AgentSpec("b", (50.0, 0.0), (60.0, 0.0), 5.0),
        ),
        obstacles=(ObstacleSpec("o", "constant", (20.0, 20.0), (0.0, -1.0)),),
        sensing=SensingSpec(model="none"),
        hold_s=1.0,
    )
    m = MemSim(world=sc, record_dir=tmp_path, dialect="px4")
    m.run(3.0)
    m.close()
    met = json.loads((tmp_path / "metrics.json").read_text())
    assert all(k in met for k in REQUIRED_KEYS)
    assert met["n_class_a"] == 2 and met["n_class_b"] == 1
    assert met["reached"] == [True, False]
    assert met["min_separation_aa_m"] == pytest.approx(50.0)
    # obstacle from (20, 20) south at 1 m/s for 3 s: nearest to a at 20 * sqrt(2) - ...
    z = np.load(tmp_path / "trajectories.npz")
    assert z["pos_a_m"].shape[1:] == (2, 2) and z["pos_b_m"].shape[1:] == (1, 2)
    assert z["pos_b_m"][-1, 0] == pytest.approx((20.0, 20.0 - 2.98), abs=0.05)
    assert met["min_separation_ab_m"] == pytest.approx(float(np.hypot(20.0, 20.0 - 2.98)), abs=0.05)


def test_timesync_command_int_and_message_interval_query() -> None:
    m = MemSim(dialect="px4")
    try:
        m.out()
        m.inject(0, m.cli.timesync_encode(0, 123456789))
        ts = [x for x in m.out() if x.get_type() == "TIMESYNC" and x.ts1 == 123456789]
        assert ts and ts[0].tc1 > 0
        lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        m.inject(
            0,
            m.cli.command_int_encode(
                1, 1, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, lpn, 1e6 / 40, 0, 0, 0, 0, 0
            ),
        )
        acks = [x for x in m.out() if x.get_type() == "COMMAND_ACK"]
        assert acks[-1].command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and acks[-1].result == 0
        assert m.cmd(0, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, lpn) == 0
        m.inject(
            0,
            m.cli.command_long_encode(
                1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, lpn, 0, 0, 0, 0, 0, 0
            ),
        )
        mi = [x for x in m.out() if x.get_type() == "MESSAGE_INTERVAL"][-1]
        assert mi.message_id == lpn and mi.interval_us == 25000
        assert (
            m.cmd(0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 1000) == mavlink.MAV_RESULT_DENIED
        )
    finally:
        m.close()


def test_bounded_position_noise_on_reports_only() -> None:
    m = MemSim(dialect="px4", position_noise_m=0.5, seed=3)
    try:
        m.run(2.0)
        xs = np.array([x.x for x in m.out() if x.get_type() == "LOCAL_POSITION_NED"])
        assert len(xs) > 40 and np.all(np.abs(xs) <= 0.5) and np.std(xs) > 0.1
        assert m.v().pos_ne == pytest.approx((0.0, 0.0), abs=1e-6)  # the truth does not move
    finally:
        m.close()


def test_sequence_numbers_per_link_show_losses_as_gaps() -> None:
    m = MemSim(2, dialect="px4", faults={"1": VehicleFaults(link=LinkFaults(loss_out=0.3))}, seed=1)
    try:
        m.run(2.0)
        seq0 = [x.get_seq() for x in m.out(0)]
        assert len(seq0) > 300
        assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seq0))
        seq1 = [x.get_seq() for x in m.out(1)]
        gaps = sum((b - a) % 256 - 1 for a, b in itertools.pairwise(seq1))
        lost = m.v(1).links[0].stats["out_lost"]
        assert abs(gaps - lost) <= 1 and lost > 50
    finally:
        m.close()


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_nan_and_inf_parameters_are_refused_not_fatal(dialect: str) -> None:
    m = MemSim(dialect=dialect)
    try:
        lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        assert m.cmd(0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, NAN) == mavlink.MAV_RESULT_DENIED
        assert (
            m.cmd(0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, 1000) == mavlink.MAV_RESULT_DENIED
        )
        assert m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, math.inf) == mavlink.MAV_RESULT_DENIED
        assert m.cmd(0, mavlink.MAV_CMD_REQUEST_MESSAGE, NAN) == mavlink.MAV_RESULT_DENIED
        if dialect == "px4":
            huge = lambda: m.sp(0, VEL_XY_ALT, pos=(NAN, NAN, -1e30), vel=(1e30, -1e30, 0.0))  # noqa: E731
        else:  # ArduPilot: z in VEL_XY_ALT makes the position vector "ignored": velocity only
            huge = lambda: m.sp(0, VEL_ONLY, vel=(1e30, -1e30, -1e30))  # noqa: E731
        if dialect == "px4":
            m.run(0.5, 0.05, huge)
            assert m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
            assert m.cmd(0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        else:
            airborne_guided(m)
        m.run(3.0, 0.05, huge)
        v = m.v()
        assert v.behaviour == "track"
        assert all(math.isfinite(x) for x in (*v.pos_ne, *v.vel_ne, v.z_m, v.vz_mps))
        assert math.hypot(*v.vel_ne) <= m.s.cfg.speed_max_mps + 1e-6
        assert m.cmd(0, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == 0  # alive
    finally:
        m.close()


@pytest.mark.parametrize(
    ("dialect", "mode", "golden"),
    [
        # PX4 OFFBOARD armed: custom_mode 6 << 16, base_mode 0x9d (armed|stabilize|guided|auto|custom)
        ("px4", "OFFBOARD", "fd09000000010100000000000600020c9d040347c5"),
        # ArduCopter GUIDED armed: custom_mode 4, base_mode 0xd9 (armed|manual|stabilize|guided|custom)
        ("ardupilot", "GUIDED", "fd090000000101000000040000000203d90403cd66"),
    ],
)
def test_golden_heartbeat_bytes(dialect: str, mode: str, golden: str) -> None:
    m = MemSim(dialect=dialect)
    try:
        v = m.v()
        # into the mode, armed, the way a ground station gets there (no state set by hand)
        hover = lambda: m.sp(0, VEL_ONLY)  # noqa: E731
        if dialect == "px4":
            m.run(0.5, 0.05, hover)
            assert m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
            assert m.cmd(0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        else:
            airborne_guided(m)
        m.out(0)  # drain: the next HEARTBEAT on the link is one of this state
        sent: list[Any] = []
        for _ in range(round(1.5 / 0.05)):  # heartbeats go out at 1 Hz
            m.run(0.05, 0.05, hover)
            if sent := [x for x in m.out(0) if x.get_type() == "HEARTBEAT"]:
                break
        assert sent and v.mode == mode and v.armed
        codec = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # seq 0, as the golden bytes
        assert sent[-1].pack(codec).hex() == golden
        back = codec.parse_buffer(bytes.fromhex(golden))[0]
        assert mavutil.mode_string_v10(back) == mode
    finally:
        m.close()
