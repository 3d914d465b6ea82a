"""Flight modes of the two dialects, as HEARTBEAT.custom_mode numbers, in one place.

PX4 packs its mode as custom_mode = main << 16 | sub << 24 (px4_custom_mode.h):
OFFBOARD is main 6, AUTO.LOITER (Hold) is main 4 sub 3. ArduCopter's custom_mode is the mode
number itself: GUIDED 4, LOITER 5, BRAKE 17. The numbers are pymavlink's names (mavutil's
``PX4_CUSTOM_*``, the ardupilotmega dialect's ``COPTER_MODE_*``). Pure: no I/O.
"""

from __future__ import annotations

from typing import Literal

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as apm

Autopilot = Literal["px4", "ardupilot", "other"]

PX4_MAIN_MANUAL: int = mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL
PX4_MAIN_ALTCTL: int = mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL
PX4_MAIN_POSCTL: int = mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL
PX4_MAIN_AUTO: int = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
PX4_MAIN_OFFBOARD: int = mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
PX4_MAIN_STABILIZED: int = mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED
PX4_SUB_AUTO_LOITER: int = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER
PX4_SUB_AUTO_RTL: int = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL

APM_GUIDED: int = apm.COPTER_MODE_GUIDED
APM_LOITER: int = apm.COPTER_MODE_LOITER
APM_RTL: int = apm.COPTER_MODE_RTL
APM_LAND: int = apm.COPTER_MODE_LAND
APM_BRAKE: int = apm.COPTER_MODE_BRAKE

_PX4_NAMES = {
    (PX4_MAIN_MANUAL, 0): "MANUAL",
    (PX4_MAIN_ALTCTL, 0): "ALTCTL",
    (PX4_MAIN_POSCTL, 0): "POSCTL",
    (PX4_MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY): "AUTO.READY",
    (PX4_MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF): "AUTO.TAKEOFF",
    (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER): "AUTO.LOITER",
    (PX4_MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION): "AUTO.MISSION",
    (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL): "AUTO.RTL",
    (PX4_MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND): "AUTO.LAND",
    (PX4_MAIN_OFFBOARD, 0): "OFFBOARD",
    (PX4_MAIN_STABILIZED, 0): "STABILIZED",
}
_APM_NAMES = {
    apm.COPTER_MODE_STABILIZE: "STABILIZE",
    apm.COPTER_MODE_ALT_HOLD: "ALT_HOLD",
    apm.COPTER_MODE_AUTO: "AUTO",
    APM_GUIDED: "GUIDED",
    APM_LOITER: "LOITER",
    APM_RTL: "RTL",
    APM_LAND: "LAND",
    apm.COPTER_MODE_POSHOLD: "POSHOLD",
    APM_BRAKE: "BRAKE",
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
    """param1..3 of MAV_CMD_DO_SET_MODE: base flags, custom main mode, custom sub mode."""
    custom_enabled = float(apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if autopilot == "px4":
        main, sub = px4_split(custom_mode)
        return custom_enabled, float(main), float(sub)
    return custom_enabled, float(custom_mode), 0.0
