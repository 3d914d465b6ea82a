"""An honest in-memory ``Link`` (guidance.service.link): tests push inbound events, read what was
sent, and make it fail on demand. A test double: production code never imports it."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from ..service.link import AutopilotInfo, Event, LinkError, LocalSetpoint, ParamValue
from ..service.modes import Autopilot


class FakeLink:
    """An honest in-memory ``Link``: tests push inbound events and read what was sent.

    Failure on demand: ``no_heartbeat`` (open times out), ``fail_sends`` (every send raises
    LinkError), ``drop_sends`` (sends vanish). Thread-safe like the real link.
    """

    def __init__(self, autopilot: Autopilot = "px4", url: str = "fake:") -> None:
        self.url = url
        self.autopilot: Autopilot = autopilot
        self.inbound: queue.Queue[Event] = queue.Queue()
        self.sent: list[tuple[float, str, Any]] = []
        self.no_heartbeat = False
        self.fail_sends = False
        self.drop_sends = False
        self.closed = False
        self.tx_t = 0.0
        self._lock = threading.Lock()
        self.on_send: Callable[[str, Any], None] | None = None
        # offboard loss: PX4 Hold after 1 s; ArduPilot GUIDED stops after 3 s, no GCS failsafe
        self.params: dict[str, float] = {"COM_OBL_RC_ACT": 5.0, "COM_OF_LOSS_T": 1.0,
                                         "GUID_TIMEOUT": 3.0, "FS_GCS_ENABLE": 0.0}  # fmt: skip

    def open(self, timeout_s: float, cancel: threading.Event | None = None) -> AutopilotInfo:
        if self.no_heartbeat:
            time.sleep(min(timeout_s, 0.05))
            raise LinkError(f"{self.url}: no autopilot heartbeat within {timeout_s:g} s")
        return AutopilotInfo(1, 1, self.autopilot)

    def recv(self, timeout_s: float) -> Event | None:
        try:
            return self.inbound.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def _record(self, kind: str, payload: Any) -> None:
        if self.fail_sends:
            raise LinkError(f"{self.url}: send failed (injected)")
        if self.drop_sends:
            return
        with self._lock:
            self.sent.append((time.monotonic(), kind, payload))
        if self.on_send is not None:
            self.on_send(kind, payload)

    def sent_of(self, kind: str) -> list[Any]:
        with self._lock:
            return [p for _, k, p in self.sent if k == kind]

    def send_setpoint(self, sp: LocalSetpoint) -> None:
        if not sp.finite():
            raise ValueError(f"non-finite setpoint {sp} (NaN never leaves)")
        self.tx_t = time.perf_counter()
        self._record("setpoint", sp)

    def send_heartbeat(self) -> None:
        self._record("heartbeat", None)

    def set_mode(self, custom_mode: int) -> None:
        self._record("mode", custom_mode)

    def arm(self) -> None:
        self._record("arm", None)

    def takeoff(self, altitude_m: float) -> None:
        self._record("takeoff", altitude_m)

    def request_message(self, msg_id: int) -> None:
        self._record("request", msg_id)

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        self._record("interval", (msg_id, rate_hz))

    def request_param(self, name: str) -> None:
        self._record("request_param", name)
        if name in self.params:  # answered as an autopilot does
            self.inbound.put(ParamValue(name, self.params[name]))

    def set_param(self, name: str, value: float, integer: bool) -> None:
        self._record("set_param", (name, value, integer))
        self.params[name] = float(int(value)) if integer else value
        self.inbound.put(ParamValue(name, self.params[name]))

    def close(self) -> None:
        self.closed = True
