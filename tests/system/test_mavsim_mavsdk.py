"""fts-sim with MAVSDK (the ``mavsdk`` 4.x package, a real third-party client), sync API."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

from tests.helpers import wait_for  # noqa: E402
from tests.mavsim_helpers import running_sim  # noqa: E402


@contextmanager
def mavsdk_client(*urls: str) -> Iterator[Any]:
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        for url in urls:
            assert int(m.add_any_connection(url)) == 0  # ConnectionResult.SUCCESS
        yield m
    finally:
        m.destroy()


def system_by_id(m: Any, sysid: int, timeout_s: float = 8.0) -> Any:
    def found() -> Any:
        return next(
            (s for s in m.get_systems() if s.get_system_id() == sysid and s.has_autopilot()), None
        )

    return wait_for(found, timeout_s, f"MAVSDK to discover system {sysid}", every_s=0.05)


def poll(fn: Any, pred: Any, timeout_s: float, what: str) -> Any:
    """``fn()`` once ``pred`` holds for it; the last value read is in the failure message."""
    last: list[Any] = []

    def holds() -> tuple[Any] | None:
        last[:] = [fn()]
        return (last[0],) if pred(last[0]) else None

    try:
        return wait_for(holds, timeout_s, what, every_s=0.05)[0]
    except AssertionError as e:
        raise AssertionError(f"{e}: last value {last}") from None


def test_mavsdk_px4_discovery_health_arm_offboard_moves() -> None:
    with running_sim("px4", 2, ekf_delay_s=0.3) as sim:
        eps = sim.endpoints()
        with mavsdk_client(*(e["offboard_mavsdk"] for e in eps)) as m:
            systems = [system_by_id(m, e["sysid"]) for e in eps]
            assert sorted(s.get_system_id() for s in systems) == [1, 2]
            s = systems[1]
            tel, act, off = Telemetry(s), Action(s), Offboard(s)
            # Each vehicle's own home (different lat/lon), position telemetry.
            pos = poll(tel.position, lambda p: math.isfinite(p.latitude_deg), 5, "position")
            assert abs(pos.latitude_deg - sim.vehicles[1].home.lat_deg) < 1e-6
            assert abs(pos.longitude_deg - sim.vehicles[1].home.lon_deg) < 1e-6
            poll(
                tel.health,
                lambda h: h.is_armable and h.is_global_position_ok and h.is_home_position_ok,
                6,
                "health",
            )
            act.arm()
            poll(tel.armed, bool, 3, "armed")
            off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))
            off.start()  # after a first setpoint
            poll(tel.flight_mode, lambda fm: fm == FlightMode.OFFBOARD, 3, "flight mode")
            off.set_velocity_ned(VelocityNedYaw(2.0, 1.0, -1.0, 0.0))
            v = sim.vehicles[1]
            wait_for(lambda: v.pos_ne[0] > 2.0 and v.z_m < -1.0, 8, "moving north-east, climbing")
            pv = tel.position_velocity_ned()
            assert abs(pv.velocity.north_m_s - 2.0) < 0.5 and abs(pv.velocity.east_m_s - 1.0) < 0.5
            assert sim.vehicles[0].pos_ne == pytest.approx((0.0, 0.0), abs=1e-6)  # the other stays
            off.stop()


def test_mavsdk_ardupilot_discovery_arm_takeoff_guided_velocity() -> None:
    with running_sim("ardupilot", 1, ekf_delay_s=0.3, plant="autopilot") as sim:
        ep = sim.endpoints()[0]
        with mavsdk_client(ep["offboard_mavsdk"]) as m:
            s = system_by_id(m, 1)
            # MAVSDK picks the ArduPilot mode encoding once it knows the autopilot type.
            poll(s.autopilot_type, lambda a: a == Autopilot.ARDUPILOT, 5, "autopilot type")
            tel, act, off = Telemetry(s), Action(s), Offboard(s)
            # ArduPilot streams nothing until asked: MAVSDK asks with SET_MESSAGE_INTERVAL.
            tel.set_rate_position(10.0)
            poll(tel.position, lambda p: math.isfinite(p.latitude_deg), 5, "position")
            v = sim.vehicles[0]
            wait_for(lambda: v.armable(sim.t_s), 3, "EKF ready")
            act.arm()
            # Offboard on ArduPilot is GUIDED; NAV_TAKEOFF is accepted only armed in GUIDED.
            off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            off.start()
            wait_for(lambda: v.mode == "GUIDED", 3, "GUIDED")
            act.takeoff()
            wait_for(lambda: v.behaviour != "takeoff" and v.z_m < -1.5, 10, "takeoff done")
            off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
            wait_for(lambda: v.vel_ne[0] > 1.5, 5, "GUIDED velocity")
            assert v.mode == "GUIDED"
            off.stop()
