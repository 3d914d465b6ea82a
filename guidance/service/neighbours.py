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
from ..wire import NeighbourState, WireError

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class StaleRule:
    stale_s: float = 0.3
    hold_s: float = 2.0
    forget_s: float = 60.0
    max_speed_mps: float = 20.0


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
    ) -> None:
        self.own_id = own_id
        self.R_c = R_c
        self.rule = rule
        self.sensing = sensing
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[NeighbourState, float]] = {}
        self._target_index: dict[str, int] = {}
        self.counters: Counter[str] = Counter()

    # -- transport side -------------------------------------------------------------------------
    def offer(self, payload: bytes, now_s: float) -> None:
        """Decode and store (latest wins). Malformed: counted rejection, never raises."""
        try:
            st = NeighbourState.decode(payload)
        except WireError as exc:
            self.counters["rejected"] += 1
            if self.counters["rejected"] <= 5 or self.counters["rejected"] % 100 == 0:
                log.warning(
                    "rejected neighbour payload (%d so far): %s", self.counters["rejected"], exc
                )
            return
        if st.id == self.own_id:
            self.counters["own"] += 1
            return
        with self._lock:
            held = self._latest.get(st.id)
            if held is not None and (
                st.stamp_s < held[0].stamp_s
                or (st.stamp_s == held[0].stamp_s and st.seq <= held[0].seq)
            ):
                self.counters["old"] += 1
                return
            self._latest[st.id] = (st, now_s)
        self.counters["accepted"] += 1

    # -- control side ---------------------------------------------------------------------------
    def snapshot(self, self_pos_m: tuple[float, float], now_s: float) -> Snapshot:
        with self._lock:
            items = list(self._latest.items())
        rule, R_c = self.rule, self.R_c
        pos: list[tuple[float, float]] = []
        vel: list[tuple[float, float]] = []
        ids: list[str] = []
        lost_near: list[str] = []
        n_stale = 0
        nearest_id, nearest = None, math.inf
        max_age = 0.0
        forget: list[str] = []
        sx, sy = self_pos_m
        for vid, (st, received_at) in items:
            age = max(now_s - st.stamp_s, now_s - received_at, 0.0)
            max_age = max(max_age, age)
            if age > rule.forget_s:
                forget.append(vid)
                continue
            if age > rule.hold_s:
                d_last = math.hypot(sx - st.north_m, sy - st.east_m)
                if d_last - age * rule.max_speed_mps <= R_c:
                    lost_near.append(vid)
                continue
            px = st.north_m + st.vn_mps * age
            py = st.east_m + st.ve_mps * age
            dx, dy = sx - px, sy - py
            d = math.hypot(dx, dy)
            if age > rule.stale_s:
                n_stale += 1
                grow = min((age - rule.stale_s) * rule.max_speed_mps, d)
                if d > 0.0:
                    px += dx / d * grow
                    py += dy / d * grow
                d -= grow
            if d < nearest:
                nearest, nearest_id = d, vid
            if d > R_c:
                continue
            ids.append(vid)
            pos.append((px, py))
            vel.append((st.vn_mps, st.ve_mps))
        if forget:
            with self._lock:
                for vid in forget:
                    held = self._latest.get(vid)
                    if (
                        held is not None
                        and max(now_s - held[0].stamp_s, now_s - held[1]) > rule.forget_s
                    ):
                        del self._latest[vid]
                        log.warning("forgot neighbour %s: silent for > %g s", vid, rule.forget_s)
                        self.counters["forgotten"] += 1
        k = len(ids)
        p = np.array(pos, dtype=np.float64).reshape(1, k, 2)
        v = np.array(vel, dtype=np.float64).reshape(1, k, 2)
        if self.sensing is not None and k:
            for vid in ids:
                self._target_index.setdefault(vid, len(self._target_index))
            tgt = np.array([[self._target_index[vid] for vid in ids]], dtype=np.int64)
            ep, ev = self.sensing.draw(np.zeros(1, np.int64), tgt)
            p = p + ep
            v = v + ev
        return Snapshot(
            Neighbours(p, v, np.ones((1, k), dtype=bool)),
            tuple(ids),
            len(items),
            n_stale,
            tuple(sorted(lost_near)),
            nearest_id,
            nearest,
            max_age,
        )

    def ages(self, now_s: float) -> dict[str, float]:
        with self._lock:
            return {
                vid: max(now_s - st.stamp_s, now_s - r, 0.0)
                for vid, (st, r) in self._latest.items()
            }
