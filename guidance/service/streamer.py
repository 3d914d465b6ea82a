"""The setpoint streamer (cflib's setpoint thread): separate from the compute.

The compute thread ``submit``s each new setpoint, which is sent at once (lowest latency) and
kept as the latest. The streamer thread re-sends the latest at ``rate_hz`` whenever nothing was
sent for a period (deadline scheduling, next_t += period), so the autopilot sees a steady stream
(PX4 OFFBOARD needs > 2 Hz; ArduPilot GUIDED stops after GUID_TIMEOUT). A command older than
``stale_s`` is replaced by the brake setpoint (zero velocity on all three axes, velocity only), counted. The
same thread sends our HEARTBEAT at ``heartbeat_hz``. ``pause`` stops the setpoints (the heartbeat
goes on): that is how the service stops commanding.

Every setpoint, the law's, a re-send or the brake, goes through ``envelope.clamp`` in ``_send``,
just before the write: a clamp that acts is counted (``envelope_counters``, ``envelope.<name>`` in
the status) and the latest send's clamps are ``last_clamps`` (status flag ``setpoint_clamped``).
After the clamp, ``heading`` (the session's ``HeadingKeeper.yaw_for``) puts the vehicle's heading
into every setpoint sent, the brake too (``link.with_yaw``; docs/service.md, "Heading").
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

from .envelope import Limits, clamp
from .link import BRAKE, Link, LinkError, LocalSetpoint, with_yaw

log = logging.getLogger(__name__)

STALL_GAP_S = 0.5  # a pause of the stream longer than this is remembered (``last_stall``)


class Streamer:
    def __init__(
        self,
        link: Link,
        rate_hz: float,
        stale_s: float,
        heartbeat_hz: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        *,
        limits: Limits,
        down_m: Callable[[], float | None] = lambda: None,
        on_fault: Callable[[BaseException], None] | None = None,
    ) -> None:
        self.link = link
        self.period_s = 1.0 / rate_hz
        self.stale_s = stale_s
        self.hb_period_s = 1.0 / heartbeat_hz
        self.clock = clock
        self._lock = threading.Lock()
        self._latest: LocalSetpoint = BRAKE
        self._latest_t = -1e9
        self._last_send_t = -1e9
        self._streaming = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters: Counter[str] = Counter()
        self.limits = limits
        self.down_m = down_m  # latest measured down [m, fleet frame], for the altitude band
        self.envelope_counters: Counter[str] = Counter()
        self.last_clamps: tuple[str, ...] = ()
        self.last_stall: tuple[float, float] = (0.0, 0.0)  # (start, end) of the last long pause
        self.on_fault = on_fault  # an unexpected exception in the thread (a bug) goes here
        self.streaming_since: float | None = None
        # the heading for a setpoint [rad, NaN: none], set by the session (heading.HeadingKeeper)
        self.heading: Callable[[LocalSetpoint], float] | None = None

    @property
    def streaming(self) -> bool:
        return self._streaming

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="setpoint-streamer", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def resume(self) -> None:
        with self._lock:
            if not self._streaming:
                self._streaming = True
                self.streaming_since = self.clock()

    def pause(self) -> None:
        with self._lock:
            self._streaming = False
            self.streaming_since = None

    def _note_gap(self, now: float) -> None:
        """Keep the latest long pause of the stream (ours: a stall), for the session to tell
        the failsafe of our own stall from a pilot's mode change (caller holds the lock)."""
        gap = now - self._last_send_t
        if self._last_send_t > 0.0 and gap > STALL_GAP_S:
            self.last_stall = (now - gap, now)

    def stalled_recently(self, min_gap_s: float, within_s: float) -> bool:
        """A pause of the stream longer than ``min_gap_s`` that ended less than ``within_s``
        ago (or has not ended: streaming but nothing sent for ``min_gap_s``)."""
        now = self.clock()
        with self._lock:
            if self._streaming and now - self._last_send_t > min_gap_s:
                return True
            t0, t1 = self.last_stall
        return t1 - t0 > min_gap_s and now - t1 < within_s

    def streamed_for_s(self) -> float:
        since = self.streaming_since
        return 0.0 if since is None else self.clock() - since

    def submit(self, sp: LocalSetpoint) -> bool:
        """Store as latest; send now if streaming. Returns True if sent."""
        now = self.clock()
        with self._lock:
            self._latest, self._latest_t = sp, now
            if not self._streaming:
                return False
            self._note_gap(now)
            self._last_send_t = now
        return self._send(sp)

    def _send(self, sp: LocalSetpoint) -> bool:
        sp, acted = clamp(sp, self.down_m(), self.limits)
        self.last_clamps = acted
        for name in acted:
            self.envelope_counters[name] += 1
        if acted and self.envelope_counters[acted[0]] == 1:  # first time each: say so once
            log.warning("setpoint clamped by the envelope (%s): sent %s", ", ".join(acted), sp)
        if self.heading is not None:
            sp = with_yaw(sp, self.heading(sp))
        try:
            self.link.send_setpoint(sp)
        except (LinkError, ValueError) as exc:
            self.counters["send_error"] += 1
            log.warning("setpoint not sent: %s", exc)
            return False
        self.counters["sent"] += 1
        return True

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # a bug: never a silent dead thread
            if self.on_fault is None:
                raise
            self.on_fault(exc)

    def _loop(self) -> None:
        next_sp = self.clock()
        next_hb = next_sp
        while not self._stop.is_set():
            now = self.clock()
            if now >= next_hb:
                next_hb += self.hb_period_s
                if next_hb < now:
                    next_hb = now + self.hb_period_s
                try:
                    self.link.send_heartbeat()
                except LinkError as exc:
                    self.counters["heartbeat_error"] += 1
                    log.debug("heartbeat not sent: %s", exc)
            if now >= next_sp:
                next_sp += self.period_s
                if next_sp < now:  # overran: skip, never burst
                    next_sp = now + self.period_s
                sp: LocalSetpoint | None = None
                with self._lock:
                    if self._streaming and now - self._last_send_t >= 0.9 * self.period_s:
                        sp = self._latest
                        if now - self._latest_t > self.stale_s:
                            sp = BRAKE
                            self.counters["stale_brake"] += 1
                        self._note_gap(now)
                        self._last_send_t = now
                if sp is not None:
                    self.counters["resent"] += 1
                    self._send(sp)
            self._stop.wait(max(min(next_sp, next_hb) - self.clock(), 0.0))
