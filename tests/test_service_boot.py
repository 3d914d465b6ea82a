"""Issue 13 deliverables 2, 3, 6c, 8 and issue 12 deliverable 5 in the session's building blocks:
boot-aware setup waits, the heading in every setpoint, --arm-takeoff on an airborne vehicle,
hold modes that hold (config), and the failsafe parameters on both autopilots. The in-memory
``FakeLink`` (honest: it answers PARAM_REQUEST_READ / PARAM_SET as an autopilot does)."""

from __future__ import annotations

import itertools
import math
import threading
import time
from pathlib import Path

import pytest
import yaml

from guidance.errors import ConfigError
from guidance.geo import GeoPoint
from guidance.service.config import Heading, ServiceConfig, load_service_config
from guidance.service.envelope import Limits
from guidance.service.heading import HeadingKeeper
from guidance.service.link import (
    BRAKE,
    TYPE_MASK_VEL_ACCEL,
    TYPE_MASK_VEL_ACCEL_YAW,
    LocalSetpoint,
    Origin,
    Progress,
    with_yaw,
)
from guidance.service.session import AutopilotSession, SetupError
from guidance.service.streamer import Streamer
from guidance.testing.fakelink import FakeLink
from tests.helpers import wait_for

EXAMPLE = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
LIMITS = Limits(speed_mps=20.0, accel_mps2=10.0, vz_mps=2.0, down_target_m=-20.0, band_m=5.0)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def cfg(*sets: str) -> ServiceConfig:
    c, _ = load_service_config(EXAMPLE, ["records.dir=''", *sets])
    return c


def session(
    *sets: str, autopilot: str = "px4"
) -> tuple[AutopilotSession, FakeLink, threading.Event]:
    c = cfg(*sets)
    link = FakeLink(autopilot)  # type: ignore[arg-type]
    stop = threading.Event()
    streamer = Streamer(link, 50.0, 0.25, 1.0, time.monotonic, limits=LIMITS)
    s = AutopilotSession(c, c.vehicles[0].id, link, streamer, time.monotonic, stop)
    s.autopilot = autopilot  # type: ignore[assignment]
    s.health.last_heartbeat_s = time.monotonic()
    return s, link, stop


def pump_params(s: AutopilotSession, link: FakeLink, stop: threading.Event) -> threading.Thread:
    """The receive thread's part: the link's inbound PARAM_VALUEs to the session."""

    def run() -> None:
        while not stop.is_set():
            ev = link.recv(0.02)
            if ev is not None and hasattr(ev, "name"):
                s.on_param(ev)  # type: ignore[arg-type]

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


# --- type masks and the heading ------------------------------------------------------------


def test_with_yaw_uses_the_yaw_field_and_ignores_the_yaw_rate() -> None:
    sp = with_yaw(LocalSetpoint((1.0, 0.0, 0.0), (0.5, 0.0, 0.0), TYPE_MASK_VEL_ACCEL), 0.5)
    assert sp.type_mask == TYPE_MASK_VEL_ACCEL_YAW == 2055 == 0x0807
    assert sp.yaw_rad == 0.5 and sp.finite()
    brake = with_yaw(BRAKE, -3.5)
    assert brake.type_mask == 2503  # velocity + yaw, acceleration and yaw rate ignored
    assert -math.pi <= brake.yaw_rad <= math.pi and math.isclose(brake.yaw_rad, -3.5 + 2 * math.pi)
    assert with_yaw(BRAKE, math.nan) == BRAKE  # no heading: yaw stays ignored
    # a NaN yaw is non-finite only where the mask uses it
    assert LocalSetpoint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1031, math.nan).finite()
    assert not LocalSetpoint((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2055, math.nan).finite()


def test_hold_policy_keeps_the_heading_at_engage() -> None:
    clock = FakeClock()
    k = HeadingKeeper(Heading(), clock)
    assert math.isnan(k.yaw_for(BRAKE))  # before engage: no yaw
    k.on_attitude(1.2)
    assert k.engage() == 1.2
    k.on_attitude(2.0)  # the vehicle turns (a gust): the setpoint still says 1.2
    for _ in range(50):
        clock.t += 0.02
        fast_east = LocalSetpoint((0.0, 8.0, 0.0), (0.0, 0.0, 0.0))
        assert k.yaw_for(fast_east) == 1.2


def test_no_fresh_attitude_at_engage_sends_no_yaw() -> None:
    clock = FakeClock()
    k = HeadingKeeper(Heading(), clock)
    k.on_attitude(1.0)
    clock.t = 10.0  # that ATTITUDE is 10 s old
    assert math.isnan(k.engage()) and math.isnan(k.yaw_for(BRAKE))
    assert math.isnan(HeadingKeeper(Heading(mode="none"), clock).engage())


def test_fixed_policy_turns_at_the_rate_limit_then_holds() -> None:
    clock = FakeClock()
    k = HeadingKeeper(Heading(mode="fixed", fixed_deg=90.0, rate_dps=30.0), clock)
    k.on_attitude(0.0)
    k.engage()
    yaws = []
    for _ in range(300):  # 6 s at 50 Hz
        clock.t += 0.02
        yaws.append(math.degrees(k.yaw_for(BRAKE)))
    steps = [b - a for a, b in itertools.pairwise(yaws)]
    assert max(steps) <= 30.0 * 0.02 + 1e-9  # never faster than rate_dps
    assert yaws[50] == pytest.approx(30.6, abs=0.1)  # 51 steps of 0.6 deg
    assert yaws[-1] == pytest.approx(90.0)


def test_velocity_policy_faces_the_velocity_with_a_rate_limit_and_keeps_it_when_slow() -> None:
    clock = FakeClock()
    k = HeadingKeeper(Heading(mode="velocity", rate_dps=45.0, min_speed_mps=1.0), clock)
    k.on_attitude(0.0)
    k.engage()
    west = LocalSetpoint((0.0, -5.0, 0.0), (0.0, 0.0, 0.0))
    prev = 0.0
    for _ in range(200):
        clock.t += 0.02
        y = k.yaw_for(west)
        assert abs(math.degrees(y - prev)) <= 45.0 * 0.02 + 1e-9
        prev = y
    assert math.degrees(prev) == pytest.approx(-90.0)  # the short way round: west is -90
    slow = LocalSetpoint((0.5, 0.0, 0.0), (0.0, 0.0, 0.0))  # below min_speed_mps
    clock.t += 0.02
    assert math.degrees(k.yaw_for(slow)) == pytest.approx(-90.0)


def test_the_streamer_puts_the_heading_into_every_setpoint_the_brake_too() -> None:
    link = FakeLink("px4")
    st = Streamer(link, 50.0, 0.25, 1.0, limits=LIMITS)
    k = HeadingKeeper(Heading())
    st.heading = k.yaw_for
    k.on_attitude(0.7)
    k.engage()
    st.resume()
    st.submit(LocalSetpoint((3.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    st.submit(BRAKE)
    st.submit(LocalSetpoint((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0)))  # the envelope brakes it
    sent = link.sent_of("setpoint")
    assert [s.type_mask for s in sent] == [2055, 2503, 2503]
    assert all(s.yaw_rad == pytest.approx(0.7) for s in sent)


# --- config -----------------------------------------------------------------------------------


def test_loiter_hold_needs_rc_present() -> None:
    with pytest.raises(ConfigError) as e:
        cfg("link.ardupilot_hold_mode=loiter")
    assert "link.ardupilot_hold_mode" in str(e.value) and "rc_present" in str(e.value)
    c = cfg("link.ardupilot_hold_mode=loiter", "link.rc_present=true")
    assert c.link.ardupilot_hold_mode == "loiter"
    assert cfg().link.ardupilot_hold_mode == "brake"


def test_heading_config_is_strict_per_vehicle(tmp_path: Path) -> None:
    def with_heading(heading: dict[str, object]) -> ServiceConfig:
        data = yaml.safe_load(EXAMPLE.read_text())
        data["vehicles"][0]["heading"] = heading
        path = tmp_path / "fleet.yaml"
        path.write_text(yaml.safe_dump(data))
        return load_service_config(path, ["records.dir=''"])[0]

    c = with_heading({"mode": "velocity", "rate_dps": 20})
    assert c.vehicles[0].heading == Heading(mode="velocity", rate_dps=20.0)
    assert c.vehicles[1].heading == Heading()
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.heading\.rate_dps"):
        with_heading({"rate_dps": 0})
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.heading\.mode"):
        with_heading({"mode": "spin"})


def test_boot_defaults_fit_a_real_autopilot() -> None:
    t = cfg().timeouts
    assert t.origin_s >= 60.0 and t.first_sample_s >= 90.0 and t.heartbeat_s >= 30.0
    assert t.boot_max_s >= t.first_sample_s


# --- boot-aware waits -------------------------------------------------------------------------


def feed(stop: threading.Event, every_s: float, fn: object) -> threading.Thread:
    def run() -> None:
        while not stop.wait(every_s):
            fn()  # type: ignore[operator]

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_a_booting_autopilot_is_waited_for_past_the_timeout() -> None:
    """origin_s = 0.3 s, but the autopilot keeps booting (progress every 0.05 s) and sets its
    origin later: the wait goes on and the setup gets the origin."""
    s, link, stop = session(
        "timeouts.origin_s=0.3", "timeouts.progress_s=2", "timeouts.boot_max_s=30"
    )
    done = threading.Event()
    t0 = time.monotonic()

    def boot() -> None:
        s.on_progress(Progress("GPS fix"))
        s.health.last_heartbeat_s = time.monotonic()
        if len(link.sent_of("request")) >= 4 and time.monotonic() - t0 > 0.6:
            s.on_origin(Origin(GeoPoint(47.4, 8.5, 488.0), "GPS_GLOBAL_ORIGIN"))

    feed(done, 0.05, boot)
    th = pump_params(s, link, done)
    try:
        mask = s.learn_vehicle()
    finally:
        done.set()
        th.join()
    assert s.origin is not None and mask == TYPE_MASK_VEL_ACCEL
    assert s.counters["boot_wait_extended"] == 1
    # GPS_GLOBAL_ORIGIN requested (MAV_CMD_REQUEST_MESSAGE 49), again and again
    assert link.sent_of("request").count(49) >= 2
    stop.set()


def test_an_autopilot_that_makes_no_progress_ends_the_wait_at_its_timeout() -> None:
    s, _link, _stop = session("timeouts.origin_s=0.3", "timeouts.progress_s=0.2")
    with pytest.raises(SetupError) as e:
        s.learn_vehicle()
    msg = str(e.value)
    assert "no GPS_GLOBAL_ORIGIN / HOME_POSITION within 0.3 s" in msg
    assert "reported no boot progress" in msg and "origin_offset_m" in msg


def test_a_boot_wait_is_bounded_even_with_progress() -> None:
    s, _link, _stop = session("timeouts.origin_s=0.2", "timeouts.progress_s=5",
                            "timeouts.boot_max_s=0.8")  # fmt: skip
    done = threading.Event()

    def alive() -> None:
        s.on_progress(Progress("STATUSTEXT 'waiting for GPS'"))
        s.health.last_heartbeat_s = time.monotonic()

    feed(done, 0.05, alive)
    try:
        with pytest.raises(SetupError, match=r"within 0\.2 s"):
            s.learn_vehicle()
    finally:
        done.set()
    assert s.counters["boot_wait_extended"] == 1


# --- arm / take-off ---------------------------------------------------------------------------


def test_arm_takeoff_on_an_airborne_vehicle_skips_the_takeoff() -> None:
    s, link, _stop = session()
    s.armed = True
    assert s.arm_takeoff(lambda: -15.0)  # 15 m up (fleet frame, offset 0)
    assert link.sent_of("takeoff") == [] and link.sent_of("arm") == []
    assert s.counters["takeoff_skipped"] == 1


def test_arm_takeoff_on_the_ground_takes_off() -> None:
    s, link, _stop = session("timeouts.takeoff_s=0.2")
    s.armed = True
    s.origin = Origin(GeoPoint(47.4, 8.5, 488.0), "GPS_GLOBAL_ORIGIN")
    s.arm_takeoff(lambda: 0.0)  # on the ground: the take-off is sent (not confirmed here)
    assert len(link.sent_of("takeoff")) == 1 and s.counters["takeoff_skipped"] == 0


# --- failsafe parameters ----------------------------------------------------------------------


def test_px4_offboard_loss_timeout_is_read_and_sizes_the_margin() -> None:
    s, link, stop = session()
    th = pump_params(s, link, stop)
    try:
        s.check_failsafe()
        assert s.loss_timeout_s == 1.0 and "failsafe_margin_small" not in s.flags
        link.params["COM_OF_LOSS_T"] = 0.2  # < stale brake 0.25 s + one period
        s.check_failsafe()
        assert s.loss_timeout_s == pytest.approx(0.2) and "failsafe_margin_small" in s.flags
    finally:
        stop.set()
        th.join()


@pytest.mark.parametrize("policy", ["set_hold", "refuse", "accept"])
def test_ardupilot_gcs_failsafe_rtl_is_set_to_brake_or_refused(policy: str) -> None:
    s, link, stop = session(f"failsafe.offboard_loss={policy}", autopilot="ardupilot")
    link.params["FS_GCS_ENABLE"] = 1.0  # RTL: straight home through the fleet
    th = pump_params(s, link, stop)
    try:
        if policy == "refuse":
            with pytest.raises(SetupError, match=r"FS_GCS_ENABLE = 1 \(RTL\)"):
                s.check_failsafe()
            assert link.params["FS_GCS_ENABLE"] == 1.0
        else:
            s.check_failsafe()
            want = 7.0 if policy == "set_hold" else 1.0
            wait_for(lambda: link.params["FS_GCS_ENABLE"] == want, 2.0, "FS_GCS_ENABLE")
            assert ("failsafe_unsafe" in s.flags) == (policy == "accept")
        assert s.loss_timeout_s == 3.0  # GUID_TIMEOUT read
    finally:
        stop.set()
        th.join()


def test_ardupilot_without_gcs_failsafe_is_left_alone() -> None:
    s, link, stop = session(autopilot="ardupilot")
    th = pump_params(s, link, stop)
    try:
        s.check_failsafe()
    finally:
        stop.set()
        th.join()
    assert link.sent_of("set_param") == [] and not s.flags


def test_the_link_reports_boot_progress_on_change_only() -> None:
    """SYS_STATUS / GPS_RAW_INT / EKF_STATUS_REPORT become Progress events when their state
    changes (not at every message), STATUSTEXT always, ATTITUDE an Attitude event."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from guidance.service.link import Attitude, AutopilotInfo, MavlinkLink

    link = MavlinkLink("udpin:127.0.0.1:9")
    link.info = AutopilotInfo(1, 1, "ardupilot")
    tx = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = apm.MAVLink(None)

    def through(msg: object) -> object:
        parsed = rx.parse_buffer(msg.pack(tx))  # type: ignore[attr-defined]
        assert parsed is not None
        return link.dispatch(parsed[0])

    def sys_status(health: int) -> object:
        return apm.MAVLink_sys_status_message(7, 7, health, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    assert through(sys_status(1)) == Progress("SYS_STATUS sensors")
    assert through(sys_status(1)) is None
    assert through(sys_status(3)) == Progress("SYS_STATUS sensors")
    ekf = apm.MAVLink_ekf_status_report_message(0x01, 0, 0, 0, 0, 0)
    assert through(ekf) == Progress("EKF_STATUS_REPORT flags")
    assert through(ekf) is None
    text = apm.MAVLink_statustext_message(6, b"EKF3 IMU0 origin set")
    assert through(text) == Progress("STATUSTEXT 'EKF3 IMU0 origin set'")
    att = apm.MAVLink_attitude_message(0, 0.0, 0.0, 1.25, 0.0, 0.0, 0.0)
    assert through(att) == Attitude(1.25)
