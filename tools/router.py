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

``--count-denials``: the ACL's denials counted per identity and message (``DenialCounter``),
logged when they change and written to ``--denials-file`` (JSON, atomically). Zenoh 1.x keeps no
such counter; it traces each decision (``zenoh::net::routing::interceptor::access_control`` at
trace level), so the router session then runs in a child process whose trace this one reads:
every message the router handles costs a log line, the price of seeing the attempts.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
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


ACL_TRACE = "zenoh::net::routing::interceptor::access_control=trace"
# "<zid> on Interface(lo)+CertCommonName(a1)+Transport(Tls)+<zid> is ..." names the identity
_SUBJECT = re.compile(r"\b([0-9a-f]{8,32}) on \S*CertCommonName\(([^)]+)\)")
# a decision on one message, from the per-key cache: "Using cached result: ZID is unauthorized
# to Put (ingress) on KEY"
_DENIED = re.compile(
    r"Using cached result: ([0-9a-f]{8,32}) is unauthorized to (.+?) \((ingress|egress)\) on (\S+)"
)
# the cache being made when an identity first touches a key: one line per message kind
_CACHING = re.compile(r"ACL \((ingress|egress)\): caching permissions for `([^`]+)`")
_KIND = re.compile(
    r"([0-9a-f]{8,32}) on \S+ is (un)?authorized to (.+?) \((ingress|egress)\) on (\S+)\s*$"
)


DENIALS_EVERY_S = 1.0  # --count-denials: log and write the counts at most this often


class DenialCounter:
    """Counts the router's ACL denials from its access-control trace, per identity (the
    certificate common name; the session id until the name is known):

    - ``MESSAGE KEY``: a message denied at ingress (a put, a declaration) as decided from the
      per-key cache. A Zenoh client whose first put was denied often sends no more (its
      publisher sees nobody interested), so this counts attempts the router saw, not tries;
    - ``refused KEY``: an identity touched a key (a query, a put) on which it may neither put
      nor query (both unauthorized at ingress when the router made that key's cache, which it
      does at the identity's first message on the key). Zenoh does not always trace a line per
      denied query; this catches the first one.

    Egress denials are the router not forwarding to a subscriber, not attempts: not counted.
    Pure: feed it lines."""

    def __init__(self) -> None:
        self.names: dict[str, str] = {}
        self.denied: dict[str, Counter[str]] = {}
        self.total = 0
        self._block: dict[str, Any] | None = None  # the ingress cache being made

    def _count(self, zid: str, what: str) -> None:
        who = self.names.get(zid, zid)
        self.denied.setdefault(who, Counter())[what] += 1
        self.total += 1

    def _close_block(self) -> bool:
        b, self._block = self._block, None
        if b is not None and b["zid"] is not None and {"Put", "Query"} <= b["denied"]:
            self._count(b["zid"], f"refused {b['key']}")
            return True
        return False

    def feed(self, line: str) -> bool:
        """One trace line; True when it completed a denial."""
        m = _SUBJECT.search(line)
        if m is not None:
            self.names.setdefault(m.group(1), m.group(2))
        k = _KIND.search(line)
        b = self._block
        if k is not None and b is not None and k.group(4) == "ingress" and k.group(5) == b["key"]:
            b["zid"] = k.group(1)
            if k.group(2) is not None:
                b["denied"].add(k.group(3))
            return False
        counted = self._close_block()
        c = _CACHING.search(line)
        if c is not None:
            if c.group(1) == "ingress":
                self._block = {"key": c.group(2), "zid": None, "denied": set()}
            return counted
        d = _DENIED.search(line)
        if d is not None and d.group(3) == "ingress":
            self._count(d.group(1), f"{d.group(2)} {d.group(4)}")
            return True
        return counted

    def flush(self) -> None:
        """End of the trace (or a pause in it): close the cache being made."""
        self._close_block()

    def snapshot(self) -> dict[str, dict[str, int]]:
        return {who: dict(c) for who, c in sorted(self.denied.items())}


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _count_denials(argv: Sequence[str], denials_file: str, stop: threading.Event) -> int:
    """Run the router in a child process with the ACL trace on; count what it denies."""
    child_argv = [a for a in argv if a not in ("--count-denials",)]
    if "--denials-file" in child_argv:
        i = child_argv.index("--denials-file")
        del child_argv[i : i + 2]
    env = {**os.environ, "RUST_LOG": ACL_TRACE, "NO_COLOR": "1", "FTS_ROUTER_TRACE": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.router", *child_argv], stdout=subprocess.PIPE,
        stderr=None, text=True, env=env, bufsize=1,
    )  # fmt: skip
    counter = DenialCounter()
    out = Path(denials_file) if denials_file else None
    last_total, last_write = 0, 0.0

    def report(final: bool = False) -> None:
        nonlocal last_total, last_write
        now = time.monotonic()
        if counter.total == last_total or (not final and now - last_write < DENIALS_EVERY_S):
            return
        last_total, last_write = counter.total, now
        snap = counter.snapshot()
        log.warning("fts-router: %d ACL denials so far: %s", counter.total, snap)
        if out is not None:
            _write_json_atomic(out, {"total": counter.total, "denied": snap})

    def watch() -> None:
        stop.wait()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)

    threading.Thread(target=watch, daemon=True).start()
    if out is not None:
        _write_json_atomic(out, {"total": 0, "denied": {}})
    assert proc.stdout is not None
    for line in proc.stdout:
        if "access_control" not in line:
            print(line, end="", flush=True)  # the router's own lines (listening on ...)
            continue
        counter.feed(line)  # a cache being made closes at the next line (traffic never stops)
        report()
    rc = proc.wait()
    counter.flush()
    report(final=True)
    return rc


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
    p.add_argument(
        "--count-denials",
        action="store_true",
        help="count the ACL's denials per identity (logged; --denials-file), see the docs",
    )
    p.add_argument("--denials-file", default="", metavar="JSON", help="write the counts here")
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
    if args.count_denials:
        if zc.profile != "fleet-tls":
            print("fts-router: --count-denials needs zenoh.profile fleet-tls (an ACL)",
                  file=sys.stderr)  # fmt: skip
            return int(ExitCode.BAD_INPUT)
        return _count_denials(list(sys.argv[1:] if argv is None else argv), args.denials_file,
                              stop)  # fmt: skip
    if os.environ.get("FTS_ROUTER_TRACE") == "1":
        import zenoh

        zenoh.init_log_from_env_or("error")  # the ACL trace, read by the parent (--count-denials)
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
