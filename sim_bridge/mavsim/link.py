"""MAVLink links of a simulated vehicle: UDP (PX4 SITL style), TCP server (ArduPilot SITL style)
and an in-memory fake, each with its own stream schedule, packer and fault injection.

A link never blocks: sockets are non-blocking, a full TCP buffer drops the packet (counted), a
vanished UDP peer is counted. The server's select loop calls ``fileno``/``on_readable``.
"""

from __future__ import annotations

import heapq
import logging
import random
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

from .config import LinkFaults

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535
MAX_TCP_CLIENTS = 4


SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing timestamps: 10 us units since 2015-01-01
UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})  # as PX4 and ArduPilot accept


def _accept_unsigned(mav: Any, msg_id: int) -> bool:
    """With a key set, PX4 (MAV_SIGN_CFG) and ArduPilot accept only RADIO_STATUS unsigned."""
    return msg_id in UNSIGNED_OK


def new_mav(
    sysid: int, compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1, signing_key: bytes | None = None
) -> Any:
    """A pymavlink MAVLink 2 codec (packing: seq per link; parsing: robust, never raises).
    With ``signing_key`` (32 bytes) it signs what it packs and its parser refuses frames
    unsigned (RADIO_STATUS excepted) or wrongly signed, as the firmware does once a key is set."""
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.robust_parsing = True
    if signing_key is not None:
        if len(signing_key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        m.signing.secret_key = signing_key
        m.signing.sign_outgoing = True
        m.signing.allow_unsigned_callback = _accept_unsigned
        m.signing.timestamp = int((max(time.time(), SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 1e5)
    return m


@dataclass
class StreamSchedule:
    """Per-link message intervals: name -> (interval_s, next_due_s); deadline scheduling."""

    defaults_hz: dict[str, float]
    interval_s: dict[str, float] = field(default_factory=dict)
    next_due_s: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, hz in self.defaults_hz.items():
            self.set_rate(name, hz, 0.0)

    def set_rate(self, name: str, hz: float, now_s: float) -> None:
        if hz <= 0.0:
            self.interval_s.pop(name, None)
            self.next_due_s.pop(name, None)
            return
        self.interval_s[name] = 1.0 / hz
        self.next_due_s[name] = now_s

    def reset(self, name: str, now_s: float) -> None:
        self.set_rate(name, self.defaults_hz.get(name, 0.0), now_s)

    def rate_hz(self, name: str) -> float:
        iv = self.interval_s.get(name)
        return 0.0 if iv is None else 1.0 / iv

    def due(self, now_s: float) -> list[str]:
        out = []
        nd = self.next_due_s
        for name, t in nd.items():
            if t <= now_s:
                out.append(name)
                nxt = t + self.interval_s[name]
                # Fell far behind (blackout of the loop): resynchronise instead of bursting.
                nd[name] = nxt if nxt > now_s else now_s + self.interval_s[name]
        return out


class Link(Protocol):
    """What a vehicle needs of a link."""

    name: str
    kind: str
    streams: StreamSchedule
    stats: Counter[str]

    def send_msg(self, msg: Any, now_s: float) -> None: ...


class LinkBase:
    """Packing, fault gate, delay queue and counters shared by every link kind."""

    def __init__(
        self,
        name: str,
        kind: str,
        sysid: int,
        streams: StreamSchedule,
        faults: LinkFaults,
        rng: random.Random,
        signing_key: bytes | None = None,
    ) -> None:
        self.name = name
        self.signing_key = signing_key
        self.kind = kind
        self.streams = streams
        self.faults = faults
        self.rng = rng
        self.tx = new_mav(sysid, signing_key=signing_key)
        self.stats: Counter[str] = Counter()
        self._delayed: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self.on_message: Callable[[Any, LinkBase, float], None] | None = None

    # --- outbound ---
    def send_msg(self, msg: Any, now_s: float) -> None:
        data = msg.pack(self.tx)
        # One sequence per link, as the firmware's channels: a receiver sees lost packets as gaps.
        self.tx.seq = (self.tx.seq + 1) & 0xFF
        self.send_bytes(data, now_s)

    def send_bytes(self, data: bytes, now_s: float) -> None:
        f = self.faults
        if f.blackouts and f.blacked_out(now_s):
            self.stats["out_blackout"] += 1
            return
        if f.loss_out > 0.0 and self.rng.random() < f.loss_out:
            self.stats["out_lost"] += 1
            return
        if f.delay_s > 0.0:
            self._seq += 1
            heapq.heappush(self._delayed, (now_s + f.delay_s, self._seq, data))
            return
        self._write(data)

    def flush_delayed(self, now_s: float) -> None:
        q = self._delayed
        while q and q[0][0] <= now_s:
            self._write(heapq.heappop(q)[2])

    def next_release_s(self) -> float | None:
        return self._delayed[0][0] if self._delayed else None

    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    def new_parser(self) -> Any:
        """A parser for one peer (with this link's signing key, if any)."""
        return new_mav(255, 190, self.signing_key)

    # --- inbound ---
    def deliver(self, data: bytes, parser: Any, now_s: float) -> None:
        """Parse bytes from one peer and hand each message to ``on_message``."""
        f = self.faults
        if f.blackouts and f.blacked_out(now_s):
            self.stats["in_blackout"] += 1
            return
        if f.loss_in > 0.0 and self.rng.random() < f.loss_in:
            self.stats["in_lost"] += 1
            return
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises a zoo of types on garbage: count, go on.
            self.stats["malformed"] += 1
            log.debug("%s: unparsable input (%s)", self.name, exc)
            return
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")):
                    self.stats["signing_rejected"] += 1  # unsigned or wrongly signed: dropped
                else:
                    self.stats["malformed"] += 1
                continue
            self.stats["in_msgs"] += 1
            if self.on_message is not None:
                self.on_message(m, self, now_s)


class MemoryLink(LinkBase):
    """An honest in-memory fake: ``sent`` holds every packet written, ``inject`` feeds bytes."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sent: list[bytes] = []
        self.parser = self.new_parser()
        self._rx = self.new_parser()

    def _write(self, data: bytes) -> None:
        self.stats["out_pkts"] += 1
        self.sent.append(data)

    def inject(self, data: bytes, now_s: float) -> None:
        self.deliver(data, self.parser, now_s)

    def sent_messages(self) -> list[Any]:
        out: list[Any] = []
        for pkt in self.sent:
            out.extend(self._rx.parse_buffer(pkt) or [])
        self.sent.clear()
        return out


class UdpLink(LinkBase):
    """PX4 SITL style: bound to a local port, sends to a remote port; after the first packet
    received it answers the sender's address (as PX4's mavlink module does)."""

    def __init__(
        self,
        *args: Any,
        bind: tuple[str, int],
        remote: tuple[str, int],
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"{self.name}: cannot bind UDP {bind[0]}:{bind[1]}") from exc
        self.local = self.sock.getsockname()
        self.remote = remote
        self.parser = self.new_parser()

    def fileno(self) -> int:
        return self.sock.fileno()

    def _write(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
            self.stats["out_pkts"] += 1
        except OSError:  # ECONNREFUSED from an earlier ICMP, ENOBUFS: a lossy link, not a crash
            self.stats["out_errors"] += 1

    def on_readable(self, now_s: float) -> None:
        for _ in range(64):
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.stats["in_errors"] += 1
                return
            self.remote = (addr[0], addr[1])
            self.deliver(data, self.parser, now_s)

    def close(self) -> None:
        self.sock.close()


class TcpServerLink(LinkBase):
    """ArduPilot SITL style: a TCP server port; every connected client gets the stream."""

    def __init__(self, *args: Any, bind: tuple[str, int], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setblocking(False)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"{self.name}: cannot bind TCP {bind[0]}:{bind[1]}") from exc
        self.sock.listen(MAX_TCP_CLIENTS)
        self.local = self.sock.getsockname()
        self.clients: dict[int, tuple[socket.socket, Any]] = {}
        self.on_client_closed: Callable[[int], None] | None = None

    def fileno(self) -> int:
        return self.sock.fileno()

    def accept(self) -> socket.socket | None:
        try:
            c, _ = self.sock.accept()
        except (BlockingIOError, InterruptedError):
            return None
        if len(self.clients) >= MAX_TCP_CLIENTS:
            c.close()
            self.stats["tcp_refused"] += 1
            return None
        c.setblocking(False)
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.clients[c.fileno()] = (c, self.new_parser())
        self.stats["tcp_accepted"] += 1
        return c

    def on_client_readable(self, fd: int, now_s: float) -> bool:
        """Read from one client; False when it closed (the caller unregisters it)."""
        entry = self.clients.get(fd)
        if entry is None:
            return False
        c, parser = entry
        try:
            data = c.recv(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            data = b""
        if not data:
            self.drop_client(fd)
            return False
        self.deliver(data, parser, now_s)
        return True

    def drop_client(self, fd: int) -> None:
        entry = self.clients.pop(fd, None)
        if entry is not None:
            if self.on_client_closed is not None:
                self.on_client_closed(fd)
            entry[0].close()
            self.stats["tcp_closed"] += 1

    def _write(self, data: bytes) -> None:
        for fd, (c, _) in list(self.clients.items()):
            try:
                n = c.send(data)
                if n != len(data):
                    # A partial write would corrupt the byte stream: this client is too slow.
                    self.stats["tcp_partial_drop"] += 1
                    self.drop_client(fd)
                else:
                    self.stats["out_pkts"] += 1
            except BlockingIOError:
                self.stats["out_full"] += 1
            except OSError:
                self.drop_client(fd)

    def close(self) -> None:
        for fd in list(self.clients):
            self.drop_client(fd)
        self.sock.close()
