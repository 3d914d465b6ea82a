"""The fleet's Zenoh key space and payload schema, defined once (service, simulator, tools and
benchmarks import it; sessions are opened by ``guidance.zenoh_session``).

Key space, per fleet name F (a single Zenoh key chunk, no '/', '*', '$', '?', '#'):

    fts/F/state/<id>     NeighbourState, published by every vehicle and every simulated obstacle
    fts/F/goal/<id>      goal requests (JSON {"north_m", "east_m"}) - queried; the service also
                         puts its accepted goal there (the others' Assumption 3 check)
    fts/F/status/<id>    status (JSON) - queried
    fts/F/cmd/<id>       operator commands (JSON {"cmd": "engage" | "hold" | ...}) - queried

NeighbourState payload, little-endian, version 1 (``STATE_STRUCT`` then the id bytes):

    u8  version (= 1)      u8  kind (0 vehicle, 1 obstacle, 2 held)  u16 id length L (1..64)
    u32 seq                f64 stamp_s (UNIX time of the position sample)
    f64 north_m  f64 east_m  f32 down_m   (fleet frame)
    f32 vn_mps   f32 ve_mps               (velocity estimate, fleet frame)
    L bytes  id (UTF-8)

Decoding checks length, version, kind, id, and that every number is finite, and raises
``WireError`` naming the field; a receiver counts and drops such a payload.

Kind 2, ``KIND_HELD`` (leaving the fleet, docs/service.md): a vehicle whose service handed it to
the autopilot's hold mode and saw it stop. It is a stationary body at this position (velocity
0) until a newer state of the same id comes; it may fall silent (its service stopped) and is
then neither lost nor forgotten: neighbours keep avoiding it without braking. A receiver built
before kind 2 rejects it as malformed and falls back to its silence rule (the brake), the safe
side.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from .errors import GuidanceError

SCHEMA_VERSION = 1
KIND_VEHICLE = 0
KIND_OBSTACLE = 1
KIND_HELD = 2  # a vehicle in its autopilot's hold, stationary here; silence is not loss
KINDS = (KIND_VEHICLE, KIND_OBSTACLE, KIND_HELD)
STATE_STRUCT = struct.Struct("<BBHIdddfff")
MAX_ID_BYTES = 64
_FORBIDDEN = set("/*$?#")


class WireError(GuidanceError, ValueError):
    """A payload or key does not follow the schema; ``field`` names what is wrong."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        super().__init__(f"{field}: {problem}")


def check_chunk(name: str, value: str) -> str:
    if not value or any(ch in _FORBIDDEN for ch in value) or value != value.strip():
        raise WireError(
            name, f"{value!r} is not a single Zenoh key chunk (no / * $ ? #, not empty)"
        )
    return value


def fleet_keys(fleet: str) -> str:
    """Every key of fleet F (``fts/F/**``): what the fleet-tls access control list scopes."""
    return f"fts/{check_chunk('fleet', fleet)}/**"


def state_key(fleet: str, vehicle_id: str) -> str:
    return f"fts/{check_chunk('fleet', fleet)}/state/{check_chunk('id', vehicle_id)}"


def state_wildcard(fleet: str) -> str:
    return f"fts/{check_chunk('fleet', fleet)}/state/*"


def goal_key(fleet: str, vehicle_id: str) -> str:
    return f"fts/{check_chunk('fleet', fleet)}/goal/{check_chunk('id', vehicle_id)}"


def goal_wildcard(fleet: str) -> str:
    return f"fts/{check_chunk('fleet', fleet)}/goal/*"


def status_key(fleet: str, vehicle_id: str) -> str:
    return f"fts/{check_chunk('fleet', fleet)}/status/{check_chunk('id', vehicle_id)}"


def status_wildcard(fleet: str) -> str:
    return f"fts/{check_chunk('fleet', fleet)}/status/*"


def cmd_key(fleet: str, vehicle_id: str) -> str:
    """Operator commands to one vehicle's service: JSON {"cmd": "engage" | "hold" | ...}."""
    return f"fts/{check_chunk('fleet', fleet)}/cmd/{check_chunk('id', vehicle_id)}"


_FIELDS = ("stamp_s", "north_m", "east_m", "down_m", "vn_mps", "ve_mps")


def encode_state(
    raw_id: bytes,
    kind: int,
    seq: int,
    stamp_s: float,
    north_m: float,
    east_m: float,
    down_m: float,
    vn_mps: float,
    ve_mps: float,
) -> bytes:
    """``NeighbourState(...).encode()`` with the id already UTF-8 (1..MAX_ID_BYTES bytes, the
    caller's to check): the service's own state every tick, without the dataclass. Raises
    ``WireError`` naming the first non-finite field (NaN never leaves)."""
    v = (stamp_s, north_m, east_m, down_m, vn_mps, ve_mps)
    if (stamp_s * 0.0 + north_m * 0.0 + east_m * 0.0 + down_m * 0.0 + vn_mps * 0.0
            + ve_mps * 0.0) != 0.0:  # fmt: skip
        for name, x in zip(_FIELDS, v, strict=True):
            if not math.isfinite(x):
                raise WireError(name, f"{x!r} is not finite (NaN never leaves)")
    return STATE_STRUCT.pack(SCHEMA_VERSION, kind, len(raw_id), seq & 0xFFFFFFFF, *v) + raw_id


@dataclass(frozen=True)
class NeighbourState:
    """A body's state in the fleet frame: what neighbours sense of it (before injected error)."""

    id: str
    kind: int
    seq: int
    stamp_s: float
    north_m: float
    east_m: float
    down_m: float
    vn_mps: float
    ve_mps: float

    def encode(self) -> bytes:
        raw_id = self.id.encode("utf-8")
        if not 1 <= len(raw_id) <= MAX_ID_BYTES:
            raise WireError("id", f"must be 1..{MAX_ID_BYTES} UTF-8 bytes, got {len(raw_id)}")
        return encode_state(raw_id, self.kind, self.seq, self.stamp_s, self.north_m,
                            self.east_m, self.down_m, self.vn_mps, self.ve_mps)  # fmt: skip

    @staticmethod
    def decode(payload: bytes) -> NeighbourState:
        n = STATE_STRUCT.size
        if len(payload) < n + 1:
            raise WireError("payload", f"{len(payload)} bytes, need at least {n + 1}")
        version, kind, id_len, seq, stamp, pn, pe, pd, vn, ve = STATE_STRUCT.unpack_from(payload)
        if version != SCHEMA_VERSION:
            raise WireError("version", f"{version}, this build reads {SCHEMA_VERSION}")
        if kind not in KINDS:
            raise WireError("kind", f"{kind} is none of 0 (vehicle), 1 (obstacle), 2 (held)")
        if not 1 <= id_len <= MAX_ID_BYTES or len(payload) != n + id_len:
            raise WireError("id", f"length {id_len} does not match a {len(payload)}-byte payload")
        try:
            vid = payload[n:].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise WireError("id", f"not UTF-8 ({exc})") from None
        for name, v in (
            ("stamp_s", stamp),
            ("north_m", pn),
            ("east_m", pe),
            ("down_m", pd),
            ("vn_mps", vn),
            ("ve_mps", ve),
        ):
            if not math.isfinite(v):
                raise WireError(name, f"{v!r} is not finite")
        return NeighbourState(vid, kind, seq, stamp, pn, pe, pd, vn, ve)
