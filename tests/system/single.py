"""One fts-guidance process (no Zenoh) against an in-process fts-sim: the containment tests' rig."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def fleet_yaml(tmp_path: Path, goal: tuple[float, float], gate: bool = True) -> Path:
    cfg = yaml.safe_load((ROOT / "config" / "fleet-example.yaml").read_text())
    cfg["vehicles"] = [{"id": "v0", "altitude_m": 6.0, "goal_m": list(goal)}]
    cfg["records"] = {"dir": ""}
    cfg["position_gate"] = {"enabled": gate}
    cfg["fleet"]["geofence"] = {
        "north_min_m": -5000, "north_max_m": 5000, "east_min_m": -5000, "east_max_m": 5000,
    }  # fmt: skip
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def stop_service(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=15)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[0]


def service(cfg: Path, url: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "guidance.service.cli", "--config", str(cfg), "--vehicle", "v0",
         "--mavlink", url, "--no-zenoh", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip


def final_counters(out: str) -> dict[str, int]:
    m = re.search(r"stopped; counters (\{.*\})", out)
    assert m is not None, out
    parsed: dict[str, int] = eval(m.group(1), {"__builtins__": {}})  # a dict of str -> int
    return parsed


def run_service(cfg: Path, url: str, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "guidance.service.cli", "--config", str(cfg), "--vehicle", "v0",
         "--mavlink", url, "--no-zenoh", *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
