"""Flight modes of the two dialects, as HEARTBEAT.custom_mode numbers, in one place.

PX4 packs its mode as custom_mode = main << 16 | sub << 24 (px4_custom_mode.h):
OFFBOARD is main 6, AUTO.LOITER (Hold) is main 4 sub 3. ArduCopter's custom_mode is the mode
number itself: GUIDED 4, LOITER 5, BRAKE 17. Pure: no I/O.
"""

from __future__ import annotations

from typing import Literal

Autopilot = Literal["px4", "ardupilot", "other"]

PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_RTL = 5

APM_GUIDED = 4
APM_LOITER = 5
APM_RTL = 6
APM_LAND = 9
APM_BRAKE = 17

_PX4_NAMES = {
    (1, 0): "MANUAL",
    (2, 0): "ALTCTL",
    (3, 0): "POSCTL",
    (4, 1): "AUTO.READY",
    (4, 2): "AUTO.TAKEOFF",
    (4, 3): "AUTO.LOITER",
    (4, 4): "AUTO.MISSION",
    (4, 5): "AUTO.RTL",
    (4, 6): "AUTO.LAND",
    (6, 0): "OFFBOARD",
    (7, 0): "STABILIZED",
}
_APM_NAMES = {
    0: "STABILIZE",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
}


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def px4_split(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def engage_mode(autopilot: Autopilot) -> int:
    """The custom_mode in which the vehicle follows our setpoints."""
    return px4_mode(PX4_MAIN_OFFBOARD) if autopilot == "px4" else APM_GUIDED


def hold_mode(autopilot: Autopilot, ardupilot_hold: str = "brake") -> int:
    """A mode the firmware keeps without us: PX4 AUTO.LOITER; ArduCopter BRAKE or LOITER."""
    if autopilot == "px4":
        return px4_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    return APM_BRAKE if ardupilot_hold == "brake" else APM_LOITER


def is_engaged(autopilot: Autopilot, custom_mode: int) -> bool:
    if autopilot == "px4":
        return px4_split(custom_mode)[0] == PX4_MAIN_OFFBOARD
    return custom_mode == APM_GUIDED


def same_mode(autopilot: Autopilot, a: int, b: int) -> bool:
    if autopilot == "px4":
        ma, sa = px4_split(a)
        mb, sb = px4_split(b)
        return ma == mb and (ma != PX4_MAIN_AUTO or sa == sb)
    return a == b


def mode_name(autopilot: Autopilot, custom_mode: int) -> str:
    if autopilot == "px4":
        main, sub = px4_split(custom_mode)
        return _PX4_NAMES.get((main, sub), _PX4_NAMES.get((main, 0), f"PX4({main}.{sub})"))
    if autopilot == "ardupilot":
        return _APM_NAMES.get(custom_mode, f"APM({custom_mode})")
    return f"MODE({custom_mode})"


def do_set_mode_params(autopilot: Autopilot, custom_mode: int) -> tuple[float, float, float]:
    """param1..3 of MAV_CMD_DO_SET_MODE (176): base flags, custom main mode, custom sub mode."""
    custom_enabled = 1.0  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if autopilot == "px4":
        main, sub = px4_split(custom_mode)
        return custom_enabled, float(main), float(sub)
    return custom_enabled, float(custom_mode), 0.0
