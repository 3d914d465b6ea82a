"""The neighbour states of one tick, taken in as a batch (the service's hot path, compiled).

At 50 Hz with 50 neighbours the control tick drains ~50 states from the bus per tick; handing
each to ``NeighbourTable.offer`` (decode into a dataclass, the gates in Python, a numpy row
write) was most of the service's CPU. ``offer_batch`` keeps the exact semantics of ``offer``
applied to the states in arrival order, but does the common case in one compiled pass:

- a well-formed payload (schema version, kind, id length, every field finite) whose key id is
  its payload id, for an id the table holds already, that passes every gate (``_gate_alone``:
  stamp within ``clock_skew_s``, speed, fence; ``_gate_against``: rate, reach) and is newer than
  the held state (by stamp, then seq): stored, counted ``accepted``, in ``_kernel``;
- anything else (a malformed payload, an id mismatch, our own id, a new id, a rejection, an old
  state) stops the compiled pass at that state, which goes through ``offer`` itself (so every
  counter, log line, eviction and new row is ``offer``'s own), and the pass resumes after it.

The pass reads the payloads as the bus hands them (``offer_keyed``: the keys and the payloads
of a drain, ``Bus.subscribe_polled``), joined into one byte array: no Python object per state.
A key's id bytes (for the identity binding, compared byte for byte with the payload's id) and
its table row come from ``_KeyCache``; the rows are looked up again only when the table says
they moved (``NeighbourTable.generation`` / ``take_changes``).

So ``offer`` stays the one definition (and the readable reference: tests/test_service_ingest.py
holds the two to the same table and counters), and the batch only skips its Python for states
it would have accepted unchanged. The received-at time is one ``now`` for the batch (taken
after the bus was drained, so no state is stamped after it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import accumulate

import numpy as np
from numba import njit
from numpy.typing import NDArray

from ..wire import KIND_OBSTACLE, KIND_VEHICLE, MAX_ID_BYTES, SCHEMA_VERSION, STATE_STRUCT
from .neighbours import NeighbourTable

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

HEAD = STATE_STRUCT.size
# STATE_STRUCT "<BBHIdddfff", field by field (a test checks the two agree; the kernel reads
# the same offsets: version 0, kind 1, id length 2, seq 4, stamp 8, north 16, east 24, down
# 32, vn 36, ve 40)
HEAD_DTYPE = np.dtype(
    [("version", "u1"), ("kind", "u1"), ("id_len", "<u2"), ("seq", "<u4"), ("stamp", "<f8"),
     ("pn", "<f8"), ("pe", "<f8"), ("pd", "<f4"), ("vn", "<f4"), ("ve", "<f4")]
)  # fmt: skip
NEEDS_OFFER = -1  # row codes besides a table row: offer decides; our own id (key and payload)
OWN = -2


@njit(cache=True, inline="always")
def _f64(blob: NDArray[np.uint8], o: int, sc: NDArray[np.uint8], f8: F64) -> float:
    """The little-endian float64 at blob[o:o + 8] (copied into the scratch ``sc`` that ``f8``
    views: no alignment assumed)."""
    for t in range(8):
        sc[t] = blob[o + t]
    return float(f8[0])


@njit(cache=True, inline="always")
def _f32(blob: NDArray[np.uint8], o: int, sc: NDArray[np.uint8], f4: NDArray[np.float32]) -> float:
    for t in range(4):
        sc[t] = blob[o + t]
    return float(f4[0])


@njit(cache=True)
def _kernel(
    start: int,
    blob: NDArray[np.uint8],
    off: I64,
    kidx: I64,
    krow: I64,
    kid: NDArray[np.uint8],
    klen: I64,
    data: F64,
    now: float,
    gates: F64,
) -> tuple[int, int, int]:
    """Store states start.. until one needs ``offer``; returns (its index or n, states stored,
    own states dropped). State i is ``blob[off[i]:off[i + 1]]`` (the payload as sent), on the
    key ``kidx[i]`` (``_KeyCache``: the key's id bytes ``kid[k, :klen[k]]``, the table row of
    that id ``krow[k]``, NEEDS_OFFER or OWN).
    ``gates``: clock_skew_s, vehicle_speed_mps, obstacle_speed_mps, n0, n1, e0, e1,
    jump_slack_m, max_rate_hz (``neighbours.Gates``)."""
    n = kidx.shape[0]
    stored = 0
    skew, v_speed, o_speed = gates[0], gates[1], gates[2]
    n0, n1, e0, e1 = gates[3], gates[4], gates[5], gates[6]
    slack, rate = gates[7], gates[8]
    own = 0
    sc8 = np.empty(8, np.uint8)
    f8 = sc8.view(np.float64)
    sc4 = np.empty(4, np.uint8)
    f4 = sc4.view(np.float32)
    for i in range(start, n):
        k = kidx[i]
        r = krow[k]
        if r == NEEDS_OFFER:  # unknown id, a key that names no id
            return i, stored, own
        o = off[i]
        length = off[i + 1] - o
        if length <= HEAD:  # short: offer's "rejected"
            return i, stored, own
        kd = blob[o + 1]
        if blob[o] != SCHEMA_VERSION or (kd != KIND_VEHICLE and kd != KIND_OBSTACLE):
            return i, stored, own
        m = int(blob[o + 2]) | (int(blob[o + 3]) << 8)
        if m < 1 or m > MAX_ID_BYTES or length != HEAD + m:
            return i, stored, own
        # identity binding: the payload's id is its key's, byte for byte (so also UTF-8)
        if m != klen[k]:
            return i, stored, own
        for t in range(m):
            if blob[o + HEAD + t] != kid[k, t]:
                return i, stored, own
        q = float(
            int(blob[o + 4]) | (int(blob[o + 5]) << 8) | (int(blob[o + 6]) << 16)
            | (int(blob[o + 7]) << 24)
        )  # fmt: skip
        s = _f64(blob, o + 8, sc8, f8)
        x = _f64(blob, o + 16, sc8, f8)
        y = _f64(blob, o + 24, sc8, f8)
        z = _f32(blob, o + 32, sc4, f4)
        u = _f32(blob, o + 36, sc4, f4)
        w = _f32(blob, o + 40, sc4, f4)
        if not (
            math.isfinite(s) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            and math.isfinite(u) and math.isfinite(w)
        ):  # fmt: skip
            return i, stored, own
        if r == OWN:  # well formed, on our own key: dropped, counted (offer's "own")
            own += 1
            continue
        # _gate_alone
        if s > now + skew or s < now - skew:
            return i, stored, own
        bound = v_speed if kd == KIND_VEHICLE else o_speed
        if math.hypot(u, w) > bound:
            return i, stored, own
        if not (n0 <= x <= n1 and e0 <= y <= e1):
            return i, stored, own
        # newer than the held state
        held_stamp, held_seq = data[r, 4], data[r, 6]
        if s < held_stamp or (s == held_stamp and q <= held_seq):
            return i, stored, own
        # _gate_against
        dt = s - held_stamp
        if dt < 1.0 / rate:
            return i, stored, own
        px = data[r, 0] + data[r, 2] * dt
        py = data[r, 1] + data[r, 3] * dt
        if math.hypot(x - px, y - py) > bound * dt + slack:
            return i, stored, own
        data[r, 0] = x
        data[r, 1] = y
        data[r, 2] = u
        data[r, 3] = w
        data[r, 4] = s
        data[r, 5] = now
        data[r, 6] = q
        data[r, 7] = 0.0  # a normal state: not held (neighbours.py, KIND_HELD goes to offer)
        stored += 1
    return n, stored, own


MAX_KEYS = 8192  # keys remembered by a _KeyCache (then it starts again)
CHUNK = 2048  # states mapped at a time: twice that (a reset's repeats) stays below MAX_KEYS


class _Index(dict[str, int]):
    """key -> its index in the cache; a new key is entered on first sight (``__missing__``)."""

    def __init__(self, cache: _KeyCache) -> None:
        super().__init__()
        self.cache = cache

    def __missing__(self, key: str) -> int:
        return self.cache.add(key)


class _KeyCache:
    """What the batch ingest knows of each key it has seen, so a state costs no Python: the
    key's id (its last chunk, ``fts/F/state/<id>``) as UTF-8 bytes for the identity binding, and
    the table row of that id. The rows follow the table: ``refresh`` (under the table's lock)
    looks again the ids whose row changed (``NeighbourTable.take_changes``)."""

    def __init__(self, own_id: str) -> None:
        self.own = own_id
        self.reset()

    def reset(self) -> None:
        self.index = _Index(self)
        self.ids: list[str | None] = []
        self.by_id: dict[str, list[int]] = {}
        cap = 64
        self.kid = np.zeros((cap, MAX_ID_BYTES), np.uint8)
        self.klen = np.zeros(cap, np.int64)
        self.krow = np.full(cap, NEEDS_OFFER, np.int64)
        self.new: list[int] = []
        self.gen = -1  # the table generation the rows are valid at (-1: none)
        self.epoch = getattr(self, "epoch", -1) + 1

    def add(self, key: str) -> int:
        if len(self.ids) >= MAX_KEYS:  # a flood of fresh keys: forget them all, start again
            self.reset()
        k = len(self.ids)
        if k == self.krow.shape[0]:
            self.kid = np.concatenate([self.kid, np.zeros_like(self.kid)])
            self.klen = np.concatenate([self.klen, np.zeros_like(self.klen)])
            self.krow = np.concatenate([self.krow, np.full_like(self.krow, NEEDS_OFFER)])
        vid: str | None = key.rpartition("/")[2]
        try:
            raw = vid.encode("utf-8") if vid is not None else b""
        except UnicodeEncodeError:
            raw = b""
        if 1 <= len(raw) <= MAX_ID_BYTES:
            self.kid[k, : len(raw)] = np.frombuffer(raw, np.uint8)
            self.klen[k] = len(raw)
            self.by_id.setdefault(vid, []).append(k)  # type: ignore[arg-type]
        else:  # no payload can match it: offer decides (and counts the mismatch)
            vid = None
            self.klen[k] = -1
        self.ids.append(vid)
        self.krow[k] = NEEDS_OFFER
        self.new.append(k)
        self.index[key] = k
        return k

    def indices(self, keys: Sequence[str]) -> I64:
        """The index of each key (at most CHUNK keys: one reset at most while mapping them,
        and none while mapping them again)."""
        n = len(keys)
        for _ in range(3):
            epoch = self.epoch
            kidx = np.fromiter(map(self.index.__getitem__, keys), np.int64, n)
            if self.epoch == epoch:  # no reset while mapping: every index is of this cache
                return kidx
        raise RuntimeError(f"key cache reset on every pass over {n} keys")

    def _look(self, table: NeighbourTable, k: int) -> None:
        vid = self.ids[k]
        if vid is None:
            self.krow[k] = NEEDS_OFFER
        elif vid == self.own:
            self.krow[k] = OWN
        else:
            self.krow[k] = table._rows.get(vid, NEEDS_OFFER)

    def refresh(self, table: NeighbourTable) -> None:
        """The rows again where they may have moved (caller holds the table's lock)."""
        if table.generation != self.gen:
            changed = table.take_changes()
            if changed is None or self.gen < 0:
                for k in range(len(self.ids)):
                    self._look(table, k)
            else:
                for vid in changed:
                    for k in self.by_id.get(vid, ()):
                        self._look(table, k)
            self.gen = table.generation
        if self.new:
            for k in self.new:
                self._look(table, k)
            self.new.clear()


def gate_vector(table: NeighbourTable) -> F64:
    g = table.gates
    return np.array(
        [g.clock_skew_s, g.vehicle_speed_mps, g.obstacle_speed_mps, *g.fence_m, g.jump_slack_m,
         g.max_rate_hz],
        dtype=np.float64,
    )  # fmt: skip


def offer_batch(
    table: NeighbourTable, items: Sequence[tuple[str, bytes]], now_s: float, gates: F64
) -> None:
    """``table.offer(payload, now_s, key_id)`` for each (key, payload), in order (key_id: the
    key's last chunk, ``fts/F/state/<id>``)."""
    offer_keyed(table, [k for k, _ in items], [p for _, p in items], now_s, gates)


def offer_keyed(
    table: NeighbourTable,
    keys: Sequence[str],
    payloads: Sequence[bytes],
    now_s: float,
    gates: F64,
) -> None:
    """``offer_batch`` of the states ``payloads[i]`` on ``keys[i]`` (as the bus drains them:
    ``Bus.subscribe_polled``). One thread at a time per table."""
    cache = table.ingest_cache
    if not isinstance(cache, _KeyCache):
        cache = table.ingest_cache = _KeyCache(table.own_id)
    for c in range(0, len(payloads), CHUNK):  # in order, CHUNK at a time (_KeyCache.indices)
        _offer_chunk(table, cache, keys[c : c + CHUNK], payloads[c : c + CHUNK], now_s, gates)


def _offer_chunk(
    table: NeighbourTable,
    cache: _KeyCache,
    keys: Sequence[str],
    payloads: Sequence[bytes],
    now_s: float,
    gates: F64,
) -> None:
    n = len(payloads)
    if n == 0:
        return
    kidx = cache.indices(keys)
    blob = np.frombuffer(b"".join(payloads), np.uint8)
    off = np.fromiter(accumulate(map(len, payloads), initial=0), np.int64, n + 1)
    i = 0
    counters = table.counters
    while i < n:
        with table._lock:  # rows looked up and written under the table's lock (offer's too)
            cache.refresh(table)
            j, stored, own = _kernel(i, blob, off, kidx, cache.krow, cache.kid, cache.klen,
                                     table._data, now_s, gates)  # fmt: skip
        if stored:
            counters["accepted"] += stored
        if own:
            counters["own"] += own
        if j < n:
            table.offer(payloads[j], now_s, keys[j].rpartition("/")[2])
        i = j + 1
