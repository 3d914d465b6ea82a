"""Free loopback ports for tests, benchmarks and the tools (one implementation for all).

``free_port`` asks the kernel for an ephemeral port (bind to 0). ``free_udp_base`` finds ``n``
consecutive UDP ports for SITL-style port bases (14540+i): it probes by binding, below Linux's
ephemeral range (32768-60999) so no socket bound to port 0 takes one later, starting at a
pid-dependent place so parallel runs rarely probe the same range.
"""

from __future__ import annotations

import os
import socket

EPHEMERAL_LOW = 32768


def free_port(kind: int = socket.SOCK_STREAM, host: str = "127.0.0.1") -> int:
    """A port free now for ``kind`` (SOCK_STREAM or SOCK_DGRAM) on ``host``."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_udp_base(n: int, host: str = "127.0.0.1") -> int:
    """A base b with UDP ports b .. b+n-1 free now on ``host``."""
    low, high = 20000, EPHEMERAL_LOW - n
    start = low + (os.getpid() * 37) % (high - low)
    for base in [*range(start, high, n + 3), *range(low, start, n + 3)]:
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + k))
            return int(base)
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no {n} consecutive free UDP ports on {host} in {low}-{EPHEMERAL_LOW - 1}")
