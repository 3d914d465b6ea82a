"""The autopilot session: what the service says to the autopilot and what it learns from it.

Setup (heartbeat, streams, origin, version, type mask), engage (stream, then OFFBOARD / GUIDED),
arm and take off, hold (a mode the firmware keeps without us), the pilot override, link health.
It talks to the ``Link`` and drives the ``Streamer``; the control tick is elsewhere (``loop``).
``State`` is the service's state (docs/service.md, "States"); the ``flags`` of the status add
what the state does not say (``waiting_for_arm``, ``engage_failed``, ``link_lost`` ...).
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from ..errors import GuidanceError
from ..geo import LocalFrame, projection_for
from .config import ServiceConfig
from .link import TYPE_MASK_VEL_ACCEL, TYPE_MASK_VEL_ONLY, Heartbeat, Link, Origin, ParamValue
from .modes import Autopilot, engage_mode, hold_mode, is_engaged, mode_name, same_mode
from .streamer import Streamer

log = logging.getLogger(__name__)

RETRY_S = 1.0  # setup: re-request the streams / origin this often until they come
PARAM_RETRY_S = 0.5  # PARAM_REQUEST_READ re-sent this often until PARAM_VALUE comes
# PX4 COM_OBL_RC_ACT (offboard loss, no RC) values that fly blind across a fleet
PX4_OBL_UNSAFE = {3: "Return", 6: "Terminate", 7: "Disarm"}
PX4_OBL_HOLD = 5
STALL_WITHIN_S = 5.0  # a stall that ended this recently explains a failsafe mode change
MODE_TRIES = 3  # DO_SET_MODE sent this many times within timeouts.mode_ack_s


class State(enum.Enum):
    """What the service is doing with its vehicle. Transitions (docs/service.md):

    SETUP -> WAITING_ENGAGE (setup done) -> ENGAGED (the heartbeat shows OFFBOARD / GUIDED)
    ENGAGED -> OVERRIDDEN (someone else changed the mode) -> ENGAGED (command ``engage`` only)
    ENGAGED / OVERRIDDEN / WAITING_ENGAGE -> HELD (command ``hold``, or shutting down)
    any -> STOPPED (shutdown done: streamer stopped, link closed)
    """

    SETUP = "setup"  # connecting and learning the vehicle
    WAITING_ENGAGE = "waiting_engage"  # set up, not commanding: --no-engage, unarmed, refused
    ENGAGED = "engaged"  # the vehicle follows our setpoints
    OVERRIDDEN = "overridden"  # a pilot / GCS took the vehicle; re-engage on command only
    HELD = "held"  # handed to the hold mode; not commanding
    STOPPED = "stopped"


class SetupError(GuidanceError, RuntimeError):
    """The vehicle connected but setup did not finish (no origin, no position, no mode)."""


@dataclass
class Health:
    last_heartbeat_s: float = -math.inf
    last_sample_s: float = -math.inf


class AutopilotSession:
    """One vehicle's autopilot, through a ``Link``; the main thread calls the actions, the
    receive thread the ``on_*`` handlers."""

    def __init__(
        self,
        cfg: ServiceConfig,
        vehicle_id: str,
        link: Link,
        streamer: Streamer,
        clock: Callable[[], float],
        stop_event: threading.Event,
    ) -> None:
        self.cfg = cfg
        self.vcfg = cfg.vehicle(vehicle_id)
        self.id = vehicle_id
        self.link = link
        self.streamer = streamer
        self.clock = clock
        self.stop_event = stop_event
        self.state = State.SETUP
        self.flags: set[str] = set()
        self.counters: Counter[str] = Counter()
        self.health = Health()
        self.autopilot: Autopilot = "other"
        self.mode = -1
        self.armed = False
        self.version: tuple[int, int, int] | None = None
        self.origin: Origin | None = None
        self.offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.frame: LocalFrame | None = None  # LOCAL_NED <-> fleet frame (geo.LocalFrame)
        self.params: dict[str, float] = {}

    @property
    def active(self) -> bool:
        """Commanding: the ticks send the law's setpoints (else zero velocity)."""
        return self.state is State.ENGAGED

    # ------------------------------------------------------------------------------------------
    # inbound (receive thread)
    # ------------------------------------------------------------------------------------------
    def on_heartbeat(self, hb: Heartbeat) -> None:
        self.health.last_heartbeat_s = self.clock()
        self.flags.discard("link_lost")
        self.armed = hb.armed
        old, self.mode = self.mode, hb.custom_mode
        if old != hb.custom_mode:
            log.info("%s mode %s%s", self.id, mode_name(self.autopilot, hb.custom_mode),
                     " (armed)" if hb.armed else "")  # fmt: skip
        if self.state is State.ENGAGED and not is_engaged(self.autopilot, hb.custom_mode):
            loss_s = self.params.get("COM_OF_LOSS_T", 1.0) if self.autopilot == "px4" else (
                self.params.get("GUID_TIMEOUT", 3.0))  # fmt: skip
            stalled = self.streamer.stalled_recently(0.8 * loss_s, STALL_WITHIN_S)
            self.state = State.OVERRIDDEN
            self.streamer.pause()
            if stalled:
                # Our own stream paused longer than the autopilot's offboard-loss timeout: this
                # mode change is its failsafe of our stall, not a pilot's: re-engage by itself.
                self.flags.add("stall_failsafe")
                self.counters["stall_failsafes"] += 1
                log.warning("%s: vehicle switched to %s after our setpoint stream stalled: the "
                            "autopilot's failsafe; re-engaging", self.id,
                            mode_name(self.autopilot, hb.custom_mode))  # fmt: skip
                return
            # The pilot or a ground station took the vehicle: stop commanding, report, and
            # re-engage only on an explicit command.
            self.counters["overrides"] += 1
            log.warning(
                "%s: vehicle switched to %s by someone else: stopped commanding; "
                'send {"cmd": "engage"} to take over again',
                self.id,
                mode_name(self.autopilot, hb.custom_mode),
            )

    def on_origin(self, o: Origin) -> None:
        if self.origin is None or o.source == "GPS_GLOBAL_ORIGIN":
            if self.origin is None:
                log.info("%s local origin from %s: %s", self.id, o.source, o.point)
            self.origin = o

    def on_param(self, p: ParamValue) -> None:
        self.params[p.name] = p.value

    def on_sample_seen(self) -> None:
        self.health.last_sample_s = self.clock()
        self.flags.discard("no_position")

    # ------------------------------------------------------------------------------------------
    # main thread: waits, setup, engage, arm/take-off, hold
    # ------------------------------------------------------------------------------------------
    def wait(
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

    def wait_retry(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        """Wait for cond, re-requesting the streams every RETRY_S meanwhile."""
        deadline = self.clock() + timeout_s
        while not cond() and self.clock() < deadline and not self.stop_event.is_set():
            self.wait(cond, min(RETRY_S, max(deadline - self.clock(), 0.0)))
            if not cond():
                self.request_streams()
        return cond()

    def open(self) -> None:
        """Wait for the autopilot's heartbeat (LinkError naming the URL if none)."""
        info = self.link.open(self.cfg.timeouts.heartbeat_s, self.stop_event)
        self.autopilot = info.autopilot
        self.health.last_heartbeat_s = self.clock()

    def request_streams(self) -> None:
        self.link.set_message_interval(
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.cfg.position_hz
        )
        self.link.request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if self.vcfg.origin_offset_m is None and self.origin is None:
            self.link.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
            self.link.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)

    def learn_vehicle(self) -> int:
        """Streams, origin offset and firmware version (the receive thread must be running);
        returns the setpoint type mask. SetupError if no origin comes."""
        t = self.cfg.timeouts
        self.request_streams()
        fleet_origin = self.cfg.fleet.origin.point()
        if self.vcfg.origin_offset_m is not None:
            offset = self.vcfg.origin_offset_m
            self.frame = LocalFrame.translation(offset, fleet_origin)
        else:
            if not self.wait_retry(lambda: self.origin is not None, t.origin_s):
                raise SetupError(
                    f"{self.link.url}: no GPS_GLOBAL_ORIGIN / HOME_POSITION within {t.origin_s:g} s "
                    f"(set vehicles[].origin_offset_m for {self.id} to fly without one)"
                )
            assert self.origin is not None
            # the autopilot's own projection about its EKF origin (docs/service.md, "Frames")
            self.frame = LocalFrame(self.origin.point, fleet_origin, projection_for(self.autopilot))
            offset = self.frame.offset_m
        if self.autopilot == "ardupilot":
            self.wait(lambda: self.version is not None, t.version_s)
        self.offset_ned_m = offset
        self.check_failsafe()
        mask = self.type_mask()
        log.info("%s: %s %s, origin offset (%.2f, %.2f, %.2f) m, %s projection, type_mask %d",
                 self.id, self.autopilot, self.version, *offset, self.frame.projection if
                 self.frame else "?", mask)  # fmt: skip
        return mask

    def read_param(self, name: str) -> float | None:
        """PARAM_REQUEST_READ until PARAM_VALUE comes (``failsafe.param_s``); None if not."""
        self.params.pop(name, None)
        deadline = self.clock() + self.cfg.failsafe.param_s
        while self.clock() < deadline and not self.stop_event.is_set():
            self.link.request_param(name)
            if self.wait(lambda: name in self.params, min(PARAM_RETRY_S, deadline - self.clock())):
                break
        return self.params.get(name)

    def check_failsafe(self) -> None:
        """PX4: what does the vehicle do when our setpoints stop? Return / Terminate / Disarm
        fly blind across the fleet: set Hold, or refuse, per ``failsafe.offboard_loss``."""
        policy = self.cfg.failsafe.offboard_loss
        if self.autopilot != "px4":
            return
        name = "COM_OBL_RC_ACT"
        value = self.read_param(name)
        if value is None:
            self.flags.add("failsafe_unknown")
            log.warning("%s: %s not read within %g s: the offboard-loss action is unknown",
                        self.id, name, self.cfg.failsafe.param_s)  # fmt: skip
            return
        act = int(value)
        if act not in PX4_OBL_UNSAFE:
            log.info("%s: offboard loss -> %s = %d", self.id, name, act)
            return
        what = (f"{name} = {act} ({PX4_OBL_UNSAFE[act]}): on offboard loss the vehicle would "
                "fly blind across the fleet")  # fmt: skip
        if policy == "accept":
            self.flags.add("failsafe_unsafe")
            log.warning("%s: %s (failsafe.offboard_loss: accept)", self.id, what)
            return
        if policy == "refuse":
            raise SetupError(f"{what}; set it to {PX4_OBL_HOLD} (Hold) or "
                             "failsafe.offboard_loss: set_hold")  # fmt: skip
        self.params.pop(name, None)
        self.link.set_param(name, PX4_OBL_HOLD, True)
        if not self.wait(lambda: self.params.get(name) == PX4_OBL_HOLD, self.cfg.failsafe.param_s):
            raise SetupError(f"{what}, and setting it to {PX4_OBL_HOLD} (Hold) was not confirmed")
        self.counters["failsafe_set_hold"] += 1
        log.warning("%s: %s: set to %d (Hold)", self.id, what, PX4_OBL_HOLD)

    def type_mask(self) -> int:
        choice = self.cfg.link.type_mask
        if choice == "vel_accel":
            return TYPE_MASK_VEL_ACCEL
        if choice == "vel_only":
            return TYPE_MASK_VEL_ONLY
        if self.autopilot == "ardupilot" and (self.version is None or self.version[:2] < (4, 1)):
            # ArduCopter < 4.1 drops velocity + acceleration silently; unknown version: be safe
            log.warning("%s: ArduPilot %s: velocity-only setpoints (type_mask %d)", self.id,
                        self.version, TYPE_MASK_VEL_ONLY)  # fmt: skip
            return TYPE_MASK_VEL_ONLY
        return TYPE_MASK_VEL_ACCEL

    def setup_done(self) -> None:
        self.state = State.WAITING_ENGAGE

    def request_mode(self, custom_mode: int, what: str, abortable: bool = True) -> bool:
        t = self.cfg.timeouts
        for attempt in range(MODE_TRIES):
            self.link.set_mode(custom_mode)
            if self.wait(
                lambda: same_mode(self.autopilot, self.mode, custom_mode),
                t.mode_ack_s / MODE_TRIES,
                abortable=abortable,
            ):
                return True
            log.info("%s: %s not confirmed yet (try %d)", self.id, what, attempt + 1)
        return same_mode(self.autopilot, self.mode, custom_mode)

    def engage(self) -> bool:
        """Stream > engage_stream_s, then OFFBOARD / GUIDED; ENGAGED once the heartbeat shows it."""
        if self.state is State.ENGAGED:
            return True
        if not self.armed:
            log.warning(
                "%s: not armed: not engaging (use --arm-takeoff or cmd arm_takeoff)", self.id
            )
            self.flags.add("waiting_for_arm")
            return False
        t = self.cfg.timeouts
        self.flags.discard("waiting_for_arm")
        self.streamer.resume()
        self.wait(
            lambda: self.streamer.streamed_for_s() >= t.engage_stream_s,
            t.engage_stream_s + t.mode_ack_s,
        )
        mode = engage_mode(self.autopilot)
        if self.request_mode(mode, mode_name(self.autopilot, mode)):
            self.state = State.ENGAGED
            self.flags.discard("engage_failed")
            log.info("%s: engaged in %s", self.id, mode_name(self.autopilot, mode))
            return True
        self.streamer.pause()
        self.state = State.WAITING_ENGAGE
        self.flags.add("engage_failed")
        log.error("%s: the vehicle did not switch to %s", self.id, mode_name(self.autopilot, mode))
        return False

    def arm_takeoff(self, down_m: Callable[[], float | None]) -> bool:
        """Arm and take off to the altitude band (only when asked: flag or command).
        ``down_m()``: the latest measured down [m, fleet frame], None before the first tick."""
        t = self.cfg.timeouts
        alt_local = -(-self.vcfg.altitude_m - self.offset_ned_m[2])  # above the local origin
        if self.autopilot == "ardupilot":
            self.request_mode(engage_mode("ardupilot"), "GUIDED")  # takeoff needs GUIDED
        deadline = self.clock() + t.arm_s  # an EKF may need a moment before it is armable
        while not self.armed and self.clock() < deadline and not self.stop_event.is_set():
            self.link.arm()
            self.wait(lambda: self.armed, RETRY_S)
        if not self.armed:
            log.error("%s: the vehicle did not arm", self.id)
            self.flags.add("arm_failed")
            return False
        self.flags.discard("arm_failed")
        if self.autopilot == "px4":
            # PX4's NAV_TAKEOFF param7 is AMSL; ArduCopter's is above home
            origin_alt = self.origin.point.alt_m if self.origin is not None else math.nan
            self.link.takeoff(origin_alt + alt_local)
        else:
            self.link.takeoff(alt_local)
        log.info("%s: armed, taking off to %.1f m", self.id, self.vcfg.altitude_m)

        def at_band() -> bool:
            d = down_m()
            return d is not None and abs(d + self.vcfg.altitude_m) < 1.0

        ok = self.wait(at_band, t.takeoff_s, 0.05)
        if not ok:
            log.warning("%s: take-off to %.1f m not confirmed", self.id, self.vcfg.altitude_m)
        return ok

    def hold(self) -> bool:
        """Hand the vehicle to a mode the firmware keeps without us, then stop commanding."""
        was_streaming = self.streamer.streaming
        self.state = State.HELD  # ticks now stream zero velocity (brake) while the mode changes
        ok = True
        if was_streaming and is_engaged(self.autopilot, self.mode):
            mode = hold_mode(self.autopilot, self.cfg.link.ardupilot_hold_mode)
            ok = self.request_mode(mode, mode_name(self.autopilot, mode), abortable=False)
            if ok:
                log.info("%s: vehicle handed to %s", self.id, mode_name(self.autopilot, mode))
            else:
                log.error("%s: hold mode not confirmed; the autopilot failsafe will act", self.id)
        self.streamer.pause()
        return ok

    def check_health(self) -> None:
        now, t = self.clock(), self.cfg.timeouts
        if now - self.health.last_sample_s > t.sample_s and "no_position" not in self.flags:
            self.flags.add("no_position")
            log.warning("%s: no LOCAL_POSITION_NED for > %g s: braking", self.id, t.sample_s)
        if now - self.health.last_heartbeat_s > t.link_lost_s and "link_lost" not in self.flags:
            self.flags.add("link_lost")
            log.warning("%s: no autopilot heartbeat for > %g s", self.id, t.link_lost_s)

    def recover_from_stall(self) -> bool:
        """The main thread: after the failsafe of our own stall, engage again (once the
        position samples flow). Returns True when it tried."""
        if self.state is not State.OVERRIDDEN or "stall_failsafe" not in self.flags:
            return False
        if self.clock() - self.health.last_sample_s > self.cfg.timeouts.sample_s:
            return False  # not recovered yet
        self.flags.discard("stall_failsafe")
        self.state = State.WAITING_ENGAGE
        ok = self.engage()
        log.info("%s: re-engaged after the stall failsafe: %s", self.id, ok)
        return True

    def status_flags(self) -> set[str]:
        """The flags plus the states that tools know as flags (``pilot_override``, ``held``)."""
        out = set(self.flags)
        if self.state is State.OVERRIDDEN:
            out.add("pilot_override")
        if self.state is State.HELD:
            out.add("held")
        return out
