"""Shared pieces of the ground-station tools: the fleet description, the bus and JSON queries on
it, the simulator's endpoint lines and a process supervisor.

Where a tool learns the fleet from (``FleetView``):

- ``--swarm DIR`` (or ``DIR/swarm.json``): written by ``fts-swarm``; names the generated fleet
  config, the Zenoh router endpoint and each vehicle's MAVLink links and sysid;
- ``--config FLEET.yaml [--zenoh EP[,EP]]``: a service fleet config (``config/fleet-example.yaml``);
  the endpoints default to its ``zenoh.connect``.

The tools talk over ``guidance.service.bus.ZenohBus`` (the service's own bus class); every key
comes from ``guidance.wire``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import math
import os
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NoReturn

from guidance.errors import ConfigError
from guidance.exitcodes import ExitCode
from guidance.service.bus import Bus, BusError, ZenohBus
from guidance.service.config import ServiceConfig, load_service_config
from guidance.wire import status_wildcard
from guidance.zenoh_session import GCS_IDENTITY, Mode, ZenohConfig

log = logging.getLogger(__name__)

SWARM_FILE = "swarm.json"
CONNECT_WAIT_S = 2.0  # a new Zenoh session: wait this long at most for its first link
EXIT_BAD_INPUT = ExitCode.BAD_INPUT  # every tool: bad arguments, unreadable or malformed files


class ToolError(Exception):
    """Bad input for a tool (unknown vehicle, malformed file, NaN ...); the message names it."""


class ToolParser(argparse.ArgumentParser):
    """argparse whose bad-argument exit is the shared ``ExitCode.BAD_INPUT`` (argparse's 2)."""

    def error(self, message: str) -> NoReturn:
        self.print_usage()
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


# ---------------------------------------------------------------------------------- fleet


@dataclass(frozen=True)
class VehicleLinks:
    """One vehicle as fts-swarm started it: MAVLink URLs (pymavlink / MAVSDK) and its sysid."""

    id: str
    sysid: int
    dialect: str
    mavlink: str  # the offboard / SERIAL0 link (fts-guidance uses it)
    gcs: str  # the ground-station link (fts-preflight, QGroundControl, MAVProxy)
    gcs_mavsdk: str


@dataclass(frozen=True)
class FleetView:
    """What a tool needs to know about a fleet."""

    cfg: ServiceConfig
    connect: tuple[str, ...]  # Zenoh endpoints to connect to
    links: dict[str, VehicleLinks] = field(default_factory=dict)
    config_path: Path | None = None
    zenoh_config: str = ""  # --zenoh-config (a Zenoh JSON5 file), over the config's

    @property
    def name(self) -> str:
        return self.cfg.fleet.name

    @property
    def ids(self) -> list[str]:
        return [v.id for v in self.cfg.vehicles]

    @property
    def zenoh(self) -> ZenohConfig:
        """The fleet config's ``zenoh`` section with the tool's endpoints: it connects and
        never takes the services' listen endpoints."""
        z = self.cfg.zenoh
        return ZenohConfig(
            self.connect,
            (),
            z.multicast_scouting,
            z.profile,
            self.zenoh_config or z.config_file,
            z.keys_dir,
            GCS_IDENTITY,  # fleet-tls: the tools are the ground station
        )

    def check_vehicle(self, vid: str) -> str:
        if vid not in self.ids:
            raise ToolError(
                f"unknown vehicle {vid!r} (fleet {self.name!r} has: {', '.join(self.ids)})"
            )
        return vid


def add_fleet_args(p: argparse.ArgumentParser) -> None:
    src = p.add_argument_group("fleet (one of)")
    src.add_argument("--swarm", metavar="DIR", help="an fts-swarm output directory (swarm.json)")
    src.add_argument(
        "--config", metavar="FLEET.yaml", help="a fleet config (fts-guidance --config)"
    )
    src.add_argument(
        "--zenoh",
        metavar="EP[,EP]",
        help="Zenoh endpoints to connect to (default: the swarm's router or the config's zenoh.connect)",
    )
    src.add_argument(
        "--zenoh-config",
        metavar="ZENOH.json5",
        help="a Zenoh configuration file merged under the fleet's settings (zenoh.config_file)",
    )


def split_endpoints(text: str | None) -> tuple[str, ...]:
    if not text:
        return ()
    return tuple(x.strip() for x in text.split(",") if x.strip())


def load_config(path: str | Path) -> ServiceConfig:
    try:
        cfg, _warnings = load_service_config(path)
    except ConfigError as exc:
        raise ToolError(f"fleet config {path}: {exc}") from None
    except OSError as exc:
        raise ToolError(f"fleet config {path}: cannot read ({exc})") from None
    return cfg


def swarm_file(path: str | Path) -> Path:
    p = Path(path)
    return p / SWARM_FILE if p.is_dir() else p


def read_swarm(path: str | Path) -> dict[str, Any]:
    p = swarm_file(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise ToolError(f"{p}: cannot read the swarm file ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ToolError(f"{p}: not JSON ({exc})") from None
    if not isinstance(data, dict) or "config" not in data or "zenoh" not in data:
        raise ToolError(f"{p}: not an fts-swarm file (needs 'config' and 'zenoh')")
    return data


def fleet_from_args(args: argparse.Namespace) -> FleetView:
    """The fleet from ``--swarm`` or ``--config`` (+ ``--zenoh``); ToolError names what is wrong."""
    if args.swarm and args.config:
        raise ToolError("give either --swarm or --config, not both")
    if args.swarm:
        data = read_swarm(args.swarm)
        cfg_path = Path(data["config"])
        if not cfg_path.is_absolute():
            cfg_path = swarm_file(args.swarm).parent / cfg_path
        cfg = load_config(cfg_path)
        links = {}
        for v in data.get("vehicles", []):
            try:
                links[v["id"]] = VehicleLinks(
                    str(v["id"]),
                    int(v["sysid"]),
                    str(v["dialect"]),
                    str(v["mavlink"]),
                    str(v["gcs"]),
                    str(v.get("gcs_mavsdk") or mavsdk_url(str(v["gcs"]))),
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise ToolError(
                    f"{swarm_file(args.swarm)}: bad vehicle entry {v!r} ({exc})"
                ) from None
        connect = split_endpoints(args.zenoh) or tuple(data["zenoh"])
        return FleetView(cfg, connect, links, cfg_path, _zenoh_file(args))
    if args.config:
        cfg = load_config(args.config)
        connect = split_endpoints(args.zenoh) or cfg.zenoh.connect
        return FleetView(cfg, tuple(connect), {}, Path(args.config), _zenoh_file(args))
    raise ToolError("no fleet: give --swarm DIR (from fts-swarm) or --config FLEET.yaml")


def _zenoh_file(args: argparse.Namespace) -> str:
    return str(getattr(args, "zenoh_config", None) or "")


def mavsdk_url(url: str) -> str:
    """pymavlink connection string -> MAVSDK URL (udpin:H:P, udpout:H:P, tcp:H:P, DEV,BAUD)."""
    if "://" in url:
        return url
    kind, sep, rest = url.partition(":")
    if sep and kind in ("udpin", "udp"):
        return f"udpin://{rest}"
    if sep and kind == "udpout":
        return f"udpout://{rest}"
    if sep and kind in ("tcp", "tcpout"):
        return f"tcpout://{rest}"
    if sep and kind == "tcpin":
        return f"tcpin://{rest}"
    dev, _, baud = url.partition(",")
    if dev.startswith("/dev/") or dev.upper().startswith("COM"):
        return f"serial://{dev}:{baud or 57600}"
    raise ToolError(
        f"cannot turn {url!r} into a MAVSDK URL (udpin:, udpout:, tcp:, /dev/tty*,BAUD)"
    )


# ---------------------------------------------------------------------------------- zenoh


def open_bus(zc: ZenohConfig, mode: Mode = "peer") -> ZenohBus:
    """The service's own bus class over the one session opener (``guidance.zenoh_session``):
    explicit endpoints, multicast scouting off, a loopback listener unless ``zc.listen`` names
    one. Waits up to ``CONNECT_WAIT_S`` for a first link when it connects."""
    if not zc.connect and not zc.listen:
        raise ToolError("no Zenoh endpoint: give --zenoh tcp/127.0.0.1:PORT (or --swarm DIR)")
    try:
        return ZenohBus(zc, mode, link_wait_s=CONNECT_WAIT_S)
    except BusError as exc:
        raise ToolError(str(exc)) from None


def query_json(
    bus: Bus, key: str, payload: dict[str, Any] | None, timeout_s: float, retry: bool = False
) -> list[dict[str, Any]]:
    """All JSON object replies to a query on ``key`` (a wildcard gives one per queryable).

    ``retry``: a query that ends without any reply (Zenoh ends it at once when it knows no
    matching queryable yet, e.g. just after connecting) is sent again until ``timeout_s``.
    Only for idempotent requests (a status, setting the same goal again).
    """
    body = b"" if payload is None else json.dumps(payload, allow_nan=True).encode()
    deadline = time.monotonic() + timeout_s
    while True:
        out = []
        for raw in bus.query(key, body, max(0.05, deadline - time.monotonic())):
            try:
                obj = json.loads(raw)
            except (ValueError, UnicodeDecodeError):
                log.warning("%s: a reply that is not JSON was ignored", key)
                continue
            if isinstance(obj, dict):
                out.append(obj)
        if out or not retry or time.monotonic() >= deadline:
            return out
        time.sleep(0.1)


def fleet_status(bus: Bus, fleet: str, timeout_s: float = 1.0) -> dict[str, dict[str, Any]]:
    """Status of every vehicle that answers ``fts/<fleet>/status/*``, by id."""
    out = {}
    for st in query_json(bus, status_wildcard(fleet), None, timeout_s):
        if isinstance(st.get("id"), str):
            out[st["id"]] = st
        else:
            log.warning("a status without an id was ignored: %.200s", st)
    return out


# ---------------------------------------------------------------------------------- fts-sim


def parse_sim_line(line: str) -> dict[str, str] | None:
    """One ``vehicle ID k v k v ...`` line of fts-sim -> {"id": ID, k: v, ...}; else None."""
    words = line.split()
    if len(words) < 2 or words[0] != "vehicle" or len(words) % 2:
        return None
    out = {"id": words[1]}
    for k, v in zip(words[2::2], words[3::2], strict=True):
        out[k] = v
    return out


# ---------------------------------------------------------------------------------- processes

_PR_SET_PDEATHSIG = 1
try:  # resolved once in the parent: the child only calls it (no loader work after fork)
    _PRCTL: Any = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # pragma: no cover - not Linux
    _PRCTL = None


def _child_setup() -> None:  # pragma: no cover - runs in the child between fork and exec
    # The supervisor died hard (SIGKILL): the kernel sends the child SIGTERM, no orphan.
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def pid_alive(pid: int) -> bool:
    """True while a process exists and is not a zombie (/proc; no psutil)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[str]
    expected_exit: bool = False
    log_file: IO[str] | None = None


class Supervisor:
    """Children in their own process groups; stop = SIGTERM the group, SIGKILL after a timeout.

    ``failed()`` names children that exited while they should be running. Use as a context
    manager: leaving it stops whatever still runs, whatever the reason.
    """

    def __init__(self) -> None:
        self.children: dict[str, Child] = {}

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all(5.0)

    def start(
        self,
        name: str,
        args: Sequence[str],
        *,
        log_path: Path | None = None,
        stdout: int | None = subprocess.DEVNULL,
        cwd: str | Path | None = None,
        env: dict[str, str] | None = None,
    ) -> subprocess.Popen[str]:
        if name in self.children and self.children[name].proc.poll() is None:
            raise RuntimeError(f"{name} is already running")
        log_file = log_path.open("w") if log_path is not None else None
        proc = subprocess.Popen(
            list(args),
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=log_file if log_file is not None else subprocess.DEVNULL,
            text=True,
            cwd=cwd,
            env=env,
            start_new_session=True,  # own process group: signals only through the supervisor
            preexec_fn=_child_setup,
        )
        self.children[name] = Child(name, proc, log_file=log_file)
        log.debug("started %s pid %d: %s", name, proc.pid, " ".join(args))
        return proc

    def pids(self) -> dict[str, int]:
        return {n: c.proc.pid for n, c in self.children.items()}

    def failed(self) -> list[tuple[str, int]]:
        return [
            (n, rc)
            for n, c in self.children.items()
            if not c.expected_exit and (rc := c.proc.poll()) is not None
        ]

    def stop(self, names: Sequence[str], timeout_s: float) -> dict[str, int]:
        """SIGTERM each group, wait up to timeout_s together, then SIGKILL; exit codes by name."""
        group = [self.children[n] for n in names if n in self.children]
        for c in group:
            c.expected_exit = True
            if c.proc.poll() is None:
                _signal_group(c.proc, signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        rcs: dict[str, int] = {}
        for c in group:
            try:
                rcs[c.name] = c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning(
                    "%s (pid %d) did not stop in %.0f s: killed", c.name, c.proc.pid, timeout_s
                )
                _signal_group(c.proc, signal.SIGKILL)
                rcs[c.name] = c.proc.wait(5.0)
            # the group may hold grandchildren: make sure nothing of it is left
            _signal_group(c.proc, signal.SIGKILL)
            if c.log_file is not None:
                c.log_file.close()
                c.log_file = None
        return rcs

    def stop_all(self, timeout_s: float) -> dict[str, int]:
        return self.stop(list(self.children), timeout_s)


def _signal_group(proc: subprocess.Popen[str], sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


# ---------------------------------------------------------------------------------- misc


def finite(x: Any) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def fmt(x: Any, spec: str = ".1f", none: str = "-") -> str:
    return none if not finite(x) else format(x, spec)
