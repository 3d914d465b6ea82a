"""The tick loop: position sample -> controller -> streamer -> publish (and record).

Runs in the receive thread, once per LOCAL_POSITION_NED: drain the neighbour states waiting on
the bus, freeze the neighbour snapshot around the new estimate (two-phase tick), one
``Controller.tick``, hand the setpoint to the streamer (sent at once), publish our state, write
the record row. Whether the tick commands (``active``) is the session's to say.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Callable

from ..errors import GuidanceError
from ..law import Neighbours
from ..sensing import SensingError
from ..wire import KIND_VEHICLE, NeighbourState, state_key
from .bus import Bus
from .config import ServiceConfig
from .controller import Controller, TickResult
from .link import Link, PositionSample
from .neighbours import NeighbourTable, Snapshot, StaleRule
from .records import RunRecord
from .streamer import Streamer

log = logging.getLogger(__name__)

LATENCY_WINDOW = 5000  # loop latencies kept for the status percentiles


class TickLoop:
    def __init__(
        self,
        cfg: ServiceConfig,
        vehicle_id: str,
        link: Link,
        bus: Bus | None,
        streamer: Streamer,
        record: RunRecord | None,
        wall: Callable[[], float],
    ) -> None:
        self.cfg = cfg
        self.id = vehicle_id
        self.link = link
        self.bus = bus
        self.streamer = streamer
        self.record = record
        self.wall = wall
        sens = cfg.sensing
        self.table = NeighbourTable(
            vehicle_id,
            cfg.law.R_c,
            StaleRule(
                cfg.neighbours.stale_s,
                cfg.neighbours.hold_s,
                cfg.neighbours.forget_s,
                cfg.neighbours.max_speed_mps,
            ),
            None
            if sens.model == "none"
            else SensingError(sens.model, sens.pos_bound_m, sens.vel_bound_mps, 1, 0, sens.seed),
        )
        self.controller: Controller | None = None
        self.first_sample: PositionSample | None = None  # before the controller exists
        self.brake_requested = False
        self.last: TickResult | None = None
        self.last_snapshot: Snapshot | None = None
        self.latency_us: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.flags: set[str] = set()
        self.counters: Counter[str] = Counter()
        self._seq = 0
        self._reported_lost: set[str] = set()

    def on_state(self, key: str, payload: bytes) -> None:
        """A neighbour's state from the bus: stored, latest wins (neighbours.py); its payload
        id must be its key's (``fts/F/state/<id>``)."""
        self.table.offer(payload, self.wall(), key.rpartition("/")[2])

    def _neighbours_at(self, r_hat: tuple[float, float]) -> tuple[Neighbours, bool]:
        snap = self.table.snapshot(r_hat, self.wall())
        self.last_snapshot = snap
        for vid in snap.lost_near:
            if vid not in self._reported_lost:
                self._reported_lost.add(vid)
                log.warning(
                    "%s: neighbour %s silent > %g s and possibly within R_c: braking",
                    self.id,
                    vid,
                    self.cfg.neighbours.hold_s,
                )
        if snap.lost_near:
            self.flags.add("neighbour_lost")
        else:
            self.flags.discard("neighbour_lost")
            self._reported_lost.clear()
        return snap.neighbours, bool(snap.lost_near)

    def on_sample(self, s: PositionSample, active: bool) -> None:
        """One control tick (or, before the controller exists, keep the sample for setup)."""
        ctl = self.controller
        if ctl is None:
            self.first_sample = s
            return
        if self.bus is not None:
            self.bus.poll()  # neighbour states waiting since the last tick (bus.py)
        res = ctl.tick(s, self._neighbours_at, active, self.brake_requested)
        if res is None:
            return
        if self.streamer.streaming and self.streamer.submit(res.setpoint) and s.rx_t > 0.0:
            # sample's bytes arrived -> setpoint handed to the write (link.tx_t): the loop latency
            self.latency_us.append((max(self.link.tx_t, s.rx_t) - s.rx_t) * 1e6)
        self.last = res
        self._publish_state(res)
        if self.record is not None:
            self.record.write(res, self.wall(), active, ctl.goal_m)

    def _publish_state(self, r: TickResult) -> None:
        if self.bus is None:
            return
        self._seq += 1
        st = NeighbourState(
            self.id, KIND_VEHICLE, self._seq, self.wall(), r.y_m[0], r.y_m[1], r.down_m,
            r.velocity_estimate_mps[0], r.velocity_estimate_mps[1],
        )  # fmt: skip
        try:
            self.bus.publish(state_key(self.cfg.fleet.name, self.id), st.encode())
        except (GuidanceError, ValueError) as exc:
            self.counters["publish_error"] += 1
            log.warning("state not published: %s", exc)

    def down_m(self) -> float | None:
        """The latest measured down [m, fleet frame], None before the first tick."""
        last = self.last
        return None if last is None else last.down_m
