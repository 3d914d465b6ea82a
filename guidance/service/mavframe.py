"""The two MAVLink messages of the control tick, framed by hand (the rest stays pymavlink's).

Per tick the service parses one LOCAL_POSITION_NED and sends one SET_POSITION_TARGET_LOCAL_NED.
pymavlink's generic machinery (its parser's state machine byte by byte, a message object with
its header, its post-message bookkeeping, the X.25 CRC in Python) was ~30 % of the tick's CPU.
Here both are a ``struct`` (un)pack and a CRC computed in C: ``binascii.crc_hqx`` is the
non-reflected CRC-16/CCITT, and MAVLink's X.25 (CRC-16/MCRF4XX: reflected, poly 0x1021, init
0xFFFF) is it on bit-reversed bytes, bit-reversed (``x25``; tests/test_service_mavframe.py holds
it to pymavlink's ``x25crc``, and every frame to pymavlink's bytes).

What is framed here is exactly what pymavlink would frame, and nothing else is attempted:

- ``pack_setpoint``: MAVLink 1 or 2 as the connection's codec speaks (pymavlink switches to 2 at
  the first MAVLink 2 byte), the codec's sequence number, source ids and counters, MAVLink 2's
  trailing-zero truncation, and MAVLink 2 signing when the codec signs (the signature and the
  timestamp as pymavlink's ``sign_packet``);
- ``parse_position``: one datagram that is exactly one LOCAL_POSITION_NED frame, unsigned, no
  incompatibility flag, CRC (with CRC_EXTRA) good. Anything else (another message, several
  frames in one datagram, a bad CRC, a signed frame, any frame while signing is configured, a
  stream that is not datagrams) goes to pymavlink as before, so every refusal and counter is
  pymavlink's own.

What the fast receive path skips is pymavlink's per-message bookkeeping of that message
(``conn.messages``, the loss statistics), which nothing in the service reads.
"""

from __future__ import annotations

import binascii
import hashlib
import struct
import sys
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

_LPN = mavlink.MAVLink_local_position_ned_message
_SPT = mavlink.MAVLink_set_position_target_local_ned_message
LPN_ID: int = _LPN.id
LPN_CRC_EXTRA: int = _LPN.crc_extra
SPT_ID: int = _SPT.id
SPT_CRC_EXTRA: int = _SPT.crc_extra
_LPN_BODY = struct.Struct(_LPN.unpacker.format)  # <Iffffff: time_boot_ms, x, y, z, vx, vy, vz
_SPT_BODY = struct.Struct(_SPT.unpacker.format)  # <IfffffffffffHBBB (pymavlink's wire order)
LPN_LEN = _LPN_BODY.size
_V1 = struct.Struct("<BBBBBB")
_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGN_TS = struct.Struct("<BQ")
STX_V1 = 0xFE
STX_V2 = 0xFD
IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED

_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def x25(data: bytes) -> int:
    """MAVLink's CRC (X.25, CRC-16/MCRF4XX) of ``data``, in C."""
    c = binascii.crc_hqx(data.translate(_REV8), 0xFFFF)
    return (_REV8[c & 0xFF] << 8) | _REV8[c >> 8]


def codec_version(mav: Any) -> int:
    """1 or 2: the frames pymavlink's codec ``mav`` (a ``MAVLink`` of some dialect) writes."""
    version = getattr(sys.modules.get(type(mav).__module__), "WIRE_PROTOCOL_VERSION", "1.0")
    return 2 if float(version) == 2.0 else 1


def pack_setpoint(
    mav: Any,
    version: int,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    coordinate_frame: int,
    type_mask: int,
    vel: tuple[float, float, float],
    acc: tuple[float, float, float],
    yaw: float,
    yaw_rate: float,
) -> bytes:
    """SET_POSITION_TARGET_LOCAL_NED as ``mav.set_position_target_local_ned_encode(...)`` then
    ``mav.send`` would frame it now (position 0, 0, 0), signed if the codec signs. Advances
    the codec's state as its ``send`` does (``finish_send``)."""
    payload = _SPT_BODY.pack(
        time_boot_ms, 0.0, 0.0, 0.0, vel[0], vel[1], vel[2], acc[0], acc[1], acc[2], yaw, yaw_rate,
        type_mask, target_system, target_component, coordinate_frame,
    )  # fmt: skip
    signing = mav.signing
    if version == 2:
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        payload = payload[:plen]
        flags = IFLAG_SIGNED if signing.sign_outgoing else 0
        head = _V2.pack(STX_V2, plen, flags, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                        SPT_ID & 0xFFFF, SPT_ID >> 16)  # fmt: skip
    else:
        head = _V1.pack(STX_V1, len(payload), mav.seq, mav.srcSystem, mav.srcComponent, SPT_ID)
    body = head + payload
    frame = body + _CRC.pack(x25(body[1:] + bytes((SPT_CRC_EXTRA,))))
    if signing.sign_outgoing:
        frame += _SIGN_TS.pack(signing.link_id, signing.timestamp)[:7]
        frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
        signing.timestamp += 1
    return frame


def finish_send(mav: Any, frame: bytes) -> None:
    """The codec's bookkeeping of a frame written (pymavlink's ``MAVLink.send`` after write)."""
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(frame)


def parse_position(
    data: bytes,
) -> tuple[int, int, tuple[int, float, float, float, float, float, float]] | None:
    """(sysid, compid, (time_boot_ms, x, y, z, vx, vy, vz)) if ``data`` is exactly one good
    unsigned LOCAL_POSITION_NED frame, else None (pymavlink then parses it)."""
    n = len(data)
    if n < 8:
        return None
    stx = data[0]
    if stx == STX_V2:
        plen = data[1]
        if (
            data[2] != 0  # incompat flags: signed (or unknown)
            or not 1 <= plen <= LPN_LEN
            or n != 12 + plen
            or data[7] != LPN_ID
            or data[8] != 0
            or data[9] != 0
        ):
            return None
        body = data[10 : 10 + plen]
        if plen < LPN_LEN:
            body += bytes(LPN_LEN - plen)  # MAVLink 2: trailing zeros were truncated
        sysid, compid = data[5], data[6]
    elif stx == STX_V1:
        if data[1] != LPN_LEN or n != 8 + LPN_LEN or data[5] != LPN_ID:
            return None
        body = data[6 : 6 + LPN_LEN]
        sysid, compid = data[3], data[4]
    else:
        return None
    if _CRC.unpack_from(data, n - 2)[0] != x25(data[1 : n - 2] + bytes((LPN_CRC_EXTRA,))):
        return None
    return sysid, compid, _LPN_BODY.unpack(body)
