"""Issue 14, deliverable 3: the hand-framed MAVLink of the tick (``guidance.service.mavframe``)
is pymavlink's, byte for byte: the CRC, SET_POSITION_TARGET_LOCAL_NED in MAVLink 1, 2 and 2
signed (and the codec's state after it), LOCAL_POSITION_NED parsed to pymavlink's values; and
every frame the fast parser is not sure of is left to pymavlink (None)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as v10
from pymavlink.dialects.v20 import common as v20
from pymavlink.generator.mavcrc import x25crc

from guidance.service.mavframe import codec_version, pack_setpoint, parse_position, x25


class _Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def _codec(module: object, signed: bool, seq: int = 17) -> object:
    mav = module.MAVLink(_Sink(), srcSystem=7, srcComponent=191)  # type: ignore[attr-defined]
    mav.seq = seq
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 3
        mav.signing.timestamp = 123456789
    return mav


def test_x25_is_pymavlinks_crc() -> None:
    rng = np.random.default_rng(3)
    for n in (0, 1, 2, 9, 37, 64, 280):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert x25(data) == x25crc(data).crc


CASES = [
    (1031, (1.5, -2.25, 0.3), (0.5, -0.125, 0.0), 0.0),
    (2055, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.25),  # zeros: MAVLink 2 truncation inside
    (3527, (-19.9, 7.0, -2.0), (0.0, 0.0, 0.0), 0.0),
    (2503, (1e-30, -0.0, 2.0), (0.0, 0.0, 0.0), -math.pi),
]


@pytest.mark.parametrize("module,signed", [(v10, False), (v10, True), (v20, False), (v20, True)])
def test_setpoint_frames_are_pymavlinks(module: object, signed: bool) -> None:
    for i, (mask, vel, acc, yaw) in enumerate(CASES):
        ref, fast = _codec(module, signed, 250 + i), _codec(module, signed, 250 + i)
        msg = ref.set_position_target_local_ned_encode(  # type: ignore[attr-defined]
            4_000_000_000 + i, 1, 1, v20.MAV_FRAME_LOCAL_NED, mask, 0.0, 0.0, 0.0, *vel, *acc,
            yaw, 0.0,
        )  # fmt: skip
        ref.send(msg)  # type: ignore[attr-defined]
        frame = pack_setpoint(fast, codec_version(fast), 4_000_000_000 + i, 1, 1,
                              v20.MAV_FRAME_LOCAL_NED, mask, vel, acc, yaw, 0.0)  # fmt: skip
        assert frame == ref.file.frames[-1]  # type: ignore[attr-defined]
        from guidance.service.mavframe import finish_send

        finish_send(fast, frame)
        for attr in ("seq", "total_packets_sent", "total_bytes_sent"):
            assert getattr(fast, attr) == getattr(ref, attr), attr
        assert fast.signing.timestamp == ref.signing.timestamp  # type: ignore[attr-defined]
    assert codec_version(_codec(v10, False)) == 1 and codec_version(_codec(v20, False)) == 2
    # all zeros after the time: MAVLink 2 cuts the payload to its first non-zero bytes
    ref, fast = _codec(module, signed), _codec(module, signed)
    ref.send(ref.set_position_target_local_ned_encode(  # type: ignore[attr-defined]
        5, 0, 0, 0, 0, *([0.0] * 11)))  # fmt: skip
    frame = pack_setpoint(fast, codec_version(fast), 5, 0, 0, 0, 0, (0.0,) * 3, (0.0,) * 3, 0.0,
                          0.0)  # fmt: skip
    assert frame == ref.file.frames[-1]  # type: ignore[attr-defined]
    assert module is not v20 or frame[1] == 1


def _position_frame(module: object, values: tuple[float, ...], t_ms: int = 123456) -> bytes:
    mav = _codec(module, False)
    mav.local_position_ned_send(t_ms, *values)  # type: ignore[attr-defined]
    frame: bytes = mav.file.frames[-1]  # type: ignore[attr-defined]
    return frame


@pytest.mark.parametrize("module", [v10, v20])
def test_position_frames_parse_as_pymavlink(module: object) -> None:
    for values in ((1.0, -2.5, -20.0, 0.5, -0.25, 0.125), (3.0, 4.0, -20.0, 0.0, 0.0, 0.0),
                   (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (1e5, -1e5, 12.0, math.nan, math.nan, 1.0)):  # fmt: skip
        frame = _position_frame(module, values)
        got = parse_position(frame)
        assert got is not None
        for codec in (v10, v20):  # either codec (the link's before and after its switch to 2)
            ref = codec.MAVLink(_Sink()).parse_char(frame)
            assert ref.get_type() == "LOCAL_POSITION_NED"
            assert got[:2] == (ref.get_srcSystem(), ref.get_srcComponent())
            want = (ref.time_boot_ms, ref.x, ref.y, ref.z, ref.vx, ref.vy, ref.vz)
            assert [str(a) for a in got[2]] == [str(b) for b in want]  # NaN == NaN by its text


def test_what_the_fast_parser_leaves_to_pymavlink() -> None:
    good = _position_frame(v20, (1.0, 2.0, -20.0, 0.5, 0.5, 0.1))
    assert parse_position(good) is not None
    bad_crc = good[:-1] + bytes([good[-1] ^ 0x01])
    flipped = good[:12] + bytes([good[12] ^ 0x40]) + good[13:]
    signed = _codec(v20, True)
    signed.local_position_ned_send(1, 1.0, 2.0, 3.0, 0.0, 0.0, 0.1)  # type: ignore[attr-defined]
    other = _codec(v20, False)
    other.attitude_send(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)  # type: ignore[attr-defined]
    for data in (bad_crc, flipped, signed.file.frames[-1], other.file.frames[-1],  # type: ignore[attr-defined]
                 good + good, good[:-3], b"", b"\xfd" + good[1:5]):  # fmt: skip
        assert parse_position(data) is None
    v1 = _position_frame(v10, (1.0, 2.0, -20.0, 0.5, 0.5, 0.1))
    assert parse_position(v1[:-1] + bytes([v1[-1] ^ 0x80])) is None
