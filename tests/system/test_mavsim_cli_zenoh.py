"""fts-sim as a real process (CLI lines, SIGINT -> records, exit codes) and obstacles over a real
Zenoh session (peer mode, multicast scouting off, explicit tcp/127.0.0.1 endpoints)."""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from guidance.service.bus import ZenohBus
from guidance.wire import KIND_OBSTACLE, NeighbourState, state_wildcard
from guidance.zenoh_session import ZenohConfig
from sim_bridge.metrics import REQUIRED_KEYS
from tests.helpers import wait_for
from tests.mavsim_helpers import client, command, free_udp_base, wait_msg

ROOT = Path(__file__).resolve().parents[2]


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_sim(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.mavsim.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def read_lines_until_ready(p: subprocess.Popen[str], timeout_s: float = 20.0) -> list[str]:
    lines: list[str] = []
    done = threading.Event()

    def reader() -> None:
        assert p.stdout is not None
        for line in p.stdout:
            lines.append(line.strip())
            if line.strip() == "ready":
                done.set()
                return

    threading.Thread(target=reader, daemon=True).start()
    if not done.wait(timeout_s):
        p.kill()
        raise TimeoutError(f"fts-sim not ready: {lines} {p.stderr.read() if p.stderr else ''}")
    return lines


def stop(p: subprocess.Popen[str], sig: int = signal.SIGINT) -> int:
    if p.poll() is None:
        p.send_signal(sig)
    try:
        return p.wait(10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        raise


def test_cli_lines_mavlink_and_sigint_writes_records(tmp_path: Path) -> None:
    base = free_udp_base(4)
    p = start_sim(
        [
            "--vehicles",
            "3",
            "--dialect",
            "px4",
            "--record",
            str(tmp_path),
            "--set",
            f"sim.px4_offboard_remote_base={base}",
            "--set",
            f"sim.px4_gcs_remote_port={base + 3}",
            "--set",
            "sim.px4_offboard_local_base=0",
            "--set",
            "sim.px4_gcs_local_base=0",
            "--set",
            "sim.ekf_delay_s=0.1",
        ]
    )
    try:
        lines = read_lines_until_ready(p)
        vehicles = [ln.split() for ln in lines if ln.startswith("vehicle ")]
        assert [v[1] for v in vehicles] == ["v0", "v1", "v2"]
        fields = dict(zip(vehicles[2][2::2], vehicles[2][3::2], strict=False))
        assert fields["sysid"] == "3" and fields["mavlink"] == f"udpin:127.0.0.1:{base + 2}"
        with client(fields["mavlink"]) as c:
            hb = wait_msg(c, "HEARTBEAT")
            assert hb.get_srcSystem() == 3
            assert command(c, 3, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == 0
    finally:
        rc = stop(p, signal.SIGTERM)
    assert rc == 0
    met = json.loads((tmp_path / "metrics.json").read_text())
    assert all(k in met for k in REQUIRED_KEYS) and met["n_class_a"] == 3
    assert (tmp_path / "trajectories.npz").exists()


def test_cli_exit_codes(tmp_path: Path) -> None:
    bad = start_sim(["--vehicles", "2", "--set", "sim.px4_offboard_loss_t=1"])
    assert bad.wait(20) == 2 and "unknown key" in (bad.stderr.read() if bad.stderr else "")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        p = start_sim(
            ["--vehicles", "1", "--dialect", "ardupilot", "--set", f"sim.ap_tcp_base={port}"]
        )
        assert p.wait(20) == 3
    sc = start_sim(["--scenario", str(tmp_path / "missing.yaml")])
    assert sc.wait(20) == 2


def test_obstacles_over_zenoh_and_scenario_file(tmp_path: Path) -> None:
    port = free_tcp_port()
    scen = tmp_path / "obs.yaml"
    scen.write_text(
        "schema_version: 1\nname: obs\nduration_s: 60\n"
        "agents:\n  - {id: a0, start: [0.0, 0.0], goal: [100.0, 0.0], altitude_m: 20.0}\n"
        "obstacles:\n  - {id: b0, motion: constant, start: [50.0, 10.0], velocity: [0.0, -2.0]}\n"
        "sensing: {model: none}\n"
    )
    base = free_udp_base(2)
    p = start_sim(
        [
            "--scenario",
            str(scen),
            "--record",
            str(tmp_path / "rec"),
            "--set",
            f"sim.px4_offboard_remote_base={base}",
            "--set",
            f"sim.px4_gcs_remote_port={base + 1}",
            "--set",
            "sim.px4_offboard_local_base=0",
            "--set",
            "sim.px4_gcs_local_base=0",
            "--set",
            "sim.zenoh=true",
            "--set",
            f"sim.zenoh_listen=[tcp/127.0.0.1:{port}]",
            "--set",
            "sim.fleet=t1",
        ]
    )
    got: list[NeighbourState] = []
    try:
        read_lines_until_ready(p)
        with ZenohBus(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",))) as bus:
            bus.subscribe(state_wildcard("t1"), lambda k, p: got.append(NeighbourState.decode(p)))
            wait_for(lambda: len(got) >= 30, 10.0, "30 obstacle states", every_s=0.05)
    finally:
        rc = stop(p)
    assert rc == 0
    assert len(got) >= 30
    first, last = got[0], got[-1]
    assert first.id == "b0" and first.kind == KIND_OBSTACLE and first.down_m == pytest.approx(-20.0)
    assert (
        last.north_m == pytest.approx(50.0)
        and last.vn_mps == 0.0
        and last.ve_mps == pytest.approx(-2.0)
    )
    assert last.east_m < first.east_m
    # published at the control rate (50 Hz): seq (the physics tick, 100 Hz) advances by the physics
    # ticks per control tick, 2 (simulated time: no wall-clock rate is asserted)
    steps = [b.seq - a.seq for a, b in itertools.pairwise(got)]
    assert all(d > 0 and d % 2 == 0 for d in steps), steps
    assert statistics.median(steps) == 2, steps
    met = json.loads((tmp_path / "rec" / "metrics.json").read_text())
    assert met["n_class_b"] == 1 and met["scenario"] == "obs"
