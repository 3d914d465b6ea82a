"""The one wait helper of the test suite: poll a condition until it holds or a timeout passes.

Every test that waits for something (a status, a message, a process's output) waits through
``wait_for``; none sleeps a fixed time to "let things settle".
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_for(cond: Callable[[], T | None], timeout_s: float, what: str, every_s: float = 0.02) -> T:
    """Call ``cond`` every ``every_s`` seconds until it returns a truthy value, and return that
    value. Raise AssertionError naming ``what`` and ``timeout_s`` when it has not held within
    ``timeout_s`` seconds (``cond`` is always called at least once, and once more at the
    deadline). An exception raised by ``cond`` propagates (a process that died early, say).

    ``every_s`` may be 0 when ``cond`` blocks by itself (a ``recv`` with a timeout)."""
    value = poll(cond, timeout_s, every_s)
    if not value:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
    return value


def poll(cond: Callable[[], T | None], timeout_s: float, every_s: float = 0.02) -> T | None:
    """The loop of ``wait_for`` without the verdict: ``cond``'s first truthy value, or its last
    falsy one at the deadline (for a test that records an outcome and asserts on it later)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        left = deadline - time.monotonic()
        if left <= 0:
            return value
        if every_s > 0:
            time.sleep(min(every_s, left))
