"""``fts-swarm``: fly a scenario live: fts-sim + one fts-guidance per class-A vehicle + Zenoh.

    fts-swarm [SCENARIO.yaml] [--out DIR] [--dialect px4|ardupilot] [--plant paper|autopilot]
              [--timeout S] [--gcs-port P] [--no-gif]

1. A Zenoh router in this process on ``tcp/127.0.0.1:<free port>`` (multicast scouting off).
2. ``fts-sim`` with the scenario, on free port bases (PX4: UDP, ArduPilot: TCP), publishing the
   class-B bodies over the router, recording the ground truth into ``DIR/sim``.
3. A fleet config ``DIR/fleet.yaml`` generated from the scenario (law, altitude bands, goals,
   geofence = the scenario's extent + 200 m, sysids) and one ``fts-guidance --arm-takeoff`` per
   vehicle on its offboard link (logs in ``DIR/logs``, per-tick records in ``DIR/vehicles``).
   ``DIR/swarm.json`` names the router, every link and every pid: ``fts-fleet --swarm DIR``,
   ``fts-goal --swarm DIR``, ``fts-preflight --swarm DIR`` attach to the running swarm.
4. Progress from the status queryables until every vehicle has stayed within the scenario's
   tolerance of its goal for its ``hold_s``, or the timeout (default: the scenario's duration).
5. Stop: SIGTERM to every service (each hands its vehicle to a hold mode), then to the sim
   (which writes its records), SIGKILL to whatever is left after a timeout. Each child runs in
   its own process group and gets SIGTERM from the kernel if this process dies hard.
6. ``DIR/trajectories.npz``: the one trajectory record (``sim_bridge.trajectory``), fts-sim's
   ground truth merged with every service's per-tick journal on the simulator's clock
   (estimates, desired velocity, command, flags: ``merge_journals`` says how samples are
   aligned); ``DIR/metrics.json`` (the simulator's ground-truth metrics + a ``swarm`` section)
   and the figures of ``sim_bridge.figures`` from that record, all written atomically.

Ctrl-C (SIGINT) or SIGTERM, or any child exiting on its own, stops everything the same way.

Exit codes (``guidance.exitcodes``, README "Exit codes"): 0 every vehicle arrived and the true
minimum separation >= d_m; 1 timeout (not every vehicle arrived); 4 the minimum separation fell
below d_m (takes precedence over 1); 8 a child failed (the simulator did not start, or a process
exited on its own); 2 bad input (scenario file, arguments); 130 interrupted (SIGINT / SIGTERM).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import IO, Any

import numpy as np
import yaml

from guidance.errors import ConfigError
from guidance.exitcodes import ExitCode
from guidance.ports import free_port, free_udp_base
from guidance.service.records import JournalError
from guidance.zenoh_session import ZenohConfig
from sim_bridge.journals import read_journal
from sim_bridge.mavsim.config import SimConfig
from sim_bridge.metrics import trajectory_metrics, write_json_atomic
from sim_bridge.scenario import Scenario, load_scenario
from sim_bridge.trajectory import FILE_NAME, Trajectory, TrajectoryError, merge_journals

from .common import (
    SWARM_FILE,
    Supervisor,
    ToolError,
    ToolParser,
    fleet_status,
    fmt,
    mavsdk_url,
    open_bus,
    parse_sim_line,
)
from .fleet import render_table
from .router import SwarmSecurity

log = logging.getLogger(__name__)

EXIT_OK, EXIT_TIMEOUT, EXIT_BAD_INPUT = ExitCode.OK, ExitCode.NOT_DONE, ExitCode.BAD_INPUT
EXIT_SEPARATION, EXIT_CHILD = ExitCode.UNSAFE, ExitCode.CHILD_FAILED
EXIT_INTERRUPTED = ExitCode.INTERRUPTED
DEFAULT_SCENARIO = "config/scenarios/demo-6.yaml"
GEOFENCE_MARGIN_M = 200.0
SIM_READY_S = 60.0  # fts-sim prints its endpoints within this
SERVICE_STOP_S = 15.0  # a service hands its vehicle to hold (<= mode_ack_s) and exits
SIM_STOP_S = 30.0  # the simulator writes its records on SIGTERM


# ---------------------------------------------------------------------------------- pieces


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def fleet_name(sc: Scenario) -> str:
    name = "".join(c if c.isalnum() or c in "-_" else "-" for c in sc.name) or "swarm"
    return name[:40]


def fleet_config(sc: Scenario, name: str, router: str, sysids: dict[str, int]) -> dict[str, Any]:
    """The service config (guidance.service.config) of the scenario's class-A vehicles."""
    sim = SimConfig()
    pts = [*(a.start for a in sc.agents), *(a.goal for a in sc.agents)]
    pts += [tuple(p) for p in sc.obstacle_set().state(0.0)[0].tolist()]
    m = GEOFENCE_MARGIN_M
    law = {
        k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(sc.law).items()
    }
    latency_s, max_speed_mps = 0.05, 20.0
    # The injected error gets what eps_s leaves after the transport latency, so Assumption 2
    # holds for the real sensing (the service warns otherwise).
    room = max(0.0, sc.law.eps_s - latency_s * max_speed_mps)
    pos_b = sc.sensing.pos_bound_m if sc.sensing.pos_bound_m is not None else sc.law.eps_s
    vel_b = sc.sensing.vel_bound_mps if sc.sensing.vel_bound_mps is not None else sc.law.eps_s
    return {
        "schema_version": 1,
        "fleet": {
            "name": name,
            "origin": {
                "lat_deg": sim.origin_lat_deg,
                "lon_deg": sim.origin_lon_deg,
                "alt_m": sim.origin_alt_m,
            },
            "geofence": {
                "north_min_m": round(min(p[0] for p in pts) - m, 1),
                "north_max_m": round(max(p[0] for p in pts) + m, 1),
                "east_min_m": round(min(p[1] for p in pts) - m, 1),
                "east_max_m": round(max(p[1] for p in pts) + m, 1),
            },
            "strict_goal_spacing": False,
        },
        "vehicles": [
            {
                "id": a.id,
                "altitude_m": float(a.altitude_m),
                "goal_m": [float(a.goal[0]), float(a.goal[1])],
                "origin_offset_m": None,
                "target_system": int(sysids[a.id]),
            }
            for a in sc.agents
        ],
        "zenoh": {"connect": [router], "listen": [], "multicast_scouting": False},
        "neighbours": {"max_speed_mps": max_speed_mps, "latency_s": latency_s},
        "sensing": {
            "model": sc.sensing.model,
            "pos_bound_m": round(min(pos_b, room), 6),
            "vel_bound_mps": round(min(vel_b, room), 6),
            "seed": int(sc.seed),
        },
        "records": {"dir": ""},
        "law": law,
    }


class LineReader:
    """Drains a child's stdout on a thread (the pipe never fills), lines into a queue."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: queue.Queue[str | None] = queue.Queue()
        self._t = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._t.start()

    def _run(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.put(line)
        self.lines.put(None)  # EOF


@dataclasses.dataclass
class Arrival:
    """Per vehicle: since when it is within tolerance (None: not now)."""

    tol_m: float
    hold_s: float
    since: dict[str, float | None]

    def update(self, status: dict[str, dict[str, Any]], now: float) -> None:
        for vid in self.since:
            d = (status.get(vid) or {}).get("distance_to_goal_m")
            if isinstance(d, int | float) and d <= self.tol_m:
                if self.since[vid] is None:
                    self.since[vid] = now
            elif vid in status:  # no answer this time: keep the last verdict
                self.since[vid] = None

    def arrived(self, now: float) -> list[str]:
        return [v for v, t in self.since.items() if t is not None and now - t >= self.hold_s]


def missed_ticks(status: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``missed_tick_share``: control periods without a tick over all periods, every service
    together (their ``ticks`` / ``missed_ticks`` counters, the latest status each answered);
    ``missed_tick_share_max``: the worst service's; ``missed_ticks`` per vehicle. None when no
    service answered."""
    per: dict[str, dict[str, int]] = {}
    for vid, st in status.items():
        c = st.get("counters") or {}
        ticks, missed = c.get("ticks"), c.get("missed_ticks", 0)
        if isinstance(ticks, int) and isinstance(missed, int):
            per[vid] = {"ticks": ticks, "missed": missed}
    total = sum(v["ticks"] + v["missed"] for v in per.values())
    shares = [v["missed"] / (v["ticks"] + v["missed"]) for v in per.values() if v["ticks"]]
    return {
        "missed_tick_share": round(sum(v["missed"] for v in per.values()) / total, 5)
        if total
        else None,
        "missed_tick_share_max": round(max(shares), 5) if shares else None,
        "missed_ticks": per,
    }


# ---------------------------------------------------------------------------------- the run


class Swarm:
    def __init__(self, sc: Scenario, args: Any, out: Path, stop: threading.Event) -> None:
        self.sc = sc
        self.args = args
        self.out = out
        self.stop_event = stop
        self.sup = Supervisor()
        self.router: Any = None
        self.secure: SwarmSecurity | None = None
        self.name = fleet_name(sc)
        self.links: list[dict[str, str]] = []
        self.info: dict[str, Any] = {}
        self.reason = ""
        self.failed: list[tuple[str, int]] = []
        self.goals: dict[str, tuple[float, float]] = {a.id: a.goal for a in sc.agents}
        self.last_status: dict[str, dict[str, Any]] = {}  # per vehicle, the latest answer

    # -- setup
    def _sim_args(self, router: str) -> list[str]:
        a = self.args
        n = len(self.sc.agents)
        sets = [
            "sim.zenoh=true",
            f"sim.fleet={self.name}",
            f"sim.zenoh_connect=[{router}]",
            *(self.secure.sim_sets() if self.secure else []),
        ]
        if a.dialect == "px4":
            base = free_udp_base(n + (0 if a.gcs_port else 1))
            gcs = a.gcs_port or base + n
            sets += [
                f"sim.px4_offboard_remote_base={base}",
                f"sim.px4_gcs_remote_port={gcs}",
                "sim.px4_offboard_local_base=0",
                "sim.px4_gcs_local_base=0",
            ]
        else:
            sets.append("sim.ap_tcp_base=0")  # ephemeral TCP servers, printed
        args = [sys.executable, "-m", "sim_bridge.mavsim.cli", "--scenario", str(a.scenario)]
        args += ["--dialect", a.dialect, "--record", str(self.out / "sim")]
        if a.plant:
            args += ["--plant", a.plant]
        for s in sets:
            args += ["--set", s]
        return args

    def _start_sim(self, router: str) -> bool:
        proc = self.sup.start(
            "fts-sim",
            self._sim_args(router),
            log_path=self.out / "logs" / "fts-sim.log",
            stdout=subprocess.PIPE,
        )
        assert proc.stdout is not None
        reader = LineReader(proc.stdout)
        deadline = time.monotonic() + SIM_READY_S
        while time.monotonic() < deadline and not self.stop_event.is_set():
            try:
                line = reader.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                break
            if line.strip() == "ready":
                return True
            e = parse_sim_line(line)
            if e is not None:
                self.links.append(e)
        if not self.stop_event.is_set():
            rc = proc.poll()
            tail = _tail(self.out / "logs" / "fts-sim.log")
            self.reason = f"fts-sim did not get ready (exit code {rc}): {tail}"
        return False

    def _fleet_config(self, router: str, sysids: dict[str, int]) -> dict[str, Any]:
        cfg = fleet_config(self.sc, self.name, router, sysids)
        cfg["state"] = {"dir": str(self.out / "state")}  # goals kept across a service restart
        if self.secure is not None:
            cfg["zenoh"].update(self.secure.zenoh_section())
        return cfg

    def _start_services(self, router: str, cfg_path: Path) -> None:
        for e in self.links:
            vid = e["id"]
            args = [
                sys.executable, "-m", "guidance.service.cli", "--config", str(cfg_path),
                "--vehicle", vid, "--mavlink", e["mavlink"], "--zenoh", router,
                *([] if self.secure else ["--listen", f"tcp/127.0.0.1:{free_port()}"]),
                "--record", str(self.out / "vehicles" / f"{vid}.csv"), "--arm-takeoff",
            ]  # fmt: skip
            self.sup.start(vid, args, log_path=self.out / "logs" / f"{vid}.log")

    def _write_info(self, router: str) -> None:
        self.info = {
            "fleet": self.name,
            "config": "fleet.yaml",
            "zenoh": [router],
            "scenario": str(self.args.scenario),
            "dialect": self.args.dialect,
            "plant": self.args.plant or self.sc.plant,
            "vehicles": [
                {
                    "id": e["id"],
                    "sysid": int(e["sysid"]),
                    "dialect": e["dialect"],
                    "mavlink": e["mavlink"],
                    "gcs": e["gcs"],
                    "gcs_mavsdk": mavsdk_url(e["gcs"]),
                    "mavsdk": e["mavsdk"],
                }
                for e in self.links
            ],
            "pids": {"fts-swarm": os.getpid(), **self.sup.pids()},
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        write_json_atomic(self.out / SWARM_FILE, self.info)

    # -- the run
    def run(self) -> int:
        t0 = time.monotonic()
        for sub in ("logs", "vehicles"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        for stale in (
            self.out / "metrics.json",
            self.out / "sim" / "metrics.json",
            self.out / "sim" / FILE_NAME,
            self.out / FILE_NAME,
        ):
            stale.unlink(missing_ok=True)  # a failed run must not leave an old result behind
        port = free_port()
        if self.args.secure:  # fleet-tls: keys in the run directory, the router enforces the ACL
            self.secure = SwarmSecurity.make(self.out, self.name, [a.id for a in self.sc.agents])
            router = self.secure.endpoint(port)
            self.router = self.secure.open_router(router)
        else:
            router = f"tcp/127.0.0.1:{port}"
            self.router = open_bus(ZenohConfig(listen=(router,)), mode="router")
        arrived: list[str] = []
        try:
            with self.sup:
                if not self._start_sim(router):
                    return self._finish(
                        t0, [], EXIT_INTERRUPTED if self.stop_event.is_set() else EXIT_CHILD
                    )
                if len(self.links) != len(self.sc.agents):
                    self.reason = f"fts-sim printed {len(self.links)} vehicles, expected {len(self.sc.agents)}"
                    return self._finish(t0, [], EXIT_CHILD)
                sysids = {e["id"]: int(e["sysid"]) for e in self.links}
                cfg_path = self.out / "fleet.yaml"
                write_text_atomic(
                    cfg_path,
                    "# generated by fts-swarm from " + str(self.args.scenario) + "\n"
                    + yaml.safe_dump(self._fleet_config(router, sysids), sort_keys=False),
                )  # fmt: skip
                self._start_services(router, cfg_path)
                self._write_info(router)
                self._print_start()
                arrived = self._progress(t0)
                self._stop_children()
            return self._finish(t0, arrived, EXIT_OK)
        finally:
            self.sup.stop_all(5.0)  # idempotent; nothing is left even after an exception
            if self.router is not None:
                self.router.close()

    def _print_start(self) -> None:
        print(f"fts-swarm: {len(self.links)} vehicles, fleet {self.name}, {self.args.dialect}, "
              f"output {self.out}", flush=True)  # fmt: skip
        print(
            f"  attach: fts-fleet --swarm {self.out}   fts-goal --swarm {self.out} ...", flush=True
        )
        for e in self.links:
            print(f"  {e['id']}: sysid {e['sysid']}  guidance on {e['mavlink']}  GCS on {e['gcs']}",
                  flush=True)  # fmt: skip

    def _progress(self, t0: float) -> list[str]:
        sc = self.sc
        ids = [a.id for a in sc.agents]
        arr = Arrival(sc.tolerance_m, sc.hold_s, dict.fromkeys(ids))
        deadline = t0 + self.args.timeout
        tty = sys.stdout.isatty()
        next_t = time.monotonic()
        last_line = -math.inf
        while not self.stop_event.is_set():
            failed = self.sup.failed()
            if failed:
                self.failed = failed
                names = ", ".join(f"{n} (exit code {rc})" for n, rc in failed)
                self.reason = f"child exited on its own: {names}"
                log.error("%s: stopping everything", self.reason)
                return arr.arrived(time.monotonic())
            now = time.monotonic()
            status = fleet_status(self.router, self.name, 0.4)
            self.last_status.update(status)
            arr.update(status, now)
            self._note_goals(status)
            done = arr.arrived(now)
            elapsed = now - t0
            if tty:
                title = (f"fts-swarm {self.name}  {elapsed:6.1f} s  arrived {len(done)}/{len(ids)}  "
                         f"(Ctrl-C stops)")  # fmt: skip
                sys.stdout.write("\x1b[H\x1b[2J" + render_table(ids, status, title) + "\n")
                sys.stdout.flush()
            elif now - last_line >= 5.0:
                last_line = now
                far = [
                    f"{v} {fmt((status.get(v) or {}).get('distance_to_goal_m'), '.0f')}"
                    for v in ids
                ]
                print(f"[{elapsed:6.1f} s] arrived {len(done)}/{len(ids)}  to goal [m]: "
                      f"{', '.join(far)}", flush=True)  # fmt: skip
            if len(done) == len(ids):
                self.reason = (
                    f"every vehicle within {sc.tolerance_m:g} m of its goal for {sc.hold_s:g} s"
                )
                return done
            if now >= deadline:
                self.reason = (
                    f"timeout after {self.args.timeout:g} s: arrived {len(done)}/{len(ids)}"
                )
                return done
            next_t += 0.5
            self.stop_event.wait(max(0.0, next_t - time.monotonic()))
        self.reason = "interrupted"
        return arr.arrived(time.monotonic())

    def _note_goals(self, status: dict[str, dict[str, Any]]) -> None:
        """The goals the services fly now (an operator may have changed some with fts-goal)."""
        for vid, st in status.items():
            g = st.get("goal") or {}
            n, e = g.get("north_m"), g.get("east_m")
            if vid in self.goals and isinstance(n, int | float) and isinstance(e, int | float):
                self.goals[vid] = (float(n), float(e))

    def _stop_children(self) -> None:
        """Services first (each hands its vehicle to a hold mode), then the sim (records)."""
        rcs = self.sup.stop([e["id"] for e in self.links], SERVICE_STOP_S)
        rcs.update(self.sup.stop(["fts-sim"], SIM_STOP_S))
        self.info["exit_codes"] = rcs

    # -- results
    def _finish(self, t0: float, arrived: list[str], code: int) -> int:
        self.sup.stop_all(5.0)
        ids = [a.id for a in self.sc.agents]
        interrupted = self.stop_event.is_set()
        if interrupted:
            code = EXIT_INTERRUPTED
            self.reason = self.reason or "interrupted"
        elif self.failed:
            code = EXIT_CHILD
        sim_dir = self.out / "sim"
        metrics: dict[str, Any] = {}
        mj = sim_dir / "metrics.json"
        if mj.is_file():
            try:
                metrics = json.loads(mj.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                log.error("%s unreadable: %s", mj, exc)
        if code == EXIT_OK:
            min_sep = metrics.get("min_separation_m")
            if not metrics:
                code, self.reason = EXIT_CHILD, "fts-sim wrote no metrics.json"
            elif min_sep is not None and min_sep < self.sc.law.d_m:
                code = EXIT_SEPARATION
            elif len(arrived) < len(ids):
                code = EXIT_TIMEOUT
        swarm = {
            "exit_code": code,
            "reason": self.reason,
            "arrived": sorted(arrived),
            "all_arrived": len(arrived) == len(ids),
            "wall_time_s": round(time.monotonic() - t0, 3),
            "dialect": self.args.dialect,
            "plant": self.args.plant or self.sc.plant,
            "fleet": self.name,
            "child_exit_codes": self.info.get("exit_codes", {}),
            "failed_children": [n for n, _ in self.failed],
            **missed_ticks(self.last_status),
        }
        if metrics and (sim_dir / FILE_NAME).is_file():
            try:
                metrics = self._merged_record(metrics)
            except TrajectoryError as exc:
                log.error("the merged record not written: %s", exc)
        if metrics or sim_dir.is_dir():
            write_json_atomic(self.out / "metrics.json", {**metrics, "swarm": swarm})
        figures: list[Path] = []
        if metrics and not interrupted and (self.out / FILE_NAME).is_file():
            from sim_bridge.figures import FiguresError, write_figures

            try:
                figures = write_figures(self.out, self.out, gif=not self.args.no_gif)
            except FiguresError as exc:
                log.error("figures not written: %s", exc)
        self._summary(code, metrics, swarm, figures)
        return code

    def _merged_record(self, metrics: dict[str, Any]) -> dict[str, Any]:
        """DIR/trajectories.npz: fts-sim's ground truth (DIR/sim) merged with every service's
        journal (DIR/vehicles/ID.csv) on the simulator's clock (``merge_journals``), with the
        goals flown at the end; metrics re-scored against those goals if an operator changed
        some (fts-sim scores the scenario's). ``metrics["journals"]`` says, per vehicle, how
        many records got an estimate from its journal (0: none read, named in the log)."""
        truth = Trajectory.load(self.out / "sim")
        journals = {}
        for vid in truth.agent_ids:
            path = self.out / "vehicles" / f"{vid}.csv"
            try:
                journals[vid] = read_journal(path, vid)
            except (OSError, JournalError) as exc:
                log.error("%s: journal not merged: %s", vid, exc)
        goals = np.array([self.goals[v] for v in truth.agent_ids], dtype=np.float64)
        merged = merge_journals(truth, journals).with_(goals_m=goals.reshape(truth.n_a, 2))
        changed = {v: list(self.goals[v]) for v, a in zip(truth.agent_ids, self.sc.agents, strict=True)
                   if tuple(self.goals[v]) != tuple(a.goal)}  # fmt: skip
        if changed:
            rescored = trajectory_metrics(self.sc, merged, float(metrics.get("wall_time_s", 0.0)))
            for k in ("final_goal_error_m", "reached", "time_to_goal_s"):
                metrics[k] = rescored[k]
            metrics["goals_changed_m"] = changed
        r_hat = merged.r_hat_m if merged.r_hat_m is not None else np.zeros((0, truth.n_a, 2))
        metrics["journals"] = {
            v: int(np.isfinite(r_hat[:, i, 0]).sum()) for i, v in enumerate(truth.agent_ids)
        }
        merged.save(self.out)
        return metrics

    def _summary(
        self, code: int, metrics: dict[str, Any], swarm: dict[str, Any], figures: list[Path]
    ) -> None:
        print(f"fts-swarm: {swarm['reason']}", flush=True)
        if metrics:
            print(
                f"  min separation {fmt(metrics.get('min_separation_m'), '.2f')} m "
                f"(d_m = {self.sc.law.d_m:g} m), final goal errors "
                f"{[round(e, 2) for e in metrics.get('final_goal_error_m', [])]} m, "
                f"reached {sum(bool(r) for r in metrics.get('reached', []))}/{len(self.sc.agents)}"
            )
        print(f"  wall time {swarm['wall_time_s']:.1f} s; metrics {self.out / 'metrics.json'}; "
              f"{len(figures)} figures in {self.out}; exit code {code}", flush=True)  # fmt: skip


def _tail(path: Path, n: int = 600) -> str:
    try:
        return path.read_text()[-n:].strip()
    except OSError:
        return ""


# ---------------------------------------------------------------------------------- CLI


def _parser() -> ToolParser:
    p = ToolParser(
        prog="fts-swarm", description="Fly a scenario live: fts-sim + fts-guidance fleet."
    )
    p.add_argument(
        "scenario", nargs="?", default=DEFAULT_SCENARIO, help=f"default {DEFAULT_SCENARIO}"
    )
    p.add_argument("--out", default="runs/swarm", help="output directory (default runs/swarm)")
    p.add_argument("--dialect", choices=("px4", "ardupilot"), default="px4")
    p.add_argument(
        "--plant", choices=("paper", "autopilot"), default=None, help="default: the scenario's"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="wall-clock limit [s] (default: the scenario's duration_s)",
    )
    p.add_argument(
        "--gcs-port",
        type=int,
        default=0,
        help="PX4: UDP port of the GCS link (default: a free one; QGroundControl listens on 14550)",
    )
    p.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    p.add_argument(
        "--secure",
        action="store_true",
        help="profile fleet-tls: keys made in OUT/keys, mTLS, the router enforces the ACL",
    )
    p.add_argument("--log-level", default="WARNING")
    return p  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        if not stop.is_set():
            log.warning("signal %d: stopping every process", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    try:
        sc, warnings = load_scenario(args.scenario)
    except ConfigError as exc:
        print(f"fts-swarm: scenario {args.scenario}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f"fts-swarm: scenario {args.scenario}: cannot read ({exc})", file=sys.stderr)
        return EXIT_BAD_INPUT
    for w in warnings:
        log.warning("scenario: %s", w)
    if args.timeout is None:
        args.timeout = sc.duration_s
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        print(f"fts-swarm: --timeout {args.timeout}: must be > 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not 0 <= args.gcs_port <= 65535:
        print(f"fts-swarm: --gcs-port {args.gcs_port}: must be 0..65535", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        return Swarm(sc, args, out, stop).run()
    except ToolError as exc:
        print(f"fts-swarm: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f"fts-swarm: {exc}", file=sys.stderr)
        return EXIT_CHILD


if __name__ == "__main__":
    sys.exit(main())
