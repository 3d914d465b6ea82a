"""The per-vehicle service: link + bus + controller + streamer, with the engage/shutdown logic.

Threads: the receive thread (link events; each position sample runs one control tick and sends
its setpoint at once), the streamer (re-sends, brake on stale command, heartbeat), the transport's
own callback threads (decode and store only) and the main thread (setup, engage, commands,
health, shutdown). See docs/service.md for the state machine and the key space.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import GuidanceError
from ..geo import origin_offset_ned
from ..law import Law, Neighbours, flag_names, make_law, warm_up
from ..sensing import SensingError
from ..wire import (
    KIND_VEHICLE,
    NeighbourState,
    goal_key,
    state_key,
    state_wildcard,
    status_key,
)
from .bus import Bus, cmd_key, goal_wildcard
from .config import ServiceConfig, goal_spacing_problems
from .controller import Controller, TickResult
from .link import (
    MSG_ID_AUTOPILOT_VERSION,
    MSG_ID_GPS_GLOBAL_ORIGIN,
    MSG_ID_HOME_POSITION,
    MSG_ID_LOCAL_POSITION_NED,
    TYPE_MASK_VEL_ACCEL,
    TYPE_MASK_VEL_ONLY,
    CommandAck,
    Event,
    Heartbeat,
    Link,
    Origin,
    PositionSample,
    Version,
)
from .modes import engage_mode, hold_mode, is_engaged, mode_name, same_mode
from .neighbours import NeighbourTable, Snapshot, StaleRule
from .records import RunRecord
from .streamer import Streamer

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_LINK = 3
EXIT_SETUP = 4
EXIT_BUS = 5
EXIT_INTERNAL = 70

COMMANDS = ("engage", "hold", "arm_takeoff", "brake", "release", "reset_stats")


class SetupError(GuidanceError, RuntimeError):
    """The vehicle connected but setup did not finish (no origin, no position, no mode)."""


@dataclass
class _Health:
    last_heartbeat_s: float = -math.inf
    last_sample_s: float = -math.inf


class Service:
    def __init__(
        self,
        cfg: ServiceConfig,
        vehicle_id: str,
        link: Link,
        bus: Bus | None,
        *,
        arm_takeoff: bool = False,
        engage: bool = True,
        record_path: Path | None = None,
        law: Law | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        stop_event: threading.Event | None = None,
    ) -> None:
        self.cfg = cfg
        self.vcfg = cfg.vehicle(vehicle_id)
        self.id = vehicle_id
        self.link = link
        self.bus = bus
        self.arm_takeoff_requested = arm_takeoff
        self.auto_engage = engage
        self.clock = clock
        self.wall = wall
        self.law = law if law is not None else make_law(cfg.law)
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        self.counters: Counter[str] = Counter()
        self.flags: set[str] = set()
        self.health = _Health()
        self.autopilot: Any = "other"
        self.mode = -1
        self.armed = False
        self.version: tuple[int, int, int] | None = None
        self.origin: Origin | None = None
        self.active = False
        self.brake_requested = False
        self._engaging = False
        self._wanted_mode: int | None = None
        self._cmds: queue.Queue[str] = queue.Queue()
        self._seq = 0
        self._lock = threading.Lock()
        self.last: TickResult | None = None
        self.last_snapshot: Snapshot | None = None
        self.controller: Controller | None = None
        self.other_goals: dict[str, tuple[float, float]] = {
            v.id: v.goal_m for v in cfg.vehicles if v.id != vehicle_id
        }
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
        self.streamer = Streamer(
            link,
            cfg.rates.setpoint_hz,
            cfg.timeouts.command_stale_s,
            cfg.rates.heartbeat_hz,
            clock,
        )
        self.record = (
            RunRecord(record_path, cfg.records.flush_hz) if record_path is not None else None
        )
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._reported_lost: set[str] = set()
        self._first_sample: PositionSample | None = None
        self.latency_us: deque[float] = deque(maxlen=5000)
        self.goal_m: tuple[float, float] = self.vcfg.goal_m
        self.offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------------------------------
    # inbound events (receive thread)
    # ------------------------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        while not self._rx_stop.is_set():
            ev = self.link.recv(0.1)
            if ev is not None:
                self.on_event(ev)

    def on_event(self, ev: Event) -> None:
        """Dispatch one link event; a failing handler is counted, never kills the loop."""
        try:
            if isinstance(ev, PositionSample):
                self._on_sample(ev)
            elif isinstance(ev, Heartbeat):
                self._on_heartbeat(ev)
            elif isinstance(ev, Origin):
                self._on_origin(ev)
            elif isinstance(ev, Version):
                self.version = ev.triple
            elif isinstance(ev, CommandAck):
                self.counters[f"ack:{ev.command}:{ev.result}"] += 1
        except (ValueError, ArithmeticError, GuidanceError) as exc:
            self.counters["event_error"] += 1
            log.warning("event %s dropped: %s", type(ev).__name__, exc)

    def _on_heartbeat(self, hb: Heartbeat) -> None:
        self.health.last_heartbeat_s = self.clock()
        self.flags.discard("link_lost")
        self.armed = hb.armed
        old, self.mode = self.mode, hb.custom_mode
        if old != hb.custom_mode:
            log.info("%s mode %s%s", self.id, mode_name(self.autopilot, hb.custom_mode),
                     " (armed)" if hb.armed else "")  # fmt: skip
        if self.active and not is_engaged(self.autopilot, hb.custom_mode):
            # The pilot or a ground station took the vehicle: stop commanding, report, and
            # re-engage only on an explicit command.
            self.active = False
            self.streamer.pause()
            self.flags.add("pilot_override")
            self.counters["overrides"] += 1
            log.warning(
                "%s: vehicle switched to %s by someone else: stopped commanding; "
                'send {"cmd": "engage"} to take over again',
                self.id,
                mode_name(self.autopilot, hb.custom_mode),
            )

    def _on_origin(self, o: Origin) -> None:
        if self.origin is None or o.source == "GPS_GLOBAL_ORIGIN":
            if self.origin is None:
                log.info("%s local origin from %s: %s", self.id, o.source, o.point)
            self.origin = o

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

    def _on_sample(self, s: PositionSample) -> None:
        self.health.last_sample_s = self.clock()
        self.flags.discard("no_position")
        ctl = self.controller
        if ctl is None:
            self._first_sample = s
            return
        if self.bus is not None:
            self.bus.poll()  # neighbour states waiting since the last tick (bus.py)
        res = ctl.tick(s, self._neighbours_at, self.active, self.brake_requested)
        if res is None:
            return
        if self.streamer.streaming and self.streamer.submit(res.setpoint) and s.rx_t > 0.0:
            # sample's bytes arrived -> setpoint handed to the write (link.tx_t): the loop latency
            self.latency_us.append((max(self.link.tx_t, s.rx_t) - s.rx_t) * 1e6)
        self.last = res
        self._publish_state(res)
        if self.record is not None:
            self.record.write(res, self.wall(), self.active, ctl.goal_m)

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

    # ------------------------------------------------------------------------------------------
    # bus handlers (transport threads): decode, store, answer; never block
    # ------------------------------------------------------------------------------------------
    def _on_state(self, key: str, payload: bytes) -> None:
        self.table.offer(payload, self.wall())

    def _on_goal_announcement(self, key: str, payload: bytes) -> None:
        vid = key.rsplit("/", 1)[-1]
        if vid == self.id:
            return
        try:
            req = json.loads(payload)
            n, e = float(req["north_m"]), float(req["east_m"])
        except (ValueError, KeyError, TypeError):
            self.counters["goal_announcement_rejected"] += 1
            return
        if math.isfinite(n) and math.isfinite(e):
            self.other_goals[vid] = (n, e)

    def validate_goal(self, north_m: float, east_m: float) -> tuple[bool, str]:
        if not (math.isfinite(north_m) and math.isfinite(east_m)):
            return False, f"goal ({north_m}, {east_m}) is not finite"
        if not self.cfg.fleet.geofence.contains(north_m, east_m):
            g = self.cfg.fleet.geofence
            return False, (
                f"goal ({north_m:g}, {east_m:g}) is outside the geofence north "
                f"[{g.north_min_m:g}, {g.north_max_m:g}] east [{g.east_min_m:g}, {g.east_max_m:g}]"
            )
        problems = goal_spacing_problems(
            (north_m, east_m), dict(self.other_goals), self.cfg.law.R_c
        )
        if problems and self.cfg.fleet.strict_goal_spacing:
            return False, "; ".join(problems)
        return True, ("warning: " + "; ".join(problems)) if problems else "ok"

    def set_goal(self, north_m: float, east_m: float) -> tuple[bool, str]:
        ok, reason = self.validate_goal(north_m, east_m)
        if not ok:
            self.counters["goal_refused"] += 1
            log.warning("%s: goal refused: %s", self.id, reason)
            return ok, reason
        if self.controller is not None:
            self.controller.goal_m = (north_m, east_m)
        self.goal_m = (north_m, east_m)
        self.counters["goal_accepted"] += 1
        log.info("%s: new goal (%g, %g) m: %s", self.id, north_m, east_m, reason)
        self._announce_goal()
        return ok, reason

    def _announce_goal(self) -> None:
        if self.bus is None:
            return
        n, e = self.goal_m
        try:
            self.bus.publish(
                goal_key(self.cfg.fleet.name, self.id),
                json.dumps({"north_m": n, "east_m": e}).encode(),
            )
        except GuidanceError as exc:
            log.warning("goal not announced: %s", exc)

    def _on_goal_query(self, key: str, payload: bytes) -> bytes:
        try:
            req = json.loads(payload)
            if not isinstance(req, dict):
                raise TypeError("request must be a JSON object")
            n, e = float(req["north_m"]), float(req["east_m"])
        except (ValueError, KeyError, TypeError) as exc:
            self.counters["goal_refused"] += 1
            return json.dumps(
                {"accepted": False, "reason": f'bad request ({exc}): want {{"north_m", "east_m"}}'}
            ).encode()
        ok, reason = self.set_goal(n, e)
        return json.dumps({"accepted": ok, "reason": reason}).encode()

    def _on_cmd_query(self, key: str, payload: bytes) -> bytes:
        try:
            req = json.loads(payload)
            cmd = str(req["cmd"])
        except (ValueError, KeyError, TypeError) as exc:
            return json.dumps({"accepted": False, "reason": f"bad request ({exc})"}).encode()
        if cmd not in COMMANDS:
            return json.dumps(
                {"accepted": False, "reason": f"unknown cmd {cmd!r}; known: {', '.join(COMMANDS)}"}
            ).encode()
        if cmd == "reset_stats":  # no vehicle effect: done here, at once
            self.latency_us.clear()
            return json.dumps({"accepted": True, "reason": "done"}).encode()
        self._cmds.put(cmd)
        return json.dumps({"accepted": True, "reason": "queued"}).encode()

    def status(self) -> dict[str, Any]:
        now = self.clock()
        last, snap = self.last, self.last_snapshot
        goal = self.goal_m
        pos = None if last is None else {"north_m": last.y_m[0], "east_m": last.y_m[1],
                                          "down_m": last.down_m}  # fmt: skip
        dist = None if last is None else math.hypot(last.y_m[0] - goal[0], last.y_m[1] - goal[1])
        counters: Counter[str] = Counter()
        counters.update(self.counters)
        counters.update({f"neighbours.{k}": v for k, v in self.table.counters.items()})
        counters.update({f"streamer.{k}": v for k, v in self.streamer.counters.items()})
        if self.controller is not None:
            counters.update({f"samples.{k}": v for k, v in self.controller.counters.items()})
        link_counters = getattr(self.link, "counters", None)
        if link_counters is not None:
            counters.update({f"link.{k}": v for k, v in link_counters.items()})
        nearest = None
        if snap is not None and snap.nearest_id is not None:
            nearest = {"id": snap.nearest_id, "distance_m": snap.nearest_m}
        return {
            "id": self.id,
            "autopilot": self.autopilot,
            "version": None if self.version is None else ".".join(map(str, self.version)),
            "mode": mode_name(self.autopilot, self.mode) if self.mode >= 0 else None,
            "armed": self.armed,
            "active": self.active,
            "streaming": self.streamer.streaming,
            "position": pos,
            "velocity_estimate_mps": None
            if last is None
            else {"north": last.velocity_estimate_mps[0], "east": last.velocity_estimate_mps[1]},
            "goal": {"north_m": goal[0], "east_m": goal[1]},
            "distance_to_goal_m": dist,
            "nearest_neighbour": nearest,
            "neighbours_in_range": 0 if snap is None else len(snap.ids),
            "link_age_s": {
                "heartbeat": _age(now, self.health.last_heartbeat_s),
                "position": _age(now, self.health.last_sample_s),
                "neighbours": self.table.ages(self.wall()),
            },
            "flags": sorted(self.flags | set(flag_names(last.flags if last else 0))),
            "loop_latency_us": _percentiles(list(self.latency_us)),
            "counters": dict(counters),
        }

    def _on_status_query(self, key: str, payload: bytes) -> bytes:
        return json.dumps(self.status(), allow_nan=False, default=str).encode()

    # ------------------------------------------------------------------------------------------
    # main thread: setup, engage, commands, shutdown
    # ------------------------------------------------------------------------------------------
    def _wait(
        self,
        cond: Callable[[], bool],
        timeout_s: float,
        every_s: float = 0.02,
        abortable: bool = True,
    ) -> bool:
        """Wait for cond with a timeout; abortable waits end early on stop_event."""
        deadline = self.clock() + timeout_s
        while not cond():
            if (abortable and self.stop_event.is_set()) or self.clock() > deadline:
                return cond()
            if abortable:
                self.stop_event.wait(every_s)
            else:
                time.sleep(every_s)
        return True

    def setup(self) -> None:
        """Connect, learn the vehicle, request streams, build the controller, join the bus."""
        t = self.cfg.timeouts
        warm_up(self.law)  # compile before the first sample arrives (cached on disk)
        info = self.link.open(t.heartbeat_s, self.stop_event)
        self.autopilot = info.autopilot
        self.health.last_heartbeat_s = self.clock()
        self._rx_thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._rx_thread.start()
        self.streamer.start()
        hz = self.cfg.position_hz

        def request_streams() -> None:
            self.link.set_message_interval(MSG_ID_LOCAL_POSITION_NED, hz)
            self.link.request_message(MSG_ID_AUTOPILOT_VERSION)
            if self.vcfg.origin_offset_m is None and self.origin is None:
                self.link.request_message(MSG_ID_GPS_GLOBAL_ORIGIN)
                self.link.request_message(MSG_ID_HOME_POSITION)

        request_streams()
        if self.vcfg.origin_offset_m is not None:
            offset = self.vcfg.origin_offset_m
        else:
            if not self._wait_retry(lambda: self.origin is not None, t.origin_s, request_streams):
                raise SetupError(
                    f"{self.link.url}: no GPS_GLOBAL_ORIGIN / HOME_POSITION within {t.origin_s:g} s "
                    f"(set vehicles[].origin_offset_m for {self.id} to fly without one)"
                )
            assert self.origin is not None
            offset = origin_offset_ned(self.origin.point, self.cfg.fleet.origin.point())
        if self.autopilot == "ardupilot":
            self._wait(lambda: self.version is not None, 1.5)
        self.offset_ned_m = offset
        mask = self._type_mask()
        log.info("%s: %s %s, origin offset (%.2f, %.2f, %.2f) m, type_mask %d", self.id,
                 self.autopilot, self.version, *offset, mask)  # fmt: skip
        self.goal_m = self.vcfg.goal_m
        self._first_sample = None
        if not self._wait_retry(
            lambda: self._first_sample is not None, t.first_sample_s, request_streams
        ):
            raise SetupError(
                f"{self.link.url}: no LOCAL_POSITION_NED within {t.first_sample_s:g} s"
            )
        self.controller = Controller(
            self.law,
            self.goal_m,
            offset,
            -self.vcfg.altitude_m,
            self.cfg.altitude.gain_per_s,
            self.cfg.altitude.max_speed_mps,
            t.sample_s,
            mask,
        )
        if self.bus is not None:
            f = self.cfg.fleet.name
            self.bus.subscribe(state_wildcard(f), self._on_state, polled=True)
            self.bus.subscribe(goal_wildcard(f), self._on_goal_announcement)
            self.bus.serve(goal_key(f, self.id), self._on_goal_query)
            self.bus.serve(status_key(f, self.id), self._on_status_query)
            self.bus.serve(cmd_key(f, self.id), self._on_cmd_query)
            self._announce_goal()

    def _wait_retry(
        self, cond: Callable[[], bool], timeout_s: float, retry: Callable[[], None]
    ) -> bool:
        deadline = self.clock() + timeout_s
        while not cond() and self.clock() < deadline and not self.stop_event.is_set():
            self._wait(cond, min(1.0, max(deadline - self.clock(), 0.0)))
            if not cond():
                retry()
        return cond()

    def _type_mask(self) -> int:
        choice = self.cfg.link.type_mask
        if choice == "vel_accel":
            return TYPE_MASK_VEL_ACCEL
        if choice == "vel_only":
            return TYPE_MASK_VEL_ONLY
        if self.autopilot == "ardupilot" and (self.version is None or self.version[:2] < (4, 1)):
            # ArduCopter < 4.1 drops velocity + acceleration silently; unknown version: be safe
            log.warning("%s: ArduPilot %s: velocity-only setpoints (type_mask 3527)", self.id,
                        self.version)  # fmt: skip
            return TYPE_MASK_VEL_ONLY
        return TYPE_MASK_VEL_ACCEL

    def request_mode(self, custom_mode: int, what: str, abortable: bool = True) -> bool:
        t = self.cfg.timeouts
        for attempt in range(3):
            self.link.set_mode(custom_mode)
            if self._wait(
                lambda: same_mode(self.autopilot, self.mode, custom_mode),
                t.mode_ack_s / 3,
                abortable=abortable,
            ):
                return True
            log.info("%s: %s not confirmed yet (try %d)", self.id, what, attempt + 1)
        return same_mode(self.autopilot, self.mode, custom_mode)

    def engage(self) -> bool:
        """Stream > engage_stream_s, then OFFBOARD / GUIDED; active once the heartbeat shows it."""
        if self.active:
            return True
        if not self.armed:
            log.warning(
                "%s: not armed: not engaging (use --arm-takeoff or cmd arm_takeoff)", self.id
            )
            self.flags.add("waiting_for_arm")
            return False
        self.flags.discard("waiting_for_arm")
        self.streamer.resume()
        self._wait(
            lambda: self.streamer.streamed_for_s() >= self.cfg.timeouts.engage_stream_s, 10.0
        )
        mode = engage_mode(self.autopilot)
        if self.request_mode(mode, mode_name(self.autopilot, mode)):
            self.active = True
            self.flags.discard("pilot_override")
            self.flags.discard("held")
            log.info("%s: engaged in %s", self.id, mode_name(self.autopilot, mode))
            return True
        self.streamer.pause()
        self.flags.add("engage_failed")
        log.error("%s: the vehicle did not switch to %s", self.id, mode_name(self.autopilot, mode))
        return False

    def arm_takeoff(self) -> bool:
        """Arm and take off to the altitude band (only when asked: flag or command)."""
        alt_local = -(-self.vcfg.altitude_m - self.offset_ned_m[2])  # above the local origin
        if self.autopilot == "ardupilot":
            self.request_mode(engage_mode("ardupilot"), "GUIDED")  # takeoff needs GUIDED
        deadline = self.clock() + 15.0  # an EKF may need a moment before it is armable
        while not self.armed and self.clock() < deadline and not self.stop_event.is_set():
            self.link.arm()
            self._wait(lambda: self.armed, 1.0)
        if not self.armed:
            log.error("%s: the vehicle did not arm", self.id)
            self.flags.add("arm_failed")
            return False
        if self.autopilot == "px4":
            # PX4's NAV_TAKEOFF param7 is AMSL; ArduCopter's is above home
            origin_alt = self.origin.point.alt_m if self.origin is not None else math.nan
            self.link.takeoff(origin_alt + alt_local)
        else:
            self.link.takeoff(alt_local)
        log.info("%s: armed, taking off to %.1f m", self.id, self.vcfg.altitude_m)
        ok = self._wait(
            lambda: self.last is not None and abs(self.last.down_m + self.vcfg.altitude_m) < 1.0,
            60.0,
            0.05,
        )
        if not ok:
            log.warning("%s: take-off to %.1f m not confirmed", self.id, self.vcfg.altitude_m)
        return ok

    def hold(self) -> bool:
        """Hand the vehicle to a mode the firmware keeps without us, then stop commanding."""
        was_streaming = self.streamer.streaming
        self.active = False  # ticks now stream zero velocity (brake) while the mode changes
        ok = True
        if was_streaming and is_engaged(self.autopilot, self.mode):
            mode = hold_mode(self.autopilot, self.cfg.link.ardupilot_hold_mode)
            ok = self.request_mode(mode, mode_name(self.autopilot, mode), abortable=False)
            if ok:
                log.info("%s: vehicle handed to %s", self.id, mode_name(self.autopilot, mode))
            else:
                log.error("%s: hold mode not confirmed; the autopilot failsafe will act", self.id)
        self.streamer.pause()
        self.flags.add("held")
        return ok

    def _handle(self, cmd: str) -> None:
        log.info("%s: command %s", self.id, cmd)
        if cmd == "engage":
            self.brake_requested = False
            self.engage()
        elif cmd == "hold":
            self.hold()
        elif cmd == "arm_takeoff":
            if self.arm_takeoff():
                self.engage()
        elif cmd == "brake":
            self.brake_requested = True
        elif cmd == "release":
            self.brake_requested = False

    def _check_health(self) -> None:
        now, t = self.clock(), self.cfg.timeouts
        if now - self.health.last_sample_s > t.sample_s and "no_position" not in self.flags:
            self.flags.add("no_position")
            log.warning("%s: no LOCAL_POSITION_NED for > %g s: braking", self.id, t.sample_s)
        if now - self.health.last_heartbeat_s > t.link_lost_s and "link_lost" not in self.flags:
            self.flags.add("link_lost")
            log.warning("%s: no autopilot heartbeat for > %g s", self.id, t.link_lost_s)

    def run(self) -> int:
        """Set up, engage (if asked), serve until stop_event, then shut down. Returns 0."""
        try:
            self.setup()
            # Everything set up so far (numba, pymavlink, zenoh) is long-lived: move it out of the
            # collector's reach so a full collection never scans it inside a control tick.
            gc.collect()
            gc.freeze()
            if self.stop_event.is_set():
                return EXIT_OK
            if self.arm_takeoff_requested and not self.stop_event.is_set():
                self.arm_takeoff()
            if self.auto_engage and not self.stop_event.is_set():
                self.engage()
            while not self.stop_event.is_set():
                try:
                    cmd = self._cmds.get(timeout=0.05)
                except queue.Empty:
                    cmd = None
                if cmd is not None:
                    self._handle(cmd)
                if (
                    self.auto_engage
                    and "waiting_for_arm" in self.flags
                    and self.armed
                    and not self.active
                ):
                    self.engage()
                if self.bus is not None and self.clock() - self.health.last_sample_s > 0.2:
                    self.bus.poll()  # no ticks polling: keep the neighbour table current
                self._check_health()
                if self.record is not None:
                    self.record.poll()  # rows of the last ticks, if the ticks have stopped
        finally:
            self.shutdown()
        return EXIT_OK

    def shutdown(self) -> None:
        try:
            if self.streamer.streaming:
                self.hold()
        finally:
            self.streamer.pause()
            self.streamer.stop()
            self._rx_stop.set()
            if self._rx_thread is not None:
                self._rx_thread.join(2.0)
            self.link.close()
            if self.record is not None:
                self.record.close()
            log.info("%s: stopped; counters %s", self.id, dict(self.status()["counters"]))


def _percentiles(xs: list[float]) -> dict[str, float] | None:
    if not xs:
        return None
    xs.sort()
    n = len(xs)
    return {
        "p50": round(xs[n // 2], 1),
        "p99": round(xs[min(n - 1, int(0.99 * n))], 1),
        "max": round(xs[-1], 1),
        "n": n,
    }


def _age(now: float, t: float) -> float | None:
    return None if not math.isfinite(t) else round(now - t, 3)
