"""The per-vehicle service: the parts put together, the threads, run and shutdown.

- ``session.AutopilotSession``: setup, engage, arm/take-off, hold, override, health (the ``Link``);
- ``loop.TickLoop``: sample -> controller -> streamer -> publish (the receive thread);
- ``api``: the goal / command / status requests, pure; served here on the bus.

Threads: the receive thread (link events; each position sample runs one control tick and sends
its setpoint at once), the streamer (re-sends, brake on stale command, heartbeat), the transport's
own callback threads (decode and store only) and the main thread (setup, engage, commands,
health, shutdown). See docs/service.md for the states and the key space.
"""

from __future__ import annotations

import gc
import json
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import GuidanceError
from ..exitcodes import ExitCode
from ..law import Law, flag_names, make_law, warm_up
from ..wire import cmd_key, goal_key, goal_wildcard, state_wildcard, status_key
from . import api
from .airframe import AirframeLimits, describe, limit_law, read_limits
from .airframe import shaping as airframe_shaping
from .bus import Bus
from .config import ServiceConfig
from .controller import Controller, Shaping
from .goalstore import GoalStore, GoalStoreError
from .link import (
    BRAKE,
    Attitude,
    CommandAck,
    Event,
    Heartbeat,
    Link,
    Origin,
    ParamValue,
    PositionSample,
    Progress,
    Version,
)
from .loop import TickLoop
from .modes import mode_name
from .records import RunRecord
from .session import AutopilotSession, SetupError, State
from .streamer import Streamer

__all__ = ["Service", "SetupError", "State"]

log = logging.getLogger(__name__)

JOIN_S = 2.0  # wait for a thread to end at shutdown
LEAVE_S = 10.0  # shutdown: wait this long for the vehicle to stop in the hold (leaving)
LEAVE_STATES = 5  # ... and for this many held states published (docs/service.md)
IDLE_POLL_S = 0.2  # no position sample for this long: the main thread drains the bus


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
        self._request_caps = api.RequestCaps()  # goal + command requests (docs/security.md)
        self.streamer = Streamer(
            link,
            cfg.rates.setpoint_hz,
            cfg.timeouts.command_stale_s,
            cfg.rates.heartbeat_hz,
            clock,
            limits=cfg.envelope_limits(vehicle_id),
            down_m=lambda: self.loop.down_m(),
            on_fault=lambda exc: self.on_fault("setpoint streamer", exc),
        )
        self.session = AutopilotSession(cfg, vehicle_id, link, self.streamer, clock,
                                        self.stop_event)  # fmt: skip
        record, record_error = None, None
        if record_path is not None:
            try:
                record = RunRecord(record_path, cfg.records.flush_hz)
            except OSError as exc:  # a degradation, not a reason not to fly
                record_error = exc
        self.loop = TickLoop(cfg, vehicle_id, link, bus, self.streamer, record, wall)
        if record_error is not None:
            self.loop.record_failed(record_error, record_path)
        self.goals = api.Goals(cfg, vehicle_id)
        # the latest accepted goal survives a restart (state.dir, goalstore)
        self.goal_source = "config"  # config | resumed | request
        self.goal_store = GoalStore(cfg.state.dir, cfg.fleet.name, vehicle_id) if (
            cfg.state.dir) else None  # fmt: skip
        self._resume_goal()
        self._cmds: queue.Queue[str] = queue.Queue()
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        # An unexpected exception in the tick (a bug): the reason, one line; the vehicle is then
        # braked and handed to hold and the process exits ExitCode.INTERNAL (docs/service.md).
        self.fault: str | None = None
        self.hold_confirmed: bool | None = None
        self._held_mode: int | None = None  # the hold mode the heartbeat confirmed
        self.loop.parked = self._parked

    def _hold(self) -> bool:
        """Hand the vehicle to the hold mode; remember the mode the heartbeat confirmed."""
        ok = self.session.hold()
        self._held_mode = self.session.mode if ok else None
        return ok

    def _parked(self) -> bool:
        """Held, and the autopilot still in the hold mode we handed it to (a pilot who took it
        from there flies it: no longer stationary)."""
        s = self.session
        return s.state is State.HELD and self._held_mode is not None and s.mode == self._held_mode

    def _leave(self) -> None:
        """Shutdown in the hold: wait (bounded) until the vehicle stopped and a few held states
        went out, so neighbours keep avoiding it without braking (docs/service.md)."""
        if self.bus is None or not self._parked():
            return
        ok = self.session.wait(lambda: self.loop.held_published >= LEAVE_STATES, LEAVE_S,
                               abortable=False)  # fmt: skip
        last = self.loop.last
        if ok and last is not None:
            self.counters["left_held"] += 1
            log.info("%s: left the fleet held at (%.1f, %.1f): neighbours avoid it as a "
                     "stationary body", self.id, *last.y_m)  # fmt: skip
        else:
            log.warning("%s: the vehicle did not settle in the hold within %g s: neighbours "
                        "will treat our silence by their brake rule", self.id, LEAVE_S)  # fmt: skip

    @property
    def state(self) -> State:
        return self.session.state

    @property
    def active(self) -> bool:
        return self.session.active

    # ------------------------------------------------------------------------------------------
    # inbound events (receive thread)
    # ------------------------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        while not self._rx_stop.is_set():
            try:
                ev = self.link.recv(0.1)
                if ev is not None:
                    self.on_event(ev)
            except Exception as exc:  # a bug: brake, hand over to hold, exit 70 (never silent)
                self.on_fault("receive thread", exc)

    def on_fault(self, where: str, exc: BaseException) -> None:
        """An unexpected exception: brake at once, stop ticking, and have the main thread hand
        the vehicle to hold and exit ExitCode.INTERNAL. The receive thread goes on (the hold
        needs the heartbeats), without ticks."""
        if self.fault is not None:
            self.counters["fault_repeat"] += 1
            return
        self.fault = f"{type(exc).__name__} in the {where}: {exc}"
        self.counters["internal_error"] += 1
        log.error("%s: internal error: %s", self.id, self.fault, exc_info=exc)
        try:
            self.streamer.submit(BRAKE)
        except Exception:  # the brake is best effort; the hold follows
            log.debug("brake after the fault not sent", exc_info=True)
        self.stop_event.set()

    def on_event(self, ev: Event) -> None:
        """Dispatch one link event; a failing handler is counted, never kills the loop; an
        unexpected exception in the control tick is a fault (``on_fault``)."""
        if isinstance(ev, PositionSample):
            self.session.on_sample_seen()
            if self.fault is not None:
                return  # no ticks after a fault: the brake stands until the hold
            try:
                self.loop.on_sample(ev, self.session.active)
            except Exception as exc:
                self.on_fault("control tick", exc)
            return
        try:
            if isinstance(ev, Heartbeat):
                self.session.on_heartbeat(ev)
            elif isinstance(ev, Origin):
                self.session.on_origin(ev)
            elif isinstance(ev, Version):
                self.session.version = ev.triple
            elif isinstance(ev, ParamValue):
                self.session.on_param(ev)
            elif isinstance(ev, Attitude):
                self.session.on_attitude(ev)
            elif isinstance(ev, Progress):
                self.session.on_progress(ev)
            elif isinstance(ev, CommandAck):
                self.counters[f"ack:{ev.command}:{ev.result}"] += 1
        except (ValueError, ArithmeticError, GuidanceError) as exc:
            self.counters["event_error"] += 1
            log.warning("event %s dropped: %s", type(ev).__name__, exc)

    # ------------------------------------------------------------------------------------------
    # the API on the bus (transport threads): decode, store, answer; never block
    # ------------------------------------------------------------------------------------------
    def set_goal(self, north_m: float, east_m: float) -> tuple[bool, str]:
        """Check the goal (``api.Goals``); if accepted, fly it and announce it."""
        ok, reason = self.goals.set_goal(north_m, east_m)
        if ok:
            self._goal_changed()
        return ok, reason

    def _goal_changed(self) -> None:
        self.goal_source = "request"
        self.loop.set_goal(self.goals.goal_m)
        self._save_goal()
        self._announce_goal()

    def _state_failed(self, exc: GoalStoreError) -> None:
        self.counters["state_error"] += 1
        if "state_failed" not in self.loop.flags:
            log.error("%s: %s: the goal is not kept across a restart", self.id, exc)
        self.loop.flags.add("state_failed")

    def _save_goal(self) -> None:
        """Before the reply says accepted: the goal is on disk (atomic) or the failure flagged."""
        if self.goal_store is None:
            return
        try:
            self.goal_store.save(self.goals.goal_m, self.vcfg.goal_m, self.wall())
            self.loop.flags.discard("state_failed")
        except GoalStoreError as exc:
            self._state_failed(exc)

    def _resume_goal(self) -> None:
        """At start: the goal accepted before a restart, if the config's goal is still the one it
        was accepted against and the goal rules still accept it."""
        if self.goal_store is None:
            return
        try:
            saved = self.goal_store.load()
        except GoalStoreError as exc:
            self._state_failed(exc)
            return
        if saved is None:
            return
        when = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(saved.accepted_at_s))
        n, e = saved.goal_m
        if saved.config_goal_m != tuple(self.vcfg.goal_m):
            log.info("%s: not resuming goal (%g, %g) of %s: the config goal changed since "
                     "(%s -> %s)", self.id, n, e, when, saved.config_goal_m, self.vcfg.goal_m)  # fmt: skip
            return
        ok, reason = self.goals.validate_goal(n, e)
        if not ok:
            self.counters["goal_resume_refused"] += 1
            log.warning("%s: not resuming goal (%g, %g) of %s: %s", self.id, n, e, when, reason)
            return
        self.goals.goal_m = (n, e)
        self.goal_source = "resumed"
        self.counters["goal_resumed"] += 1
        log.info("%s: resumed goal (%g, %g) accepted %s (%s)", self.id, n, e, when,
                 self.goal_store.path)  # fmt: skip

    def _announce_goal(self) -> None:
        if self.bus is None:
            return
        try:
            self.bus.publish(goal_key(self.cfg.fleet.name, self.id), self.goals.announcement())
        except GuidanceError as exc:
            log.warning("goal not announced: %s", exc)

    def _one_vehicle(self, key: str, own: str, requester: str) -> bytes | None:
        """A goal or command names exactly one vehicle: a query on any other key expression
        (a wildcard ``fts/F/cmd/*``) is refused, with its reason, and counted; so is one
        beyond the request rate cap (``api.RequestCaps``: per requester and for all)."""
        if key != own:
            self.counters["wildcard_request_refused"] += 1
            return api.Reply(False, f"refused: {key!r} does not name this vehicle ({own})").encode()
        why = self._request_caps.check(requester, self.clock())
        if why is not None:
            self.counters["request_rate_refused"] += 1
            return api.Reply(False, why).encode()
        return None

    def _serve_goal(self, key: str, payload: bytes, requester: str = "") -> bytes:
        refused = self._one_vehicle(key, goal_key(self.cfg.fleet.name, self.id), requester)
        if refused is not None:
            return refused
        reply, changed = self.goals.request(payload)
        if changed:
            self._goal_changed()
        return reply.encode()

    def _serve_cmd(self, key: str, payload: bytes, requester: str = "") -> bytes:
        refused = self._one_vehicle(key, cmd_key(self.cfg.fleet.name, self.id), requester)
        if refused is not None:
            return refused
        reply, cmd = api.command_request(payload)
        if cmd is not None:
            log.info("%s: %s requested by %s", self.id, cmd, requester or "an unnamed requester")
        if cmd == "engage" and self.session.state is State.OVERRIDDEN:
            # After a pilot's / ground station's mode change only an authenticated ground
            # station re-engages: under fleet-tls the router lets only gcs ask at all; under
            # insecure-loopback nobody is authenticated (docs/security.md): said and counted.
            if self.cfg.zenoh.profile == "fleet-tls":
                self.counters["reengage_gcs"] += 1
            else:
                self.counters["reengage_unauthenticated"] += 1
                log.warning("%s: re-engage after an override asked by %s over the %s profile: "
                            "the requester is not authenticated", self.id, requester or "?",
                            self.cfg.zenoh.profile)  # fmt: skip
        if cmd == "reset_stats":
            self.loop.latency_us.clear()
        elif cmd is not None:
            self._cmds.put(cmd)
        return reply.encode()

    def _serve_status(self, key: str, payload: bytes) -> bytes:
        return json.dumps(self.status(), allow_nan=False, default=str).encode()

    def command(self, cmd: str) -> None:
        """Queue a command (``api.COMMANDS``) for the main thread, as the bus does."""
        self._cmds.put(cmd)

    def status(self) -> dict[str, Any]:
        now = self.clock()
        s, lp = self.session, self.loop
        last = lp.last
        counters: Counter[str] = Counter()
        for part in (self.counters, s.counters, lp.counters, self.goals.counters):
            counters.update(part)
        counters.update({f"neighbours.{k}": v for k, v in lp.table.counters.items()})
        counters.update({f"streamer.{k}": v for k, v in self.streamer.counters.items()})
        counters.update({f"envelope.{k}": v for k, v in self.streamer.envelope_counters.items()})
        if lp.controller is not None:
            counters.update({f"samples.{k}": v for k, v in lp.controller.counters.items()})
        link_counters = getattr(self.link, "counters", None)
        if link_counters is not None:
            counters.update({f"link.{k}": v for k, v in link_counters.items()})
        return api.status_document(
            vehicle_id=self.id,
            state=s.state.value,
            autopilot=s.autopilot,
            version=s.version,
            mode=mode_name(s.autopilot, s.mode) if s.mode >= 0 else None,
            armed=s.armed,
            active=s.active,
            streaming=self.streamer.streaming,
            last=last,
            snapshot=lp.last_snapshot,
            goal_m=self.goals.goal_m,
            heartbeat_age_s=api.age_s(now, s.health.last_heartbeat_s),
            position_age_s=api.age_s(now, s.health.last_sample_s),
            neighbour_ages_s=lp.table.ages(self.wall()),
            flags=sorted(
                s.status_flags()
                | lp.flags
                | self._own_flags()
                | set(flag_names(last.flags if last else 0))
            ),
            latency_us=list(lp.latency_us),
            counters=dict(counters),
            goal_source=self.goal_source,
        )

    def _own_flags(self) -> set[str]:
        out = set()
        if self.streamer.last_clamps:
            out.add("setpoint_clamped")  # the latest setpoint sent was clamped by the envelope
        if self.fault is not None:
            out.add("internal_error")
        if self.goal_source == "resumed":
            out.add("goal_resumed")
        out |= set(getattr(self.link, "flags", ()))  # link alarms: second_autopilot
        out |= {f"neighbour_{f}" for f in self.loop.table.flags}  # neighbour_table_full
        return out

    # ------------------------------------------------------------------------------------------
    # main thread: setup, commands, shutdown
    # ------------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Connect, learn the vehicle, request streams, build the controller, join the bus."""
        t = self.cfg.timeouts
        self.session.open()
        self._rx_thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._rx_thread.start()
        self.streamer.start()
        mask = self.session.learn_vehicle()
        self.loop.first_sample = None
        self.session.wait_first_sample(lambda: self.loop.first_sample is not None)
        # compiled (cached on disk) before the first tick; fts-guidance loads them meanwhile
        warm_up(self.law)
        shaping = self._airframe()
        self.loop.controller = Controller(
            self.law,
            self.goals.goal_m,
            self.session.offset_ned_m,
            -self.vcfg.altitude_m,
            self.cfg.altitude.gain_per_s,
            self.cfg.altitude.max_speed_mps,
            t.sample_s,
            mask,
            self.cfg.position_gate_bounds(),
            shaping=shaping,
            priming=lambda: self.session.state in (State.WAITING_ENGAGE, State.OVERRIDDEN),
            frame=self.session.frame,
        )
        self.loop.goal_m = self.goals.goal_m
        if self.bus is not None:
            f = self.cfg.fleet.name
            self.bus.subscribe_polled(state_wildcard(f), self.loop.on_states)
            self.bus.subscribe(goal_wildcard(f), self.goals.on_announcement)
            self.bus.serve_requests(goal_key(f, self.id), self._serve_goal)
            self.bus.serve(status_key(f, self.id), self._serve_status)
            self.bus.serve_requests(cmd_key(f, self.id), self._serve_cmd)
            self._announce_goal()
        self.session.setup_done()

    def _airframe(self) -> Shaping:
        """The airframe's limits into the law's (airframe.py, docs/decisions.md A1-A5)."""
        opt, s = self.cfg.airframe, self.session
        lim = AirframeLimits(s.autopilot)
        if opt.read_params:
            lim = read_limits(s.autopilot, self.link.request_param, s.params, s.wait,
                              self.clock, opt.param_s, self.stop_event.is_set)  # fmt: skip
        before = self.law.params
        params = limit_law(before, lim, opt)
        if params != before:
            self.law = make_law(params)
        shaping = airframe_shaping(params, lim, opt, before)
        log.info("%s: %s", self.id, describe(before, params, lim, shaping))
        return shaping

    def _arm_takeoff(self) -> bool:
        return self.session.arm_takeoff(self.loop.down_m)

    def _handle(self, cmd: str) -> None:
        log.info("%s: command %s", self.id, cmd)
        if cmd == "engage":
            self.loop.brake_requested = False
            self.session.engage()
        elif cmd == "hold":
            self._hold()
        elif cmd == "arm_takeoff":
            if self._arm_takeoff():
                self.session.engage()
        elif cmd == "brake":
            self.loop.brake_requested = True
        elif cmd == "release":
            self.loop.brake_requested = False

    def run(self) -> ExitCode:
        """Set up, engage (if asked), serve until stop_event, then shut down. Returns OK; setup
        failures raise (LinkError, SetupError) after the shutdown."""
        s = self.session
        try:
            self.setup()
            # Everything set up so far (numba, pymavlink, zenoh) is long-lived: move it out of the
            # collector's reach so a full collection never scans it inside a control tick.
            gc.collect()
            gc.freeze()
            if self.stop_event.is_set():
                return ExitCode.OK
            if self.arm_takeoff_requested and not self.stop_event.is_set():
                self._arm_takeoff()
            if self.auto_engage and not self.stop_event.is_set():
                s.engage()
            while not self.stop_event.is_set():
                try:
                    cmd = self._cmds.get(timeout=0.05)
                except queue.Empty:
                    cmd = None
                if cmd is not None:
                    self._handle(cmd)
                if self.auto_engage and "waiting_for_arm" in s.flags and s.armed and not s.active:
                    s.engage()
                s.recover_from_stall()
                why = self.loop.hold_request
                if why is not None:
                    self.loop.hold_request = None
                    log.error("%s: %s: handing the vehicle to hold", self.id, why)
                    self._hold()
                if self.bus is not None and self.clock() - s.health.last_sample_s > IDLE_POLL_S:
                    self.bus.poll()  # no ticks polling: keep the neighbour table current
                s.check_health()
                self.loop.poll_record()  # rows of the last ticks, if the ticks have stopped
        finally:
            self.shutdown()
        if self.fault is not None:
            held = {True: "handed to hold", False: "hold not confirmed (the autopilot failsafe "
                    "acts)", None: "not commanded"}[self.hold_confirmed]  # fmt: skip
            log.error("%s: stopped on an internal error (%s); vehicle %s; exit %d",
                      self.id, self.fault, held, ExitCode.INTERNAL)  # fmt: skip
            return ExitCode.INTERNAL
        return ExitCode.OK

    def shutdown(self) -> None:
        try:
            if self.streamer.streaming:
                self.hold_confirmed = self._hold()
            self._leave()
        finally:
            self.streamer.pause()
            self.streamer.stop()
            self._rx_stop.set()
            if self._rx_thread is not None:
                self._rx_thread.join(JOIN_S)
            self.link.close()
            self.loop.close_record()
            self.session.state = State.STOPPED
            log.info("%s: stopped; counters %s", self.id, dict(self.status()["counters"]))
