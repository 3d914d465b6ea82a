"""The autopilot session: what the service says to the autopilot and what it learns from it.

Setup (heartbeat, streams, origin, version, type mask, failsafe parameters), engage (stream,
then OFFBOARD / GUIDED), arm and take off, hold (a mode the firmware keeps without us), the
pilot override, link health, the heading (``heading.HeadingKeeper``, sent in every setpoint).
The boot waits (origin, first sample, armable) are ``wait_boot``: bounded, logged, and never
given up while the autopilot is still making progress (docs/service.md, "Setup").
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
from .heading import HeadingKeeper
from .link import (
    TYPE_MASK_VEL_ACCEL,
    TYPE_MASK_VEL_ONLY,
    Attitude,
    Heartbeat,
    Link,
    Origin,
    ParamValue,
    Progress,
)
from .modes import Autopilot, engage_mode, hold_mode, is_engaged, mode_name, same_mode
from .streamer import Streamer

log = logging.getLogger(__name__)

RETRY_S = 1.0  # setup: re-request the streams / origin this often until they come
PARAM_RETRY_S = 0.5  # PARAM_REQUEST_READ re-sent this often until PARAM_VALUE comes
# PX4 COM_OBL_RC_ACT (offboard loss, no RC) values that fly blind across a fleet
PX4_OBL_UNSAFE = {3: "Return", 6: "Terminate", 7: "Disarm"}
PX4_OBL_HOLD = 5
# ArduCopter FS_GCS_ENABLE (ground-station loss) values that fly blind: RTL, SmartRTL, DO_LAND_START
APM_FS_GCS_UNSAFE = {1: "RTL", 2: "RTL or Continue", 3: "SmartRTL or RTL", 4: "SmartRTL or Land",
                     6: "Auto DO_LAND_START or RTL"}  # fmt: skip
APM_FS_GCS_BRAKE = 7  # Brake or Land
BOOT_LOG_EVERY_S = 5.0  # a boot wait says what it waits for this often
ATTITUDE_HZ = 10.0  # ATTITUDE requested at this rate (the heading at engage)
PROGRESS_HZ = 2.0  # EKF_STATUS_REPORT / ESTIMATOR_STATUS requested at this rate during setup
EKF_STATUS_REPORT_ID = 193  # ardupilotmega dialect (not in common)
AIRBORNE_M = 1.5  # armed and this high above the local origin: airborne, no take-off
STALL_WITHIN_S = 5.0  # a stall that ended this recently explains a failsafe mode change
MODE_TRIES = 3  # DO_SET_MODE sent this many times within timeouts.mode_ack_s


ORIGIN_PREFER_S = 0.5  # after HOME_POSITION, wait this long for GPS_GLOBAL_ORIGIN [s]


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
        self.heading = HeadingKeeper(self.vcfg.heading, clock)
        streamer.heading = self.heading.yaw_for
        self.last_progress_s = -math.inf  # the autopilot's latest sign of boot progress
        self.progress_what = ""
        self.system_status: int | None = None
        self.loss_timeout_s: float | None = None  # COM_OF_LOSS_T / GUID_TIMEOUT, read at setup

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
        if hb.system_status != self.system_status:
            self.system_status = hb.system_status
            self.on_progress(Progress(f"HEARTBEAT system_status {hb.system_status}"))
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

    def on_attitude(self, a: Attitude) -> None:
        self.heading.on_attitude(a.yaw_rad)

    def on_progress(self, p: Progress) -> None:
        self.last_progress_s = self.clock()
        self.progress_what = p.what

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

    def progressing(self) -> bool:
        """The autopilot is alive (heartbeats) and got on with its boot within progress_s."""
        now, t = self.clock(), self.cfg.timeouts
        return (now - self.health.last_heartbeat_s <= t.link_lost_s
                and now - self.last_progress_s <= t.progress_s)  # fmt: skip

    def wait_boot(
        self,
        cond: Callable[[], bool],
        what: str,
        timeout_s: float,
        retry: Callable[[], None] | None = None,
    ) -> bool:
        """Wait for cond, saying so, calling ``retry`` every RETRY_S (re-requests, ARM). Past
        timeout_s the wait goes on while the autopilot makes progress (``progressing``), never
        past ``timeouts.boot_max_s`` in all; False if it ended without cond."""
        t = self.cfg.timeouts
        start = self.clock()
        deadline, hard = start + timeout_s, start + max(t.boot_max_s, timeout_s)
        if cond():
            return True
        log.info("%s: waiting for %s (%g s, longer while the autopilot makes progress, at most "
                 "%g s)", self.id, what, timeout_s, max(t.boot_max_s, timeout_s))  # fmt: skip
        next_log = start + BOOT_LOG_EVERY_S
        extended = False
        while not cond() and not self.stop_event.is_set():
            now = self.clock()
            if now > deadline:
                if now > hard or not self.progressing():
                    break
                if not extended:
                    extended = True
                    self.counters["boot_wait_extended"] += 1
                    log.warning("%s: no %s after %g s, but the autopilot is still booting (%s): "
                                "waiting on", self.id, what, timeout_s, self.progress_what)  # fmt: skip
            if now >= next_log:
                next_log = now + BOOT_LOG_EVERY_S
                hb_age = now - self.health.last_heartbeat_s
                log.info("%s: still waiting for %s: %.0f s; heartbeat %.1f s ago; last progress: "
                         "%s %.0f s ago", self.id, what, now - start, hb_age,
                         self.progress_what or "none", now - self.last_progress_s)  # fmt: skip
            edge = deadline if now <= deadline else hard
            self.wait(cond, min(RETRY_S, max(edge - now, 0.01)))
            if retry is not None and not cond():
                retry()
        ok = cond()
        if ok:
            log.info("%s: %s after %.1f s", self.id, what, self.clock() - start)
        return ok

    def boot_failure(self, what: str, timeout_s: float) -> str:
        """Why a boot wait gave up: '... within N s' and the autopilot's last progress."""
        now = self.clock()
        why = (f"the autopilot made no progress for {now - self.last_progress_s:.0f} s "
               f"(last: {self.progress_what})" if self.progress_what else
               "the autopilot reported no boot progress")  # fmt: skip
        if now - self.health.last_heartbeat_s > self.cfg.timeouts.link_lost_s:
            why = "its heartbeats stopped"
        elif self.progressing():
            why = (f"still booting at timeouts.boot_max_s = {self.cfg.timeouts.boot_max_s:g} s; "
                   f"last progress: {self.progress_what}")  # fmt: skip
        return f"{self.link.url}: no {what} within {timeout_s:g} s ({why})"

    def open(self) -> None:
        """Wait for the autopilot's heartbeat (LinkError naming the URL if none)."""
        info = self.link.open(self.cfg.timeouts.heartbeat_s, self.stop_event)
        self.autopilot = info.autopilot
        self.health.last_heartbeat_s = self.clock()

    def request_streams(self) -> None:
        self.link.set_message_interval(
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.cfg.position_hz
        )
        self.link.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, ATTITUDE_HZ)
        if self.state is State.SETUP:  # the estimator's flags: the boot waits' progress signal
            ekf = (EKF_STATUS_REPORT_ID if self.autopilot == "ardupilot"
                   else mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS)  # fmt: skip
            self.link.set_message_interval(ekf, PROGRESS_HZ)
        self.link.request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if self.vcfg.origin_offset_m is None and self.origin is None:
            # requested (MAV_CMD_REQUEST_MESSAGE 49): PX4 sends it only on request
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
            what = "GPS_GLOBAL_ORIGIN / HOME_POSITION"
            if not self.wait_boot(lambda: self.origin is not None, f"the EKF origin ({what})",
                                  t.origin_s, self.request_streams):  # fmt: skip
                raise SetupError(
                    f"{self.boot_failure(what, t.origin_s)}; set vehicles[].origin_offset_m for "
                    f"{self.id} to fly without one"
                )
            assert self.origin is not None
            if self.origin.source != "GPS_GLOBAL_ORIGIN":
                # HOME_POSITION came first: the EKF origin itself is better (PX4's home is
                # where the vehicle booted, its altitude a GPS fix off the EKF's reference;
                # seen in SITL 0.8 m off). Both were requested; give the origin a moment.
                self.link.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
                self.wait(lambda: self.origin is not None and
                          self.origin.source == "GPS_GLOBAL_ORIGIN", ORIGIN_PREFER_S)  # fmt: skip
                if self.origin.source == "GPS_GLOBAL_ORIGIN":
                    log.info("%s local origin from GPS_GLOBAL_ORIGIN: %s", self.id,
                             self.origin.point)  # fmt: skip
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

    def wait_first_sample(self, cond: Callable[[], bool]) -> None:
        """The first LOCAL_POSITION_NED (a booting ArduCopter streams it once its EKF has a
        position: ~41-45 s on SITL); SetupError if it does not come."""
        t = self.cfg.timeouts
        if not self.wait_boot(cond, "the first LOCAL_POSITION_NED", t.first_sample_s,
                              self.request_streams):  # fmt: skip
            raise SetupError(self.boot_failure("LOCAL_POSITION_NED", t.first_sample_s))

    def read_params(self, *names: str) -> dict[str, float]:
        """PARAM_REQUEST_READ of each until its PARAM_VALUE comes, all within
        ``failsafe.param_s``; the ones read."""
        for name in names:
            self.params.pop(name, None)
        deadline = self.clock() + self.cfg.failsafe.param_s
        while self.clock() < deadline and not self.stop_event.is_set():
            missing = [n for n in names if n not in self.params]
            if not missing:
                break
            for name in missing:
                self.link.request_param(name)
            self.wait(lambda: all(n in self.params for n in names),
                      min(PARAM_RETRY_S, max(deadline - self.clock(), 0.0)))  # fmt: skip
        return {n: self.params[n] for n in names if n in self.params}

    def read_param(self, name: str) -> float | None:
        return self.read_params(name).get(name)

    def _set_blind_action(self, name: str, what: str, safe: int, safe_name: str) -> None:
        """An action that flies blind across the fleet: set ``safe``, refuse or accept, per
        ``failsafe.offboard_loss``."""
        policy = self.cfg.failsafe.offboard_loss
        if policy == "accept":
            self.flags.add("failsafe_unsafe")
            log.warning("%s: %s (failsafe.offboard_loss: accept)", self.id, what)
            return
        if policy == "refuse":
            raise SetupError(f"{what}; set it to {safe} ({safe_name}) or "
                             "failsafe.offboard_loss: set_hold")  # fmt: skip
        self.params.pop(name, None)
        self.link.set_param(name, safe, True)
        if not self.wait(lambda: self.params.get(name) == safe, self.cfg.failsafe.param_s):
            raise SetupError(f"{what}, and setting it to {safe} ({safe_name}) was not confirmed")
        self.counters["failsafe_set_hold"] += 1
        log.warning("%s: %s: set to %d (%s)", self.id, what, safe, safe_name)

    def check_margin(self, name: str, loss_s: float) -> None:
        """The autopilot's setpoint-loss timeout against the service's own brake path: a stalled
        compute is braked after command_stale_s (+ one streamer period); the margin left before
        the autopilot's own failsafe is logged, and warned about (flag ``failsafe_margin_small``)
        when it is below ``failsafe.min_margin_periods`` setpoint periods."""
        period = 1.0 / self.cfg.rates.setpoint_hz
        own = self.cfg.timeouts.command_stale_s + period
        margin = loss_s - own
        self.loss_timeout_s = loss_s
        periods = margin / period
        if periods < self.cfg.failsafe.min_margin_periods:
            self.flags.add("failsafe_margin_small")
            log.warning("%s: %s = %g s leaves %.2f s (%.1f setpoint periods) after our own "
                        "stale-command brake (%.2f s): a short stall hands the vehicle to the "
                        "autopilot's failsafe; raise %s or rates.setpoint_hz", self.id, name,
                        loss_s, margin, periods, own, name)  # fmt: skip
        else:
            log.info("%s: setpoint loss -> autopilot failsafe after %s = %g s; our stale-command "
                     "brake after %.2f s: margin %.2f s (%.1f setpoint periods)", self.id, name,
                     loss_s, own, margin, periods)  # fmt: skip

    def check_failsafe(self) -> None:
        """What does the vehicle do when our setpoints stop? PX4: COM_OF_LOSS_T, then
        COM_OBL_RC_ACT (no RC); Return / Terminate / Disarm fly blind across the fleet.
        ArduPilot: GUID_TIMEOUT stops it in GUIDED; FS_GCS_ENABLE's RTL-like actions fly blind.
        Set a safe action, or refuse, per ``failsafe.offboard_loss``; the loss timeout sizes the
        margin (``check_margin``)."""
        if self.autopilot == "ardupilot":
            self.check_failsafe_ardupilot()
            return
        if self.autopilot != "px4":
            return
        name = "COM_OBL_RC_ACT"
        got = self.read_params(name, "COM_OF_LOSS_T")
        if "COM_OF_LOSS_T" in got:
            self.check_margin("COM_OF_LOSS_T", got["COM_OF_LOSS_T"])
        else:
            log.warning("%s: COM_OF_LOSS_T not read within %g s: the offboard-loss timeout is "
                        "unknown", self.id, self.cfg.failsafe.param_s)  # fmt: skip
        value = got.get(name)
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
        self._set_blind_action(name, what, PX4_OBL_HOLD, "Hold")

    def check_failsafe_ardupilot(self) -> None:
        got = self.read_params("GUID_TIMEOUT", "FS_GCS_ENABLE")
        if "GUID_TIMEOUT" in got:
            self.check_margin("GUID_TIMEOUT", got["GUID_TIMEOUT"])
        if "FS_GCS_ENABLE" not in got:
            self.flags.add("failsafe_unknown")
            log.warning("%s: %s not read within %g s: the guided-loss / GCS-loss actions are "
                        "unknown", self.id, ", ".join(n for n in ("GUID_TIMEOUT", "FS_GCS_ENABLE")
                                                      if n not in got),
                        self.cfg.failsafe.param_s)  # fmt: skip
            return
        act = int(got["FS_GCS_ENABLE"])
        if act not in APM_FS_GCS_UNSAFE:
            log.info("%s: GCS loss -> FS_GCS_ENABLE = %d; guided loss: GUID_TIMEOUT stops the "
                     "vehicle", self.id, act)  # fmt: skip
            return
        what = (f"FS_GCS_ENABLE = {act} ({APM_FS_GCS_UNSAFE[act]}): on ground-station loss the "
                "vehicle would fly blind across the fleet")  # fmt: skip
        self._set_blind_action("FS_GCS_ENABLE", what, APM_FS_GCS_BRAKE, "Brake or Land")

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
        yaw = self.heading.engage()
        if math.isfinite(yaw):
            self.flags.discard("heading_unknown")
            log.info("%s: heading %s: %.1f deg at engage", self.id, self.vcfg.heading.mode,
                     math.degrees(yaw))  # fmt: skip
        elif self.vcfg.heading.mode != "none":
            self.flags.add("heading_unknown")
            log.warning("%s: no ATTITUDE: setpoints without yaw (heading %s not applied)",
                        self.id, self.vcfg.heading.mode)  # fmt: skip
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
        # logged before the flag is raised: whoever sees the flag finds the reason in the log
        log.error("%s: the vehicle did not switch to %s", self.id, mode_name(self.autopilot, mode))
        self.state = State.WAITING_ENGAGE
        self.flags.add("engage_failed")
        return False

    def arm_takeoff(self, down_m: Callable[[], float | None]) -> bool:
        """Arm and take off to the altitude band (only when asked: flag or command).
        ``down_m()``: the latest measured down [m, fleet frame], None before the first tick."""
        t = self.cfg.timeouts
        alt_local = -(-self.vcfg.altitude_m - self.offset_ned_m[2])  # above the local origin
        # the first control tick gives the measured height (right after setup there may be none)
        self.wait(lambda: down_m() is not None, max(1.0, 4.0 * t.sample_s))
        d = down_m()
        height = math.nan if d is None else -(d - self.offset_ned_m[2])  # above the local origin
        if self.armed and height > AIRBORNE_M:
            # a restart in flight: PX4 refuses NAV_TAKEOFF ("Already higher than takeoff
            # altitude"), ArduCopter refuses it airborne; engaging brings it to the band
            self.counters["takeoff_skipped"] += 1
            log.info("%s: already airborne (armed, %.1f m above the local origin): take-off "
                     "skipped", self.id, height)  # fmt: skip
            return True
        if self.autopilot == "ardupilot":
            self.request_mode(engage_mode("ardupilot"), "GUIDED")  # takeoff needs GUIDED
        # pre-arm checks (EKF, GPS) may need a while on a booting autopilot: a boot wait
        self.link.arm()
        self.wait_boot(lambda: self.armed, "the vehicle to arm (pre-arm checks)", t.arm_s,
                       self.link.arm)  # fmt: skip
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
