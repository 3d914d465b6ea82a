"""The neighbour table: latest value wins per id, a frozen snapshot per tick, the staleness rule.

The Zenoh callback calls ``offer(payload, now)``: decode (``guidance.wire``), keep it if its seq
or stamp is newer than what is held, count and drop it otherwise; it never blocks beyond a short
lock. The control tick calls ``snapshot(self_pos, now)`` which applies the staleness rule:

    age = max(now - stamp_s, now - received_at)          (conservative: latency counts)
    age <= stale_s   fresh: position extrapolated with its velocity over age
    age <= hold_s    stale: extrapolated, then moved toward us by (age - stale_s) x v_max,
                     the nearest point of its uncertainty disc (it is treated as nearer than it
                     can be); its velocity is kept
    age >  hold_s    lost: if it could now be within R_c (|r - p| - age x v_max <= R_c), the
                     vehicle brakes and reports (``lost_near``); else it is ignored for now
    age >  forget_s  forgotten (dropped, logged): an operator-level timeout for a dead body

Gates on receipt (``Gates``; each rejection counted ``gate_<name>``, docs/service.md): the stamp
within ``clock_skew_s`` of now (a state stamped in the future would win "latest" for ever), the
speed within the body's class bound (vehicles: velocity limit + wind; obstacles: the obstacle
bound), the position within the fence + R_c, the move since the held state of the same id
physically possible (its disc of reach grows with the time between the stamps), at most
``max_rate_hz`` states per id (by stamp), at most ``max_bodies`` ids (the longest silent is
evicted, counted, flagged). A rejected state never removes a body: the held state stays and ages
through the staleness rule, so a body that sends only bad data becomes stale, then lost, and
the vehicle brakes if it could be near (the worst case the bounds allow).

Held bodies (``wire.KIND_HELD``, "Leaving the fleet"): a vehicle its service handed to the
autopilot's hold says so with its last position; it is kept as a stationary body (velocity 0,
never extrapolated, never inflated, never lost, never forgotten) until a newer state of that id
comes. Only an unexplained silence ages through the rule above.

Then: its own id is dropped, bodies beyond R_c are gated out, injected bounded error
(``guidance.sensing.SensingError``, <= eps_s) is added, and the arrays for ``guidance.law``
come back.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..law import Neighbours
from ..sensing import SensingError
from ..wire import KIND_HELD, KIND_OBSTACLE, NeighbourState, WireError
from .snapcore import classify

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]
MAX_CHANGES = 1024  # row changes listed for the batch ingest (beyond: it looks at every id)


@dataclass(frozen=True)
class StaleRule:
    stale_s: float = 0.3
    hold_s: float = 2.0
    forget_s: float = 60.0
    max_speed_mps: float = 20.0


@dataclass(frozen=True)
class Gates:
    """What a neighbour state must satisfy to enter the table (docs/service.md, "Gates").

    (The defaults gate nothing; the service builds its gates from the config, ``TickLoop``.)"""

    clock_skew_s: float = math.inf  # |stamp - now| bound, future and past [s]
    vehicle_speed_mps: float = math.inf  # a vehicle's speed bound (velocity limit + wind + margin)
    obstacle_speed_mps: float = math.inf  # an obstacle's speed bound (+ margin)
    fence_m: tuple[float, float, float, float] = (-math.inf, math.inf, -math.inf, math.inf)
    jump_slack_m: float = math.inf  # allowed beyond the disc of reach since the held state [m]
    max_rate_hz: float = math.inf  # states per id per second of its own stamps
    max_bodies: int = 1 << 30  # ids held; the longest silent is evicted beyond


@dataclass(frozen=True)
class Snapshot:
    """One tick's neighbour view. ``neighbours``: law input, N = 1, K in range."""

    neighbours: Neighbours
    ids: tuple[str, ...]
    n_known: int
    n_stale: int
    lost_near: tuple[str, ...]  # quiet beyond hold_s and possibly within R_c: brake
    nearest_id: str | None
    nearest_m: float
    max_age_s: float


class NeighbourTable:
    def __init__(
        self,
        own_id: str,
        R_c: float,
        rule: StaleRule,
        sensing: SensingError | None = None,
        gates: Gates | None = None,
    ) -> None:
        self.own_id = own_id
        self.gates = gates if gates is not None else Gates()
        self.flags: set[str] = set()  # table_full while evictions happen
        self.R_c = R_c
        self.rule = rule
        self.sensing = sensing
        self._lock = threading.Lock()
        # latest value per id, one row each: north, east, vn, ve, stamp_s, received_at, seq,
        # held (1.0: KIND_HELD, a stationary body that may be silent)
        self._rows: dict[str, int] = {}
        self._ids: list[str] = []
        self._data = np.zeros((16, 8), dtype=np.float64)
        self._target_index: dict[str, int] = {}
        self.counters: Counter[str] = Counter()
        # bumped whenever an id gains, loses or changes its row (a new id, an eviction, a
        # forget), with the ids in ``_changes`` (None: too many to list): the batch ingest
        # (ingest.py, its cache in ``ingest_cache``) looks those rows up again, and only then
        self.generation = 0
        self._changes: list[str] | None = []
        self.ingest_cache: object = None

    # -- transport side -------------------------------------------------------------------------
    def offer(self, payload: bytes, now_s: float, key_id: str | None = None) -> None:
        """Decode and store (latest wins). Malformed: counted rejection, never raises.
        ``key_id``: the id of the key it came on (``fts/F/state/<id>``); a payload that speaks
        for another id is dropped and counted (``id_mismatch``, identity binding)."""
        try:
            st = NeighbourState.decode(payload)
        except WireError as exc:
            self.counters["rejected"] += 1
            if self.counters["rejected"] <= 5 or self.counters["rejected"] % 100 == 0:
                log.warning(
                    "rejected neighbour payload (%d so far): %s", self.counters["rejected"], exc
                )
            return
        if key_id is not None and st.id != key_id:
            self.counters["id_mismatch"] += 1
            if self.counters["id_mismatch"] <= 5 or self.counters["id_mismatch"] % 100 == 0:
                log.warning(
                    "dropped a state for %r sent on the key of %r (%d so far)",
                    st.id,
                    key_id,
                    self.counters["id_mismatch"],
                )
            return
        if st.id == self.own_id:
            self.counters["own"] += 1
            return
        why = self._gate_alone(st, now_s)
        if why is not None:
            self._reject(why, st)
            return
        with self._lock:
            row = self._rows.get(st.id)
            if row is not None:
                stamp, seq = self._data[row, 4], self._data[row, 6]
                if st.stamp_s < stamp or (st.stamp_s == stamp and st.seq <= seq):
                    self.counters["old"] += 1
                    return
                why = self._gate_against(st, self._data[row])
                if why is not None:
                    self._reject(why, st)
                    return
            else:
                if len(self._ids) >= self.gates.max_bodies:
                    self._evict_longest_silent(now_s)
                row = len(self._ids)
                if row == self._data.shape[0]:
                    self._data = np.concatenate([self._data, np.zeros_like(self._data)])
                self._rows[st.id] = row
                self._ids.append(st.id)
                self._changed(st.id)
            held = st.kind == KIND_HELD
            self._data[row] = (
                st.north_m,
                st.east_m,
                0.0 if held else st.vn_mps,
                0.0 if held else st.ve_mps,
                st.stamp_s,
                now_s,
                st.seq,
                1.0 if held else 0.0,
            )
        self.counters["accepted"] += 1
        if held:
            self.counters["held"] += 1

    def _changed(self, *ids: str) -> None:
        """Rows of ``ids`` changed (caller holds the lock)."""
        self.generation += 1
        ch = self._changes
        if ch is not None:
            if len(ch) >= MAX_CHANGES:
                self._changes = None
            else:
                ch.extend(ids)

    def take_changes(self) -> list[str] | None:
        """The ids whose row changed since the last call (None: too many, look at every id);
        caller holds the lock."""
        ch, self._changes = self._changes, []
        return ch

    def _gate_alone(self, st: NeighbourState, now_s: float) -> str | None:
        """The gates that need no history: stamp, speed, position."""
        g = self.gates
        if st.stamp_s > now_s + g.clock_skew_s:
            return "future"
        if st.stamp_s < now_s - g.clock_skew_s:
            return "past"
        bound = g.obstacle_speed_mps if st.kind == KIND_OBSTACLE else g.vehicle_speed_mps
        if math.hypot(st.vn_mps, st.ve_mps) > bound:
            return "speed"
        n0, n1, e0, e1 = g.fence_m
        if not (n0 <= st.north_m <= n1 and e0 <= st.east_m <= e1):
            return "outside"
        return None

    def _gate_against(self, st: NeighbourState, held: F64) -> str | None:
        """The gates against the held state of the same id: rate (by stamp) and reach."""
        g = self.gates
        dt = st.stamp_s - float(held[4])
        if dt < 1.0 / g.max_rate_hz:
            return "rate"
        bound = g.obstacle_speed_mps if st.kind == KIND_OBSTACLE else g.vehicle_speed_mps
        pn = float(held[0]) + float(held[2]) * dt
        pe = float(held[1]) + float(held[3]) * dt
        if math.hypot(st.north_m - pn, st.east_m - pe) > bound * dt + g.jump_slack_m:
            return "jump"
        return None

    def _reject(self, why: str, st: NeighbourState) -> None:
        """Counted; logged at the first and then every 100th of each kind. The held state of
        the id (if any) stays and ages through the staleness rule."""
        key = f"gate_{why}"
        self.counters[key] += 1
        n = self.counters[key]
        if n <= 3 or n % 100 == 0:
            log.warning("neighbour state of %s rejected by the %s gate (%d so far): %s",
                        st.id, why, n, st)  # fmt: skip

    def _evict_longest_silent(self, now_s: float) -> None:
        """The table is full: the id heard last the longest ago goes (caller holds the lock)."""
        n = len(self._ids)
        i = int(np.argmin(self._data[:n, 5]))
        vid = self._ids[i]
        last = n - 1
        self._data[i] = self._data[last]
        moved = self._ids[last]
        self._ids[i] = moved
        self._rows[moved] = i
        self._ids.pop()
        del self._rows[vid]
        self._changed(vid, moved)
        self.counters["evicted"] += 1
        if "table_full" not in self.flags:
            log.warning("neighbour table full (%d ids): evicting the longest silent (%s)",
                        self.gates.max_bodies, vid)  # fmt: skip
        self.flags.add("table_full")

    # -- control side ---------------------------------------------------------------------------
    def snapshot(self, self_pos_m: tuple[float, float], now_s: float) -> Snapshot:
        """Freeze the table around self_pos_m at now_s (vectorised over the bodies held)."""
        with self._lock:
            n_items = len(self._ids)
            raw = self._data[:n_items].copy()
            ids_all = list(self._ids)
        rule, R_c = self.rule, self.R_c
        if n_items == 0:
            return Snapshot(Neighbours.empty(1), (), 0, 0, (), None, math.inf, 0.0)
        sx, sy = self_pos_m
        # the staleness rule, compiled (snapcore.classify; classify_numpy is the reference);
        # held rows (column 7, KIND_HELD) have age 0: stationary where they said, silence explained
        keep_i, p2, v2, near_i, forget_i, j, nearest, n_stale, max_age = classify(
            raw, now_s, sx, sy, rule.stale_s, rule.hold_s, rule.forget_s, rule.max_speed_mps, R_c
        )
        lost_near = tuple(sorted(ids_all[i] for i in near_i.tolist())) if len(near_i) else ()
        nearest_id = ids_all[j] if j >= 0 else None
        if len(forget_i):
            self._forget([ids_all[i] for i in forget_i.tolist()], now_s)
        k = len(keep_i)
        p = p2.reshape(1, k, 2)
        v = v2.reshape(1, k, 2)
        ids = tuple([ids_all[i] for i in keep_i.tolist()])
        if self.sensing is not None and k:
            for vid in ids:
                self._target_index.setdefault(vid, len(self._target_index))
            tgt = np.array([[self._target_index[vid] for vid in ids]], dtype=np.int64)
            ep, ev = self.sensing.draw(np.zeros(1, np.int64), tgt)
            p = p + ep
            v = v + ev
        return Snapshot(
            Neighbours(p, v, np.ones((1, k), dtype=bool)),
            ids,
            n_items,
            n_stale,
            lost_near,
            nearest_id,
            nearest,
            max_age,
        )

    def _forget(self, ids: list[str], now_s: float) -> None:
        with self._lock:
            for vid in ids:
                row = self._rows.get(vid)
                if row is None:
                    continue
                stamp, received = self._data[row, 4], self._data[row, 5]
                if max(now_s - stamp, now_s - received) <= self.rule.forget_s:
                    continue  # it spoke again meanwhile
                last = len(self._ids) - 1  # move the last row into the hole
                self._data[row] = self._data[last]
                moved = self._ids[last]
                self._ids[row] = moved
                self._rows[moved] = row
                self._ids.pop()
                del self._rows[vid]
                self._changed(vid, moved)
                log.warning("forgot neighbour %s: silent for > %g s", vid, self.rule.forget_s)
                self.counters["forgotten"] += 1

    def ages(self, now_s: float) -> dict[str, float]:
        with self._lock:
            return {
                vid: round(max(now_s - self._data[i, 4], now_s - self._data[i, 5], 0.0), 3)
                for vid, i in self._rows.items()
            }
