"""The fleet bus: a narrow ``Bus`` port and its Zenoh implementation (the in-memory fake is
``guidance.testing.memorybus``).

What the service needs: publish bytes on a key, subscribe to a key expression with a callback,
answer queries on a key (request bytes -> reply bytes). Callbacks run on the transport's
thread and must only decode and store (latest value wins), never block; a polled subscription
queues its samples inside the transport until ``poll()`` (the control tick's thread). Keys come from
``guidance.wire``; sessions are opened by ``guidance.zenoh_session.open_session`` (the one place).
The ground-station tools talk through ``ZenohBus`` too.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any, Protocol

from ..zenoh_session import BusError as BusError
from ..zenoh_session import Mode, ZenohConfig, open_session

log = logging.getLogger(__name__)

SampleHandler = Callable[[str, bytes], None]
# a polled subscription's batch: the keys and the payloads of every sample waiting, in order
BatchHandler = Callable[[list[str], list[bytes]], None]
QueryHandler = Callable[[str, bytes], bytes]
# (key, payload, requester) -> reply; requester: the asking session's id as it claims it
# (Zenoh ``source_info``, attached by ``ZenohBus.query``), "" when none is attached
RequestHandler = Callable[[str, bytes, str], bytes]
POLL_CAPACITY = 4096  # samples a polled subscription holds between polls (the oldest go first)


class Bus(Protocol):
    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, handler: SampleHandler) -> None: ...

    def subscribe_polled(self, key_expr: str, handler: BatchHandler) -> None: ...

    def poll(self) -> int: ...

    def serve(self, key: str, handler: QueryHandler) -> None: ...

    def serve_requests(self, key: str, handler: RequestHandler) -> None: ...

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]: ...

    def close(self) -> None: ...


class ZenohBus:
    """The ``Bus`` over a Zenoh session opened by ``open_session`` (explicit endpoints, loopback
    listener unless ``listen`` is given, multicast scouting off); ``BusError`` if it cannot."""

    def __init__(
        self,
        zc: ZenohConfig,
        mode: Mode = "peer",
        link_wait_s: float = 0.0,
        acl: dict[str, Any] | None = None,  # a router's access control (zenoh_session)
    ) -> None:
        import zenoh

        self._zenoh = zenoh
        self._session: Any = open_session(zc, mode, link_wait_s, acl)
        self._keep: list[Any] = []
        self._batched: list[tuple[str, Any, BatchHandler]] = []
        self._poll_lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._querier_id: Any = None  # an entity of this session: names us in source_info
        self._query_sn = 0

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._session.declare_publisher(key)
                self._pubs[key] = pub
        pub.put(payload)

    def subscribe(self, key_expr: str, handler: SampleHandler) -> None:
        """``handler`` runs in Zenoh's thread on every sample (``subscribe_polled``: in the
        caller's, at ``poll()``)."""

        def cb(sample: Any) -> None:
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # never let a handler bug kill zenoh's thread
                log.exception("subscriber %s handler failed", key_expr)

        self._keep.append(self._session.declare_subscriber(key_expr, cb))

    def subscribe_polled(self, key_expr: str, handler: BatchHandler) -> None:
        """A polled subscription: samples wait in a ring channel inside Zenoh (no Python runs on
        arrival, the oldest is dropped beyond ``POLL_CAPACITY``), and its handler takes every
        sample waiting at a ``poll()`` in one call, in the caller's thread:
        ``handler(keys, payloads)`` (not called when none waits). The control tick polls: 50
        neighbours' callbacks taking the GIL in Zenoh's threads were most of its p99 latency. The drain crosses into Zenoh three times per sample (``try_recv``, the
        key, the payload's bytes) and runs no other Python per sample."""
        sub = self._session.declare_subscriber(
            key_expr, self._zenoh.handlers.RingChannel(POLL_CAPACITY)
        )
        self._keep.append(sub)
        self._batched.append((key_expr, sub, handler))

    def poll(self) -> int:
        """Hand every waiting sample of the polled subscriptions to its handler, here and now.
        One poller at a time: a second caller returns 0 at once (never blocks)."""
        if not self._poll_lock.acquire(blocking=False):
            return 0
        n = 0
        try:
            for key_expr, sub, batch in self._batched:
                keys: list[str] = []
                payloads: list[bytes] = []
                add_key, add_payload, recv = keys.append, payloads.append, sub.try_recv
                # at most a ring's worth per poll: a flood never keeps the tick draining
                for _ in range(POLL_CAPACITY):
                    if (sample := recv()) is None:
                        break
                    add_key(str(sample.key_expr))
                    add_payload(sample.payload.to_bytes())
                if keys:
                    n += len(keys)
                    try:
                        batch(keys, payloads)
                    except Exception:
                        log.exception("subscriber %s handler failed", key_expr)
        finally:
            self._poll_lock.release()
        return n

    def serve(self, key: str, handler: QueryHandler) -> None:
        self.serve_requests(key, lambda k, p, _requester: handler(k, p))

    def serve_requests(self, key: str, handler: RequestHandler) -> None:
        """Answer queries on ``key``; the handler also gets the requester (its session id as
        its ``source_info`` claims, "" without one)."""

        def cb(query: Any) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                si = query.source_info
                requester = "" if si is None else str(si.source_id.zid)
                query.reply(key, handler(str(query.key_expr), payload, requester))
            except Exception:  # never let a handler bug kill zenoh's thread
                log.exception("queryable %s handler failed", key)

        self._keep.append(self._session.declare_queryable(key, cb))

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """The payloads of every successful reply (a wildcard: one per queryable) within
        ``timeout_s``; ``b""``: a query without a payload."""
        with self._lock:
            if self._querier_id is None:
                q = self._session.declare_querier(key)
                self._keep.append(q)
                self._querier_id = q.id
            self._query_sn += 1
            info = self._zenoh.SourceInfo(self._querier_id, self._query_sn)
        out = []
        for reply in self._session.get(
            key, payload=payload or None, timeout=timeout_s, source_info=info
        ):
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
        return out

    def close(self) -> None:
        for ent in self._keep:
            try:
                ent.undeclare()
            except self._zenoh.ZError:
                pass
        self._keep.clear()
        self._pubs.clear()
        self._session.close()

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
