"""The one live fleet of the system tests: real processes on loopback.

``LiveFleet`` starts an fts-sim process (N vehicles, from a scenario file), reads the links it
prints, writes a fleet config, and starts fts-guidance processes (each listening for Zenoh on
its own free 127.0.0.1 port and connecting to the simulator's endpoint, if any, and to every
guidance process started before it). Every process runs in its own process group with its log
in a file under the test's directory; ``close`` ends every group (SIGTERM, then SIGKILL), and
the ``live_fleet`` fixture (tests/system/conftest.py) calls it and prints every log's tail when
the test failed. ``SwarmRun`` is fts-swarm (which starts such a fleet itself) as a subprocess.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import yaml

from guidance.ports import free_port, free_udp_base
from tests.helpers import wait_for
from tools.common import parse_sim_line, pid_alive

if TYPE_CHECKING:
    from guidance.service.bus import ZenohBus as ZenohBusT

ROOT = Path(__file__).resolve().parents[2]


class Processes:
    """Subprocesses of one test, each in its own process group, each with a log file."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[str]] = {}
        self.logs: dict[str, Path] = {}
        self._files: list[IO[str]] = []

    def start(
        self, name: str, args: list[str], stdout: int | None = subprocess.DEVNULL, log: str = ""
    ) -> subprocess.Popen[str]:
        """Start ``args`` (from the repository root) as ``name``; stderr (and stdout, unless
        it is a pipe) goes to ``log`` (default NAME.log) under the test's directory."""
        path = self.tmp / (log or f"{name}.log")
        f = path.open("w")
        self._files.append(f)
        p = subprocess.Popen(
            args,
            cwd=ROOT,
            stdout=f if stdout is None else stdout,
            stderr=f,
            text=True,
            start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.procs[name] = p
        self.logs[name] = path
        return p

    def stop(self, names: list[str] | None = None, timeout_s: float = 20.0) -> dict[str, int]:
        """SIGTERM ``names`` (default: all), wait for each; SIGKILL what outlives ``timeout_s``.
        Returns the exit codes."""
        chosen = {n: p for n, p in self.procs.items() if names is None or n in names}
        for p in chosen.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        rcs = {}
        for n, p in chosen.items():
            try:
                rcs[n] = p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                _killpg(p)
                rcs[n] = p.wait(5.0)
        return rcs

    def close(self) -> None:
        """Kill every process group still alive (children included) and close the logs."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                pass
            _killpg(p)
        for f in self._files:
            f.close()

    def tails(self, chars: int = 3000) -> str:
        for f in self._files:
            f.flush()
        return "\n".join(
            f"--- {n} ({p})\n{p.read_text(errors='replace')[-chars:]}"
            for n, p in self.logs.items()
            if p.is_file()
        )


def _killpg(p: subprocess.Popen[str]) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)  # the group: children the process started too
    except (ProcessLookupError, PermissionError):
        pass
    if p.poll() is None:
        p.wait(5.0)


def dialect_sets(dialect: str, n: int) -> list[str]:
    """fts-sim --set options for free loopback MAVLink ports of ``n`` vehicles."""
    if dialect == "px4":
        base = free_udp_base(n + 1)
        return [f"sim.px4_offboard_remote_base={base}", f"sim.px4_gcs_remote_port={base + n}",
                "sim.px4_offboard_local_base=0", "sim.px4_gcs_local_base=0"]  # fmt: skip
    return ["sim.ap_tcp_base=0"]


class LiveFleet:
    """fts-sim + fts-guidance processes (+ Zenoh between them) for one system test."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        tmp.mkdir(parents=True, exist_ok=True)
        self.procs = Processes(tmp)
        self.links: dict[str, dict[str, str]] = {}
        self.sim_endpoint: str | None = None
        self.zports: dict[str, int] = {}
        self.cfg_path = tmp / "fleet.yaml"
        self.started: dict[str, int] = {}  # guidance processes started per vehicle

    # -- the simulator
    def start_sim(
        self,
        scenario: Path,
        dialect: str,
        n: int,
        args: tuple[str, ...] = (),
        sets: tuple[str, ...] = (),
        zenoh_fleet: str | None = None,
    ) -> dict[str, dict[str, str]]:
        """Start fts-sim for ``n`` vehicles on free loopback ports (with a Zenoh listener on one,
        publishing fleet ``zenoh_fleet``, if given); wait for "ready". Returns (and keeps)
        each vehicle's link line ({"id", "mavlink", "gcs", "sysid", ...})."""
        all_sets = [*dialect_sets(dialect, n), *sets]
        if zenoh_fleet is not None:
            port = free_port()
            self.sim_endpoint = f"tcp/127.0.0.1:{port}"
            all_sets += ["sim.zenoh=true", f"sim.fleet={zenoh_fleet}",
                         f"sim.zenoh_listen=[tcp/127.0.0.1:{port}]"]  # fmt: skip
        cmd = [sys.executable, "-m", "sim_bridge.mavsim.cli", "--scenario", str(scenario),
               "--dialect", dialect, *args]  # fmt: skip
        for s in all_sets:
            cmd += ["--set", s]
        sim = self.procs.start("sim", cmd, stdout=subprocess.PIPE)
        assert sim.stdout is not None
        for line in sim.stdout:  # fts-sim prints its links, then "ready" (or exits)
            if line.strip() == "ready":
                break
            e = parse_sim_line(line)
            if e:
                self.links[e["id"]] = e
        assert len(self.links) == n, f"fts-sim did not start: {self.procs.tails()}"
        return self.links

    @property
    def sim(self) -> subprocess.Popen[str]:
        return self.procs.procs["sim"]

    # -- the guidance processes
    def write_config(self, cfg: dict[str, Any]) -> Path:
        self.cfg_path.write_text(yaml.safe_dump(cfg))
        return self.cfg_path

    def zenoh_endpoint(self, vid: str) -> str:
        """The Zenoh endpoint vehicle ``vid``'s guidance process listens on."""
        if vid not in self.zports:
            self.zports[vid] = free_port()
        return f"tcp/127.0.0.1:{self.zports[vid]}"

    def spawn(self, vid: str, *args: str, record: bool = False) -> subprocess.Popen[str]:
        """Start (or restart) fts-guidance for ``vid`` on its fts-sim link, with the fleet config.
        It connects to the simulator's Zenoh endpoint and to every guidance process started
        before it (first start order), listens on its own port. ``record``: --record
        VID-K.csv (K: the K-th start of this vehicle; see ``record_path``)."""
        k = self.started.get(vid, 0)
        self.started[vid] = k + 1
        listen = self.zenoh_endpoint(vid)
        order = list(self.zports)
        before = order[: order.index(vid)]
        connect = [*([self.sim_endpoint] if self.sim_endpoint else []),
                   *(self.zenoh_endpoint(v) for v in before)]  # fmt: skip
        cmd = [sys.executable, "-m", "guidance.service.cli", "--config", str(self.cfg_path),
               "--vehicle", vid, "--mavlink", self.links[vid]["mavlink"],
               "--listen", listen]  # fmt: skip
        if connect:
            cmd += ["--zenoh", ",".join(connect)]
        if record:
            cmd += ["--record", str(self.record_path(vid, k))]
        return self.procs.start(f"{vid}-{k}", [*cmd, *args], log=f"{vid}-{k}.log")

    def record_path(self, vid: str, k: int = 0) -> Path:
        return self.tmp / f"{vid}-{k}.csv"

    def guidance(self, vid: str) -> subprocess.Popen[str]:
        """The latest guidance process of ``vid``."""
        return self.procs.procs[f"{vid}-{self.started[vid] - 1}"]

    def log(self, vid: str) -> Path:
        return self.procs.logs[f"{vid}-{self.started[vid] - 1}"]

    def stop(self) -> dict[str, int]:
        """SIGTERM the guidance processes (latest of each vehicle), then the simulator. Returns
        the guidance exit codes by vehicle id."""
        latest = {f"{v}-{k - 1}": v for v, k in self.started.items()}
        rcs = self.procs.stop(list(latest))
        self.procs.stop(["sim"], timeout_s=30.0)
        return {latest[n]: rc for n, rc in rcs.items()}

    def close(self) -> None:
        self.procs.close()


# ---------------------------------------------------------------------------------- fts-swarm


def processes_mentioning(text: str) -> list[int]:
    """Live processes whose command line contains ``text`` (from /proc, no psutil)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and pid_alive(int(d.name)):
            out.append(int(d.name))
    return out


class SwarmRun:
    """fts-swarm on ``scenario`` as a subprocess (it starts fts-sim and the services itself)."""

    def __init__(self, tmp: Path, scenario: Path, *args: str) -> None:
        self.out = tmp / "out"
        self.log = (tmp / "swarm.log").open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tools.swarm", str(scenario), "--out", str(self.out), *args],
            cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        self.tmp = tmp

    def info(self) -> dict[str, Any]:
        def read() -> dict[str, Any] | None:
            p = self.out / "swarm.json"
            if self.proc.poll() is not None:
                raise AssertionError(f"fts-swarm exited early: {self.text()}")
            return json.loads(p.read_text()) if p.is_file() else None

        return wait_for(read, 60.0, "swarm.json", every_s=0.2)

    def text(self) -> str:
        self.log.flush()
        return (self.tmp / "swarm.log").read_text()

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"fts-swarm still running after {timeout_s} s: {self.text()}"
            ) from None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(40.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        for pid in processes_mentioning(str(self.out)):
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.log.close()

    def assert_nothing_left(self, info: dict[str, Any]) -> None:
        alive = {n: p for n, p in info["pids"].items() if pid_alive(p)}
        assert not alive, alive
        assert processes_mentioning(str(self.out)) == []
        assert not list(self.out.rglob("*.tmp*")), list(self.out.rglob("*.tmp*"))


def tool(name: str, *args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    """Run a ground-station tool (``python -m tools.NAME ARGS``) to completion."""
    return subprocess.run(
        [sys.executable, "-m", f"tools.{name}", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


# ------------------------------------------------------------------ a crossing pair on fts-sim

CROSSING_LAW: dict[str, Any] = {
    "d_m": 1.0, "eps_s": 0.5, "delta_e": 0.5, "d_s": 3.0, "R_c": 10.0, "d_r": 3.5,
    "k_1": 4.0, "Delta_e": 0.3, "speed_max": 6.0, "velocity_max": 8.0, "accel_max": 6.0,
    "w_av": [0.0, 0.0], "delta_w": 0.3,
}  # fmt: skip
# v0 flies north along east = 0; v1 flies east along north = 10, ahead of v0 at the crossing.
CROSSING = (("v0", (-40.0, 0.0), (40.0, 0.0), 5.0), ("v1", (10.0, -40.0), (10.0, 40.0), 6.0))
CROSSING_FENCE = 80.0  # the geofence: |north|, |east| <= this [m]


def start_crossing_pair(live: LiveFleet, fleet: str, **config: Any) -> ZenohBusT:
    """fts-sim (PX4, autopilot plant, recording its truth in ``live.tmp/sim``) with the
    crossing pair, both fts-guidance processes (--arm-takeoff, --record), and a bus of the
    test's own on the simulator's endpoint; ``config``: extra fleet-config sections."""
    from sim_bridge.scenario import check_assumptions, load_scenario

    agents = [{"id": v, "start": list(s), "goal": list(g), "altitude_m": a}
              for v, s, g, a in CROSSING]  # fmt: skip
    scen = live.tmp / "scenario.yaml"
    scen.write_text(yaml.safe_dump({
        "schema_version": 1, "name": fleet, "duration_s": 3600.0, "agents": agents,
        "wind": {"kind": "constant"}, "sensing": {"model": "none"}, "law": CROSSING_LAW,
    }))  # fmt: skip
    assert check_assumptions(load_scenario(scen)[0]) == []
    live.start_sim(scen, "px4", 2, zenoh_fleet=fleet,
                   args=("--plant", "autopilot", "--record", str(live.tmp / "sim")))  # fmt: skip
    f = CROSSING_FENCE
    live.write_config({
        "schema_version": 1,
        "fleet": {"name": fleet, "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594,
                                            "alt_m": 488.0},
                  "geofence": {"north_min_m": -f, "north_max_m": f, "east_min_m": -f,
                               "east_max_m": f}},
        "vehicles": [{"id": a["id"], "altitude_m": a["altitude_m"], "goal_m": a["goal"]}
                     for a in agents],
        "neighbours": {"max_speed_mps": 10.0, "latency_s": 0.02, "forget_s": 60.0},
        "records": {"dir": ""},
        "law": CROSSING_LAW,
        **config,
    })  # fmt: skip
    for v, *_ in CROSSING:
        live.zenoh_endpoint(v)
    for v, *_ in CROSSING:
        live.spawn(v, "--arm-takeoff", record=True)
    assert live.sim_endpoint is not None
    from guidance.service.bus import ZenohBus
    from guidance.zenoh_session import ZenohConfig

    return ZenohBus(ZenohConfig(connect=(live.sim_endpoint,)))


def status_of(bus: ZenohBusT, fleet: str, vid: str) -> dict[str, Any]:
    from guidance.wire import status_key

    for reply in bus.query(status_key(fleet, vid), b"", 1.0):
        return json.loads(reply)  # type: ignore[no-any-return]
    return {}
