"""An in-memory ``Bus`` (a test double): synchronous delivery to every matching subscriber of
one hub, polled subscriptions queued like Zenoh's ring channel, drop on demand."""

from __future__ import annotations

import fnmatch
import threading
from collections import deque

from ..service.bus import (
    POLL_CAPACITY,
    BatchHandler,
    QueryHandler,
    RequestHandler,
    SampleHandler,
)


class MemoryHub:
    """Shared in-memory 'network' for ``MemoryBus`` instances (fakes), with drop on demand."""

    def __init__(self) -> None:
        self.subs: list[tuple[str, SampleHandler, deque[tuple[str, bytes]] | None]] = []
        self.queryables: dict[str, RequestHandler] = {}
        self.drop = False
        self.lock = threading.Lock()


class MemoryBus:
    """In-memory ``Bus``: synchronous delivery to every matching subscriber of the hub."""

    def __init__(self, hub: MemoryHub, requester: str = "") -> None:
        self.hub = hub
        self.requester = requester  # what this bus's queries claim to be (source_info)
        self.published: list[tuple[str, bytes]] = []
        self._batched: list[tuple[BatchHandler, deque[tuple[str, bytes]]]] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.published.append((key, payload))
        if self.hub.drop:
            return
        with self.hub.lock:
            subs = list(self.hub.subs)
        for expr, handler, queue in subs:
            if fnmatch.fnmatchcase(key, expr):
                if queue is None:
                    handler(key, payload)
                else:
                    queue.append((key, payload))  # like Zenoh's ring channel

    def subscribe(self, key_expr: str, handler: SampleHandler) -> None:
        with self.hub.lock:
            self.hub.subs.append((key_expr, handler, None))

    def subscribe_polled(self, key_expr: str, handler: BatchHandler) -> None:
        queue: deque[tuple[str, bytes]] = deque(maxlen=POLL_CAPACITY)
        with self.hub.lock:
            self.hub.subs.append((key_expr, lambda k, p: None, queue))
        self._batched.append((handler, queue))

    def poll(self) -> int:
        n = 0
        for batch, queue in self._batched:
            items = []
            while queue:
                items.append(queue.popleft())
            if items:
                batch([k for k, _ in items], [p for _, p in items])
                n += len(items)
        return n

    def serve(self, key: str, handler: QueryHandler) -> None:
        self.serve_requests(key, lambda k, p, _requester: handler(k, p))

    def serve_requests(self, key: str, handler: RequestHandler) -> None:
        with self.hub.lock:
            self.hub.queryables[key] = handler

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        with self.hub.lock:
            handler = self.hub.queryables.get(key)
        return [] if handler is None else [handler(key, payload, self.requester)]

    def close(self) -> None:
        pass
