"""Opening a Zenoh session: the one function every process uses (service, simulator, tools,
benchmarks, tests). Key expressions are in ``guidance.wire``; the bus on top is
``guidance.service.bus.ZenohBus``.

``ZenohConfig`` is the fleet config's ``zenoh`` section (``guidance.service.config``); the
simulator builds one from its ``sim.zenoh_connect`` / ``sim.zenoh_listen``. The session:

- connects to ``connect`` and listens on ``listen``, both explicit;
- with no ``listen`` endpoint, listens on loopback only, on a port the kernel picks
  (``tcp/127.0.0.1:0``). Zenoh 1.x's own default for a peer is ``tcp/[::]:0``, every
  interface. A peer needs *some* listener: peers do not relay for each other (nor does a
  router broker between them), each pair links directly, and a peer learns the others'
  listen locators by gossip. The loopback listener keeps that working between processes of
  one machine; a process that peers on other machines must reach names a reachable interface
  in ``listen`` (e.g. ``tcp/192.168.1.10:7447``);
- multicast scouting off (on only if the fleet config says ``multicast_scouting: true``);
- mode ``peer`` (``router``: the one fts-swarm runs in its own process).

A later change can merge a user's Zenoh JSON5 file (``zenoh.Config.from_file``) in
``session_config``: the settings above are written over it.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any, Literal

from .errors import GuidanceError

Mode = Literal["peer", "router"]
LOOPBACK_LISTEN = ("tcp/127.0.0.1:0",)  # the listener of a session given no listen endpoint


class BusError(GuidanceError, ConnectionError):
    """A Zenoh session cannot be opened (bad endpoint, port taken); names the endpoints."""


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh endpoints (``tcp/127.0.0.1:7447``); the fleet config's ``zenoh`` section."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False


def session_config(zc: ZenohConfig, mode: Mode = "peer") -> Any:
    """The ``zenoh.Config`` of a session (see the module docstring); raises ``zenoh.ZError``."""
    import zenoh

    conf = zenoh.Config()  # the place to start from a user's file (zenoh.Config.from_file)
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(zc.multicast_scouting)))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen or LOOPBACK_LISTEN)))
    return conf


def open_session(zc: ZenohConfig, mode: Mode = "peer", link_wait_s: float = 0.0) -> Any:
    """Open a ``zenoh.Session``; ``BusError`` names the endpoints when it cannot.

    ``link_wait_s`` > 0 with connect endpoints: wait (at most that long) until the session
    has a first link, so a first query does not go out into an empty network. Not reaching
    an endpoint is no error (Zenoh keeps trying): what then does not answer says so.
    """
    import zenoh

    try:
        session = zenoh.open(session_config(zc, mode))
    except zenoh.ZError as exc:
        raise BusError(
            f"zenoh: cannot open a {mode} session (connect={list(zc.connect)}, "
            f"listen={list(zc.listen or LOOPBACK_LISTEN)}): {exc}"
        ) from None
    if zc.connect and link_wait_s > 0.0:
        deadline = time.monotonic() + link_wait_s
        while time.monotonic() < deadline:
            if list(session.info.routers_zid()) or list(session.info.peers_zid()):
                break
            time.sleep(0.02)
    return session
