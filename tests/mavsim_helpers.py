"""Helpers for the fts-sim tests: free ports, a running simulator, a pymavlink client."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from guidance.ports import free_udp_base
from sim_bridge.mavsim.config import SimConfig
from sim_bridge.mavsim.server import SimServer, builtin_world
from sim_bridge.scenario import Scenario

from .helpers import wait_for

NAN = float("nan")
VEL_ACC_YAWRATE = 0x0407  # 1031: velocity + acceleration + yaw rate
VEL_ONLY = 3527  # velocity only (no yaw, no yaw rate)
VEL_XY_ALT = 3555  # vx, vy and z position (altitude), no yaw, no yaw rate


def sim_config(dialect: str, n: int, **kw: Any) -> SimConfig:
    """Free ports for every dialect (a mixed fleet has both: ``vehicles={i: VehicleOptions}``)."""
    mixed = any(o.dialect for o in kw.get("vehicles", {}).values())
    if dialect == "px4" or mixed:
        base = free_udp_base(n + 1)
        kw.setdefault("px4_offboard_remote_base", base)
        kw.setdefault("px4_gcs_remote_port", base + n)
        kw.setdefault("px4_offboard_local_base", 0)
        kw.setdefault("px4_gcs_local_base", 0)
    if dialect == "ardupilot" or mixed:
        kw.setdefault("ap_tcp_base", 0)
    return SimConfig(dialect=dialect, **kw)  # type: ignore[arg-type]


@contextmanager
def running_sim(
    dialect: str, n: int = 1, world: Scenario | None = None, **kw: Any
) -> Iterator[SimServer]:
    server = SimServer(world or builtin_world(n, calm=True), sim_config(dialect, n, **kw))
    server.open()
    th, stop = server.start_thread()
    try:
        yield server
    finally:
        stop.set()
        th.join(5.0)
        server.close()


@contextmanager
def client(url: str) -> Iterator[Any]:
    conn = mavutil.mavlink_connection(
        url, source_system=255, source_component=190, dialect="common"
    )
    try:
        yield conn
    finally:
        conn.close()


def wait_msg(
    conn: Any,
    mtype: str | list[str],
    timeout_s: float = 5.0,
    cond: Callable[[Any], bool] | None = None,
) -> Any:
    """The next ``mtype`` message on ``conn`` (that satisfies ``cond``), within ``timeout_s``."""

    def received() -> Any:
        m = conn.recv_match(type=mtype, blocking=True, timeout=0.2)
        return m if m is not None and (cond is None or cond(m)) else None

    return wait_for(received, timeout_s, f"a {mtype} message", every_s=0.0)


def command(conn: Any, sysid: int, cmd: int, *params: float, timeout_s: float = 3.0) -> int:
    p = [*params, *([0.0] * (7 - len(params)))]
    conn.mav.command_long_send(sysid, 1, cmd, 0, *p)
    ack = wait_msg(conn, "COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
    return int(ack.result)


def send_sp(
    conn: Any,
    sysid: int,
    type_mask: int,
    frame: int = 1,
    x: float = NAN,
    y: float = NAN,
    z: float = NAN,
    vx: float = 0.0,
    vy: float = 0.0,
    vz: float = 0.0,
    ax: float = 0.0,
    ay: float = 0.0,
    az: float = 0.0,
    yaw: float = 0.0,
    yaw_rate: float = 0.0,
) -> None:
    conn.mav.set_position_target_local_ned_send(
        0, sysid, 1, frame, type_mask, x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate
    )


def px4_mode_params(mode: str) -> tuple[float, float, float]:
    from sim_bridge.mavsim.dialect_px4 import MODES

    main, sub = MODES[mode]
    return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)


def finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def stream_for(conn: Any, seconds: float, send: Callable[[], None], rate_hz: float = 20.0) -> None:
    """Call ``send`` at ``rate_hz`` for ``seconds`` (deadline-paced), draining input meanwhile."""
    period = 1.0 / rate_hz
    t_end = time.monotonic() + seconds
    nxt = time.monotonic()
    while nxt < t_end:
        send()
        nxt += period
        while True:
            left = nxt - time.monotonic()
            if left <= 0:
                break
            conn.recv_match(blocking=True, timeout=min(left, 0.02))
