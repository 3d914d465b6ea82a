"""Issue 12, deliverable 1: the setpoint envelope, the last stage before the MAVLink write.

A property test (no input yields a setpoint beyond the limits or a NaN), the streamer path, and
a real fts-guidance process against fts-sim with a spoofed (glitched) LOCAL_POSITION_NED: every
SET_POSITION_TARGET_LOCAL_NED the simulator received stays within law.velocity_max.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from guidance.service.envelope import Limits, clamp
from guidance.service.link import BRAKE, TYPE_MASK_VEL_ACCEL, LocalSetpoint
from guidance.service.streamer import Streamer
from guidance.testing.fakelink import FakeLink
from sim_bridge.mavsim.config import VehicleFaults
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec
from tests.helpers import wait_for
from tests.mavsim_helpers import running_sim
from tests.system.single import final_counters, fleet_yaml, service, stop_service

LIM = Limits(speed_mps=20.0, accel_mps2=12.0, vz_mps=2.0, down_target_m=-20.0, band_m=5.0)
ANY = st.floats(allow_nan=True, allow_infinity=True)
TOL = 1e-9


def within(sp: LocalSetpoint, lim: Limits) -> bool:
    vn, ve, vd = sp.vel_ned_mps
    an, ae, ad = sp.acc_ned_mps2
    return (
        sp.finite()
        and math.hypot(vn, ve) <= lim.speed_mps * (1 + TOL)
        and math.hypot(an, ae) <= lim.accel_mps2 * (1 + TOL)
        and abs(vd) <= lim.vz_mps
        and ad == 0.0
    )


@settings(max_examples=2000, deadline=None)
@given(
    st.tuples(ANY, ANY, ANY),
    st.tuples(ANY, ANY, ANY),
    st.one_of(st.none(), ANY),
    st.floats(0.0, 1e6),
    st.floats(0.0, 1e6),
    st.floats(0.0, 100.0),
    st.floats(-1e4, 1e4),
    st.floats(0.0, 100.0),
)
def test_no_input_leaves_the_envelope(
    vel: Any, acc: Any, down: float | None, v_max: float, a_max: float, vz: float, dt: float,
    band: float,
) -> None:  # fmt: skip
    lim = Limits(v_max, a_max, vz, dt, band)
    out, acted = clamp(LocalSetpoint(vel, acc, TYPE_MASK_VEL_ACCEL), down, lim)
    assert within(out, lim), (out, acted)
    if down is not None and math.isfinite(down):
        vd = out.vel_ned_mps[2]
        assert not (down - dt > band and vd > 0.0)  # below the band: never further down
        assert not (down - dt < -band and vd < 0.0)  # above it: never further up
    if not all(math.isfinite(x) for x in (*vel, *acc)):
        assert out == BRAKE and acted == ("nonfinite",)
    elif not acted:
        assert out.vel_ned_mps == vel and out.acc_ned_mps2 == acc  # untouched when inside


def test_clamps_keep_direction_and_name_what_acted() -> None:
    sp = LocalSetpoint((3000.0, 4000.0, 9.0), (30.0, -40.0, 1.0), TYPE_MASK_VEL_ACCEL)
    out, acted = clamp(sp, -20.0, LIM)
    assert set(acted) == {"speed", "accel", "vertical_speed", "vertical_accel"}
    vn, ve, vd = out.vel_ned_mps
    assert math.isclose(vn, 12.0, rel_tol=1e-9) and math.isclose(ve, 16.0, rel_tol=1e-9)
    assert vd == 2.0 and out.acc_ned_mps2[2] == 0.0
    # 10 m below the band (down = -10 > -20 + 5): descending is refused, climbing is not
    out, acted = clamp(LocalSetpoint((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)), -10.0, LIM)
    assert acted == ("band",) and out.vel_ned_mps[2] == 0.0
    out, acted = clamp(LocalSetpoint((0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), -10.0, LIM)
    assert acted == () and out.vel_ned_mps[2] == -1.0
    nan = LocalSetpoint((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert clamp(nan, None, LIM) == (BRAKE, ("nonfinite",))


def test_streamer_sends_only_clamped_setpoints_and_counts() -> None:
    link = FakeLink()
    s = Streamer(link, rate_hz=50.0, stale_s=10.0, limits=LIM, down_m=lambda: -20.0)
    s.resume()
    assert s.submit(LocalSetpoint((3899.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert s.submit(LocalSetpoint((math.inf, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert s.submit(LocalSetpoint((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    sent = link.sent_of("setpoint")
    assert math.hypot(*sent[0].vel_ned_mps[:2]) <= 20.0 and sent[1] == BRAKE
    assert sent[2].vel_ned_mps == (1.0, 0.0, 0.0)
    assert s.envelope_counters == {"speed": 1, "nonfinite": 1}
    assert s.last_clamps == ()


# ----------------------------------------------------------------------------------------------
# real processes: fts-guidance against fts-sim, the position glitched by 3 km
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_spoofed_position_never_yields_a_setpoint_beyond_velocity_max(tmp_path: Path) -> None:
    goal, start = (60.0, 0.0), (0.0, 0.0)
    sc = Scenario(
        name="glitch", duration_s=120.0, agents=(AgentSpec("v0", start, goal, 6.0),),
        sensing=SensingSpec(model="none"),
    )  # fmt: skip
    # the reported position jumps 2.9 km, three times for 0.3 s (engaged by then)
    faults = VehicleFaults(
        glitches=((20.0, 20.3, 2900.0, 0.0), (25.0, 25.3, 0.0, -2900.0), (30.0, 30.3, 2900.0, 0.0))
    )
    with running_sim(
        "px4", 1, world=sc, plant="autopilot", ekf_delay_s=0.5, faults={"0": faults}
    ) as sim:
        v = sim.vehicles[0]
        seen: list[tuple[float, float, float]] = []
        accept = v.accept_setpoint

        def spy(msg: Any, t_s: float) -> None:  # every setpoint the autopilot received
            seen.append((float(msg.vx), float(msg.vy), float(msg.vz)))
            accept(msg, t_s)

        v.accept_setpoint = spy  # type: ignore[method-assign]
        # the innovation gate off: the glitched samples reach the observer (the gate is tested in
        # test_containment_position.py); the envelope alone must hold the setpoints
        cfg = fleet_yaml(tmp_path, goal, gate=False)
        # and the controller's own bounds off (docs/decisions.md A3, A4: they keep r_hat near
        # the measurement and u_hat near the measured velocity): the envelope alone
        data = yaml.safe_load(cfg.read_text())
        data["airframe"] = {"measured_velocity": False, "position_bound_fraction": 0.0}
        cfg.write_text(yaml.safe_dump(data))
        proc = service(cfg, sim.endpoints()[0]["offboard"], "--arm-takeoff")
        try:
            wait_for(lambda: v.mode == "OFFBOARD", 30, "engaged in OFFBOARD")
            wait_for(lambda: v.t_s > 31.0, 40, "past the glitches")
            wait_for(lambda: len(seen) > 0 and proc.poll() is None, 5, "still flying")
            assert v.mode == "OFFBOARD"  # still flying our setpoints, not crashed
        finally:
            out = stop_service(proc)
    assert proc.returncode == 0, out
    assert seen, "no setpoint reached the simulator"
    worst = max(math.hypot(vx, vy) for vx, vy, _ in seen)
    assert all(math.isfinite(x) for sp in seen for x in sp)
    assert worst <= 20.0 * (1 + 1e-6), worst  # law.velocity_max (w_av = 0)
    assert max(abs(vz) for _, _, vz in seen) <= 2.0 + 1e-6  # altitude.max_speed_mps
    c = final_counters(out)
    assert c.get("envelope.speed", 0) > 0, c  # the clamp acted and was counted
