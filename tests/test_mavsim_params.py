"""fts-sim's parameter protocol (PARAM_REQUEST_READ / _LIST, PARAM_SET), both dialects, over real
sockets with pymavlink; the values against the service's airframe limits; a set changes the
behaviour fts-sim models (GUID_TIMEOUT, COM_OF_LOSS_T)."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from guidance.params import LawParams
from guidance.service.airframe import (
    ARDUPILOT_PARAMS,
    PX4_PARAMS,
    AirframeOptions,
    limit_law,
    limits_from_params,
)
from sim_bridge.mavsim.config import VehicleOptions

from .helpers import wait_for
from .mavsim_helpers import NAN, VEL_ONLY, VEL_XY_ALT, client, running_sim, wait_msg
from .test_mavsim_firmware import MemSim, airborne_guided

FAILSAFE = {
    "px4": ("COM_OF_LOSS_T", "COM_OBL_RC_ACT"),
    "ardupilot": ("GUID_TIMEOUT", "FS_GCS_ENABLE"),
}
LIMITS = {"px4": PX4_PARAMS, "ardupilot": ARDUPILOT_PARAMS}
INT32 = mavlink.MAV_PARAM_TYPE_INT32
ENCODING = {
    "px4": mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    "ardupilot": mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
}
OTHER = {"px4": "ardupilot", "ardupilot": "px4"}


def bytewise(i: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", i))[0])


def decode(dialect: str, m: Any) -> float:
    """What a client decodes: PX4 INT32 bytewise in the float, ArduPilot the float itself."""
    if dialect == "px4" and m.param_type == INT32:
        return float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
    return float(m.param_value)


def name(m: Any) -> str:
    return str(m.param_id).rstrip("\x00")


def read(c: Any, sysid: int, pid: str, index: int = -1) -> Any:
    c.mav.param_request_read_send(sysid, 1, pid.encode(), index)
    return wait_msg(
        c,
        "PARAM_VALUE",
        3.0,
        lambda m: m.get_srcSystem() == sysid and (index >= 0 or name(m) == pid),
    )


def read_all(c: Any, sysid: int) -> dict[str, Any]:
    c.mav.param_request_list_send(sysid, 1)
    got: dict[str, Any] = {}

    def done() -> bool:
        m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == sysid:
            got[name(m)] = m
        return bool(got) and len(got) == next(iter(got.values())).param_count

    wait_for(done, 5.0, "every PARAM_VALUE of PARAM_REQUEST_LIST", every_s=0.0)
    return got


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_read_by_name_index_list_and_set_with_echo(dialect: str) -> None:
    opts = {"1": VehicleOptions(dynamics="firmware")}
    with running_sim(dialect, 2, vehicles=opts) as sim:
        with client(sim.endpoints()[0]["offboard"]) as c:
            wait_msg(c, "HEARTBEAT")
            table = read_all(c, 1)
            # Every parameter the service reads, and what fts-sim had, at indices 0..n-1.
            assert set(FAILSAFE[dialect]) | set(LIMITS[dialect]) <= set(table)
            assert sorted(m.param_index for m in table.values()) == list(range(len(table)))
            # By name and by index: the same parameter.
            for pid, m in table.items():
                assert name(read(c, 1, "", m.param_index)) == pid
                # A read by name: PX4 replies with the index, ArduPilot with the -1 asked for.
                by_name = m.param_index if dialect == "px4" else 0xFFFF
                assert read(c, 1, pid).param_index == by_name
            # The encodings, as AUTOPILOT_VERSION announces them: PX4 sends an INT32 bytewise
            # in the float, ArduPilot the value as a float (C cast).
            c.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
            caps = wait_msg(c, "AUTOPILOT_VERSION").capabilities
            assert caps & ENCODING[dialect] and not caps & ENCODING[OTHER[dialect]]
            if dialect == "px4":
                act = table["COM_OBL_RC_ACT"]
                assert act.param_type == INT32 and act.param_value == bytewise(3)  # RTL
                assert table["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
            else:
                fs = table["FS_GCS_ENABLE"]
                assert fs.param_type == mavlink.MAV_PARAM_TYPE_INT8 and fs.param_value == 0.0
                assert table["ANGLE_MAX"].param_type == mavlink.MAV_PARAM_TYPE_INT16
                assert table["ANGLE_MAX"].param_value == 8000.0
                assert table["GUID_TIMEOUT"].param_value == pytest.approx(3.0)
            # An unknown name or index is not answered.
            before = sim.vehicles[0].stats["param_unknown"]
            c.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
            c.mav.param_request_read_send(1, 1, b"", len(table))
            wait_for(lambda: sim.vehicles[0].stats["param_unknown"] == before + 2, 3.0, "unknown")
            # PARAM_SET: echoed as PARAM_VALUE with the new value, kept, read back.
            pid, ptype = FAILSAFE[dialect][1], table[FAILSAFE[dialect][1]].param_type
            new = 4 if dialect == "px4" else 7  # PX4 LAND / ArduPilot Brake or Land
            wire = bytewise(new) if dialect == "px4" else float(new)
            c.mav.param_set_send(1, 1, pid.encode(), wire, ptype)
            echo = wait_msg(c, "PARAM_VALUE", 3.0, lambda m: name(m) == pid)
            assert decode(dialect, echo) == new and echo.param_type == ptype
            assert echo.param_index == (table[pid].param_index if dialect == "px4" else 0xFFFF)
            assert decode(dialect, read(c, 1, pid)) == new
            assert sim.vehicles[0].param(pid) == new
            # PARAM_SET of an unknown name: nothing changes, no answer.
            c.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
            wait_for(lambda: sim.vehicles[0].stats["param_unknown"] == before + 3, 3.0, "unknown")
            assert "NO_SUCH_PARAM" not in sim.vehicles[0].params
        # Vehicle 1 (dynamics: firmware) on its own link: the firmware defaults.
        with client(sim.endpoints()[1]["offboard"]) as c:
            wait_msg(c, "HEARTBEAT")
            fw = {k: decode(dialect, m) for k, m in read_all(c, 2).items()}
        if dialect == "px4":
            assert {k: fw[k] for k in PX4_PARAMS} == {
                "MPC_XY_VEL_MAX": 12.0,
                "MPC_ACC_HOR": 3.0,
                "MPC_ACC_HOR_MAX": 5.0,
                "MPC_TILTMAX_AIR": 45.0,
                "MPC_JERK_AUTO": 4.0,
            }
            assert (fw["COM_OF_LOSS_T"], fw["COM_OBL_RC_ACT"]) == (1.0, 3.0)
        else:
            assert {k: fw[k] for k in ARDUPILOT_PARAMS} == {
                "WPNAV_SPEED": 1000.0,
                "WPNAV_ACCEL": 250.0,
                "ANGLE_MAX": 3000.0,
                "PSC_JERK_XY": 5.0,
            }
            assert (fw["GUID_TIMEOUT"], fw["FS_GCS_ENABLE"]) == (3.0, 0.0)


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
@pytest.mark.parametrize("w_av", [(0.0, 0.0), (5.86, 2.96), (12.0, 9.0)])
def test_ideal_limits_leave_the_configured_law_as_it_is(
    dialect: str, w_av: tuple[float, float]
) -> None:
    """The ideal plant's parameters, through the service's own airframe rules, do not lower the
    default law (the behaviour of fts-sim runs stays what it was before the parameters were
    served); the firmware defaults do (what the real autopilot follows)."""
    law = LawParams(w_av=w_av)
    with running_sim(dialect, 2, vehicles={"1": VehicleOptions(dynamics="firmware")}) as sim:
        got = []
        for i in (0, 1):
            with client(sim.endpoints()[i]["offboard"]) as c:
                wait_msg(c, "HEARTBEAT")
                t = read_all(c, 1 + i)
                got.append({k: decode(dialect, t[k]) for k in LIMITS[dialect]})
    opt = AirframeOptions()
    ideal = limit_law(law, limits_from_params(dialect, got[0]), opt)
    for k in ("accel_max", "udot_max", "velocity_max", "speed_max"):
        assert getattr(ideal, k) == getattr(law, k), k
    # The ideal plant clips at sim.accel_max_mps2: the law keeps exactly that much.
    assert ideal.accel_max == sim.cfg.accel_max_mps2
    firmware = limit_law(law, limits_from_params(dialect, got[1]), opt)
    assert firmware.accel_max < 0.5 * law.accel_max and firmware.speed_max <= 12.0


def _set(m: MemSim, pid: str, value: float) -> None:
    m.inject(0, m.cli.param_set_encode(1, 1, pid.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32))
    echo = [x for x in m.out() if x.get_type() == "PARAM_VALUE" and name(x) == pid]
    assert echo and echo[-1].param_value == pytest.approx(value)


def test_param_set_guid_timeout_changes_when_the_guided_target_times_out() -> None:
    ap = MemSim(dialect="ardupilot", plant="autopilot")
    try:
        _set(ap, "GUID_TIMEOUT", 1.0)
        airborne_guided(ap)
        v = ap.v()
        ap.sp(0, VEL_ONLY | 1024 | 2048, vel=(0.0, 3.0, 0.0))
        ap.run(0.9)
        assert v.stats["guid_timeout"] == 0
        ap.run(0.3)  # 1 s, not the default 3 s
        assert v.stats["guid_timeout"] == 1
    finally:
        ap.close()


def test_param_set_com_of_loss_t_changes_the_offboard_loss_time() -> None:
    m = MemSim(dialect="px4")
    try:
        _set(m, "COM_OF_LOSS_T", 2.5)
        climb = lambda: m.sp(0, VEL_XY_ALT, pos=(NAN, NAN, -8.0), vel=(1.0, 0.0, 0.0))  # noqa: E731
        m.run(0.5, 0.05, climb)
        assert m.cmd(0, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        assert m.cmd(0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        m.run(6.0, 0.05, climb)
        v = m.v()
        assert v.mode == "OFFBOARD"
        m.run(2.3)
        assert v.mode == "OFFBOARD"  # the default 1 s has passed; 2.5 s not yet
        m.run(0.4)
        assert v.mode == "RTL" and v.stats["offboard_lost"] == 1
    finally:
        m.close()


def test_param_set_refuses_a_non_finite_value() -> None:
    m = MemSim(dialect="ardupilot")
    try:
        m.inject(0, m.cli.param_set_encode(1, 1, b"GUID_TIMEOUT", NAN, 9))
        assert m.v().param("GUID_TIMEOUT") == 3.0 and m.v().stats["param_rejected"] == 1
        assert not math.isnan(m.v().param("GUID_TIMEOUT"))
    finally:
        m.close()
