"""The tick loop: position sample -> controller -> streamer -> publish (and record).

Runs in the receive thread, once per LOCAL_POSITION_NED: drain the neighbour states waiting on
the bus, freeze the neighbour snapshot around the new estimate (two-phase tick), one
``Controller.tick``, hand the setpoint to the streamer (sent at once), publish our state, write
the record row. Whether the tick commands (``active``) is the session's to say.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

from ..errors import GuidanceError
from ..law import Neighbours
from ..sensing import SensingError
from ..wire import KIND_HELD, KIND_VEHICLE, STATE_STRUCT, NeighbourState, encode_state, state_key
from .bus import Bus
from .config import ServiceConfig
from .controller import Controller, TickResult
from .ingest import gate_vector, offer_keyed
from .link import Link, PositionSample
from .neighbours import NeighbourTable, Snapshot, StaleRule
from .records import RunRecord
from .streamer import Streamer

log = logging.getLogger(__name__)

LATENCY_WINDOW = 5000  # loop latencies kept for the status percentiles
HELD_SPEED_MPS = 0.5  # handed to the hold mode and slower than this: published as held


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
            cfg.neighbour_gates(),
        )
        self._gate_vector = gate_vector(self.table)
        # our own state's key and id bytes, checked once (wire.state_key, NeighbourState.encode);
        # an id they refuse is refused at each publish as before (counted publish_error)
        try:
            self._state_key: str | None = state_key(cfg.fleet.name, vehicle_id)
            self._raw_id = NeighbourState(vehicle_id, KIND_VEHICLE, 0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                          0.0).encode()[STATE_STRUCT.size :]  # fmt: skip
        except (GuidanceError, ValueError):
            self._state_key, self._raw_id = None, b""
        self._tick_period_s = 1.0 / cfg.position_hz
        self._first_tick_s: float | None = None
        self._ingest_lock = threading.Lock()  # the tick's drain, the main thread's idle one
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
        # geofence on the actual position (docs/service.md, "Geofence")
        self.goal_m: tuple[float, float] | None = None  # the accepted goal (api.Goals')
        self.fence_breach = False
        self.hold_request: str | None = None  # for the main thread: hand over to hold, why
        # leaving the fleet (docs/service.md): True while the autopilot's hold mode has the
        # vehicle (the service's to say); once slow, our states go out as KIND_HELD
        self.parked: Callable[[], bool] = lambda: False
        self.held_published = 0  # KIND_HELD states published since the last normal one

    def on_states(self, keys: list[str], payloads: list[bytes]) -> None:
        """The neighbour states waiting on the bus (``Bus.subscribe_polled``), in order: into
        the table as one batch (``offer``'s semantics, compiled: ingest.py). Received-at is
        one time for the batch, taken after the drain (no state is stamped after it)."""
        with self._ingest_lock:
            offer_keyed(self.table, keys, payloads, self.wall(), self._gate_vector)

    def _count_tick(self, now_s: float) -> None:
        """``ticks`` (samples that produced a setpoint) and ``missed_ticks``: the control
        periods (1 / position_hz) since the first tick in which none ran, by the monotonic
        clock: a late or silent autopilot / simulator, dropped or rejected samples and a service
        that falls behind all count (docs/service.md,
        "Missed ticks"; fts-swarm reports the share)."""
        if self._first_tick_s is None:
            self._first_tick_s = now_s
        c = self.counters
        c["ticks"] += 1
        expected = int((now_s - self._first_tick_s) / self._tick_period_s) + 1
        if expected - c["ticks"] > c["missed_ticks"]:
            c["missed_ticks"] = expected - c["ticks"]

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
        t_tick = time.monotonic()
        if self.bus is not None:
            self.bus.poll()  # neighbour states waiting since the last tick: on_states
        self._geofence(ctl, s)
        res = ctl.tick(s, self._neighbours_at, active, self.brake_requested)
        if ctl.unreliable and "position_unreliable" not in self.flags:
            self.flags.add("position_unreliable")
            self.counters["position_unreliable"] += 1
            n = ctl.counters["gate_jump"]
            log.error("%s: own position unreliable: LOCAL_POSITION_NED jumps beyond reach for "
                      ">= %g s (%d samples rejected)", self.id, ctl.gate.unreliable_s, n)  # fmt: skip
            if active:
                self.hold_request = "own position unreliable (samples.gate_jump)"
        elif not ctl.unreliable and res is not None:
            self.flags.discard("position_unreliable")
        if res is None:
            return
        self._count_tick(t_tick)  # a tick ran: a setpoint computed
        if self.streamer.streaming and self.streamer.submit(res.setpoint) and s.rx_t > 0.0:
            # sample's bytes arrived -> setpoint handed to the write (link.tx_t): the loop latency
            self.latency_us.append((max(self.link.tx_t, s.rx_t) - s.rx_t) * 1e6)
        self.last = res
        self._publish_state(res)
        if self.record is not None:
            try:
                self.record.write(res, self.wall(), active, ctl.goal_m)
            except (OSError, ValueError) as exc:
                self.record_failed(exc)

    # -- the record: a degradation when it cannot be written, never a crash -------------------
    def record_failed(self, exc: BaseException, path: object = None) -> None:
        """The record cannot be written (disk full, file gone): stop recording, say so once,
        flag ``record_failed`` and count ``record_error``; the vehicle flies on."""
        self.counters["record_error"] += 1
        if "record_failed" not in self.flags:
            self.flags.add("record_failed")
            path = path if path is not None else getattr(self.record, "path", "?")
            log.error("%s: record %s cannot be written (%s): recording stopped, flying on",
                      self.id, path, exc)  # fmt: skip
        rec, self.record = self.record, None
        if rec is not None:
            try:
                rec.close()
            except (OSError, ValueError):
                pass

    def poll_record(self) -> None:
        """Flush rows still waiting when the ticks have stopped (at most 1 / flush_hz late)."""
        if self.record is not None:
            try:
                self.record.poll()
            except (OSError, ValueError) as exc:
                self.record_failed(exc)

    def close_record(self) -> None:
        if self.record is not None:
            try:
                self.record.close()
            except (OSError, ValueError) as exc:
                self.record_failed(exc)

    def set_goal(self, goal_m: tuple[float, float]) -> None:
        """The accepted goal; while the vehicle is outside the fence it waits for the return."""
        self.goal_m = goal_m
        if self.controller is not None and not self.fence_breach:
            self.controller.goal_m = goal_m

    def _geofence(self, ctl: Controller, s: PositionSample) -> None:
        """The fence on the measured position: more than margin_m outside -> fly back (the
        law's goal becomes the nearest point margin_m inside, so collision avoidance stays on)
        or ask the main thread for hold; inside the fence again -> the accepted goal."""
        g = self.cfg.fleet.geofence
        n, e, _ = ctl.to_fleet(s)
        if not (math.isfinite(n) and math.isfinite(e)):
            return
        out = g.outside_m(n, e)
        if not self.fence_breach and out > g.margin_m:
            self.fence_breach = True
            self.flags.add("outside_geofence")
            self.counters["geofence_breach"] += 1
            if self.goal_m is None:
                self.goal_m = ctl.goal_m
            log.warning("%s: %.1f m outside the geofence at (%.1f, %.1f): %s", self.id, out, n,
                        e, "flying back inside" if g.breach_action == "return" else "hold")  # fmt: skip
            if g.breach_action == "hold":
                self.hold_request = f"{out:.1f} m outside the geofence"
        elif self.fence_breach and out == 0.0:
            self.fence_breach = False
            self.flags.discard("outside_geofence")
            log.info("%s: inside the geofence again", self.id)
            if self.goal_m is not None:
                ctl.goal_m = self.goal_m
        if self.fence_breach:
            self.counters["geofence_ticks"] += 1
            if g.breach_action == "return":
                ctl.goal_m = g.return_point(n, e)

    def _publish_state(self, r: TickResult) -> None:
        if self.bus is None:
            return
        self._seq += 1
        kind, (vn, ve) = KIND_VEHICLE, r.velocity_estimate_mps
        # an own position we do not trust is never announced as a body that stops ageing
        trusted = "position_unreliable" not in self.flags
        if trusted and self.parked() and math.hypot(vn, ve) <= HELD_SPEED_MPS:
            kind, vn, ve = KIND_HELD, 0.0, 0.0  # stationary in the hold: silence explained
            self.held_published += 1
        else:
            self.held_published = 0
        try:
            key = self._state_key
            if key is None:  # raises WireError naming the key or the id
                key = state_key(self.cfg.fleet.name, self.id)
                NeighbourState(self.id, kind, self._seq, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).encode()
            payload = encode_state(self._raw_id, kind, self._seq, self.wall(), r.y_m[0], r.y_m[1],
                                   r.down_m, vn, ve)  # fmt: skip
            self.bus.publish(key, payload)
        except (GuidanceError, ValueError) as exc:
            self.counters["publish_error"] += 1
            log.warning("state not published: %s", exc)

    def down_m(self) -> float | None:
        """The latest measured down [m, fleet frame], None before the first tick."""
        last = self.last
        return None if last is None else last.down_m
