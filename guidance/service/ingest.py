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

So ``offer`` stays the one definition (and the readable reference: tests/test_service_ingest.py
holds the two to the same table and counters), and the batch only skips its Python for states
it would have accepted unchanged. The received-at time is one ``now`` for the batch (taken
after the bus was drained, so no state is stamped after it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit
from numpy.typing import NDArray

from ..wire import KIND_OBSTACLE, KIND_VEHICLE, MAX_ID_BYTES, SCHEMA_VERSION, STATE_STRUCT
from .neighbours import NeighbourTable

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

HEAD = STATE_STRUCT.size
# STATE_STRUCT "<BBHIdddfff", field by field (a test checks the two agree)
HEAD_DTYPE = np.dtype(
    [("version", "u1"), ("kind", "u1"), ("id_len", "<u2"), ("seq", "<u4"), ("stamp", "<f8"),
     ("pn", "<f8"), ("pe", "<f8"), ("pd", "<f4"), ("vn", "<f4"), ("ve", "<f4")]
)  # fmt: skip
_BLANK = bytes(HEAD)
NEEDS_OFFER = -1  # row codes besides a table row: offer decides; our own id (key and payload)
OWN = -2


@njit(cache=True)
def _kernel(
    start: int,
    version: NDArray[np.uint8],
    kind: NDArray[np.uint8],
    id_len: NDArray[np.uint16],
    seq: NDArray[np.uint32],
    stamp: F64,
    pn: F64,
    pe: F64,
    pd: NDArray[np.float32],
    vn: NDArray[np.float32],
    ve: NDArray[np.float32],
    length: I64,
    row: I64,
    data: F64,
    now: float,
    gates: F64,
) -> tuple[int, int, int]:
    """Store states start.. until one needs ``offer``; returns (its index or n, states stored,
    own states dropped).
    ``gates``: clock_skew_s, vehicle_speed_mps, obstacle_speed_mps, n0, n1, e0, e1,
    jump_slack_m, max_rate_hz (``neighbours.Gates``)."""
    n = stamp.shape[0]
    stored = 0
    skew, v_speed, o_speed = gates[0], gates[1], gates[2]
    n0, n1, e0, e1 = gates[3], gates[4], gates[5], gates[6]
    slack, rate = gates[7], gates[8]
    own = 0
    for i in range(start, n):
        r = row[i]
        if r == NEEDS_OFFER:  # unknown id, key / payload id mismatch, short payload
            return i, stored, own
        k = kind[i]
        if version[i] != SCHEMA_VERSION or (k != KIND_VEHICLE and k != KIND_OBSTACLE):
            return i, stored, own
        m = int(id_len[i])
        if m < 1 or m > MAX_ID_BYTES or length[i] != HEAD + m:
            return i, stored, own
        s = stamp[i]
        x, y, z = pn[i], pe[i], float(pd[i])
        u, w = float(vn[i]), float(ve[i])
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
        bound = v_speed if k == KIND_VEHICLE else o_speed
        if math.hypot(u, w) > bound:
            return i, stored, own
        if not (n0 <= x <= n1 and e0 <= y <= e1):
            return i, stored, own
        # newer than the held state
        held_stamp, held_seq = data[r, 4], data[r, 6]
        q = float(seq[i])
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
    n = len(items)
    if n == 0:
        return
    heads = [p[:HEAD] if len(p) >= HEAD else _BLANK for _, p in items]
    length = np.fromiter((len(p) for _, p in items), np.int64, n)
    h = np.frombuffer(b"".join(heads), HEAD_DTYPE)
    # contiguous copies: one layout whatever n, so one compiled signature (the cached one)
    ver, kind, id_len, seq, stamp, pn, pe, pd, vn, ve = (
        h[f].copy() for f in HEAD_DTYPE.names or ()
    )
    i = 0
    row = np.empty(0, np.int64)
    shape = (-1, -1)
    while i < n:
        with table._lock:  # rows looked up and written under the table's lock (offer's too)
            # the rows move only with a new id or an eviction (offer, under this lock): look
            # them up again then, not after every state offer decides
            now_shape = (len(table._ids), table.counters["evicted"])
            if now_shape != shape:
                row, shape = _rows(table, items, i), now_shape
            j, stored, own = _kernel(i, ver, kind, id_len, seq, stamp, pn, pe, pd, vn, ve, length,
                                     row, table._data, now_s, gates)  # fmt: skip
        if stored:
            table.counters["accepted"] += stored
        if own:
            table.counters["own"] += own
        if j < n:
            key, payload = items[j]
            table.offer(payload, now_s, key.rpartition("/")[2])
        i = j + 1


def _rows(table: NeighbourTable, items: Sequence[tuple[str, bytes]], start: int) -> I64:
    """The table row of each state's id (from ``start``): NEEDS_OFFER where ``offer`` must
    decide, OWN for our own id on our own key."""
    rows = table._rows
    own = table.own_id
    out = np.full(len(items), NEEDS_OFFER, np.int64)
    for i in range(start, len(items)):
        key, p = items[i]
        if len(p) <= HEAD:
            continue
        try:
            vid = p[HEAD:].decode("utf-8")
        except UnicodeDecodeError:
            continue
        if key.rpartition("/")[2] == vid:  # the key's id is the payload's
            out[i] = OWN if vid == own else rows.get(vid, NEEDS_OFFER)
    return out
