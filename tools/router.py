"""``fts-router``: the fleet's Zenoh router, with the fleet-tls access control list.

    fts-router --config FLEET.yaml --listen tls/0.0.0.0:7447 [--zenoh-config ZENOH.json5]
    fts-router --config FLEET.yaml --listen tls/0.0.0.0:7447 --print-config > zenohd.json5

A Python Zenoh session in router mode (this project ships no zenohd binary; a zenohd with
the same settings does the same job: ``--print-config`` prints them, as a JSON file for
``zenohd -c``, docs/security.md). With ``zenoh.profile: fleet-tls``
it presents the ``router`` certificate of ``zenoh.keys_dir``, requires a fleet certificate of
every client (mTLS) and enforces ``guidance.zenoh_session.access_control`` for the fleet's
vehicles; with ``insecure-loopback`` it is a plain router (no access control: nothing to
name a subject by). Runs until SIGINT / SIGTERM. Exit codes: 0, 2 bad input, 5 Zenoh.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from guidance.exitcodes import ExitCode
from guidance.service.bus import ZenohBus
from guidance.zenoh_session import (
    ROUTER_IDENTITY,
    BusError,
    ZenohConfig,
    access_control,
    open_session,
    session_config,
)

from .common import ToolError, ToolParser, load_config, split_endpoints
from .keys import make_keys

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SwarmSecurity:
    """``fts-swarm --secure``: keys made in the run directory, a tls/ router with the ACL,
    and what the fleet config, fts-sim and the services need to use them."""

    keys_dir: Path
    fleet: str
    ids: tuple[str, ...]

    @staticmethod
    def make(out: Path, fleet: str, ids: Sequence[str]) -> SwarmSecurity:
        keys = (out / "keys").resolve()
        make_keys(fleet, ids, keys, force=True)
        return SwarmSecurity(keys, fleet, tuple(ids))

    @staticmethod
    def endpoint(port: int) -> str:
        return f"tls/127.0.0.1:{port}"

    def zenoh_section(self) -> dict[str, Any]:
        return {"profile": "fleet-tls", "keys_dir": str(self.keys_dir)}

    def sim_sets(self) -> list[str]:
        return ["sim.zenoh_profile=fleet-tls", f"sim.zenoh_keys_dir={self.keys_dir}"]

    def open_router(self, endpoint: str) -> ZenohBus:
        zc = ZenohConfig(
            listen=(endpoint,),
            profile="fleet-tls",
            keys_dir=str(self.keys_dir),
            identity=ROUTER_IDENTITY,
        )
        try:
            return ZenohBus(zc, "router", acl=access_control(self.fleet, self.ids))
        except BusError as exc:
            raise ToolError(str(exc)) from None


def router_config(cfg_zenoh: ZenohConfig, listen: Sequence[str], zenoh_file: str) -> ZenohConfig:
    return ZenohConfig(
        connect=(),
        listen=tuple(listen) or cfg_zenoh.listen,
        multicast_scouting=cfg_zenoh.multicast_scouting,
        profile=cfg_zenoh.profile,
        config_file=zenoh_file or cfg_zenoh.config_file,
        keys_dir=cfg_zenoh.keys_dir,
        identity=ROUTER_IDENTITY,
    )


def main(argv: Sequence[str] | None = None) -> int:
    p = ToolParser(prog="fts-router", description="The fleet's Zenoh router (access control).")
    p.add_argument("--config", required=True, metavar="FLEET.yaml", help="the fleet config")
    p.add_argument("--listen", metavar="EP[,EP]", help="listen endpoints (default zenoh.listen)")
    p.add_argument("--zenoh-config", metavar="ZENOH.json5", help="a Zenoh file merged under ours")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the router's whole Zenoh configuration (JSON, for zenohd -c) and exit",
    )
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        cfg = load_config(args.config)
        zc = router_config(cfg.zenoh, split_endpoints(args.listen), args.zenoh_config or "")
        if not zc.listen:
            raise ToolError("no listen endpoint: give --listen tls/HOST:PORT or zenoh.listen")
        acl = (
            access_control(cfg.fleet.name, [v.id for v in cfg.vehicles])
            if zc.profile == "fleet-tls"
            else None
        )
    except (ToolError, BusError) as exc:
        print(f"fts-router: {exc}", file=sys.stderr)
        return int(ExitCode.BAD_INPUT)
    if args.print_config:
        try:
            print(str(session_config(zc, "router", acl)))
        except BusError as exc:
            print(f"fts-router: {exc}", file=sys.stderr)
            return int(ExitCode.BAD_INPUT)
        return 0
    try:
        session = open_session(zc, mode="router", acl=acl)
    except BusError as exc:
        log.error("%s", exc)
        return int(ExitCode.BUS)
    print(f"fts-router: listening on {', '.join(zc.listen)} ({zc.profile})", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
