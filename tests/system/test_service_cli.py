"""fts-guidance as a real process: exit codes for bad input, and a full run over real UDP and Zenoh
(goals and status queried over Zenoh, malformed payloads counted, SIGTERM -> hold, exit 0)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from guidance.exitcodes import ExitCode
from guidance.ports import free_port
from guidance.service.bus import ZenohBus
from guidance.testing.fakeap import MiniAutopilot
from guidance.wire import goal_key, state_key, status_key
from guidance.zenoh_session import ZenohConfig
from tests.helpers import wait_for

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "config" / "fleet-example.yaml"
SMALL = [
    "law.w_av=[0, 0]", "law.delta_w=0.3", "law.d_m=1.0", "law.eps_s=0.5", "law.delta_e=0.5",
    "law.d_s=3.0", "law.R_c=10.0", "law.d_r=3.5", "law.k_1=3.0", "neighbours.max_speed_mps=5",
    "neighbours.latency_s=0.02", "sensing.model=none", "sensing.pos_bound_m=0",
    "sensing.vel_bound_mps=0", "fleet.geofence.north_max_m=100", "fleet.geofence.north_min_m=-100",
    "fleet.geofence.east_max_m=100", "fleet.geofence.east_min_m=-100",
    "vehicles=[{id: a, altitude_m: 20, goal_m: [8, 0]}, {id: b, altitude_m: 25, goal_m: [-40, 0]}]",
]  # fmt: skip


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "guidance.service.cli", *args]


def run_cli(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        cli(*args), capture_output=True, text=True, timeout=timeout_s, cwd=ROOT, check=False
    )


def test_help() -> None:
    r = run_cli("--help")
    assert r.returncode == 0 and "--mavlink" in r.stdout and "Exit codes" in r.stdout


def test_malformed_yaml_exit_2_with_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema_version: 1\nfleet:\n  name: [unclosed\n")
    r = run_cli("--config", str(bad), "--vehicle", "v0", "--mavlink", "udpin:127.0.0.1:9")
    assert (
        r.returncode == ExitCode.BAD_INPUT == 2
        and f"{bad}:" in r.stderr
        and "not valid YAML" in r.stderr
    )


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["--vehicle", "nope"], "--vehicle = 'nope'"),
        (["--vehicle", "v0", "--set", "law.mu=-1"], "law.mu"),
        (["--vehicle", "v0", "--set", "neighbours.stale_sec=1"], "unknown key"),
        (["--vehicle", "v0", "--set", "oops"], "must be key=value"),
    ],
)
def test_config_errors_exit_2(args: list[str], text: str) -> None:
    r = run_cli("--config", str(EXAMPLE), "--mavlink", "udpin:127.0.0.1:9", "--no-zenoh", *args)
    assert r.returncode == ExitCode.BAD_INPUT and text in r.stderr, r.stderr


def test_unreachable_autopilot_exit_3() -> None:
    url = f"tcp:127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    r = run_cli("--config", str(EXAMPLE), "--vehicle", "v0", "--mavlink", url, "--no-zenoh",
                "--set", "records.dir=''", timeout_s=30.0)  # fmt: skip
    assert r.returncode == ExitCode.UNREACHABLE == 3 and url in r.stderr


def test_silent_autopilot_exit_3_after_timeout() -> None:
    url = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    r = run_cli("--config", str(EXAMPLE), "--vehicle", "v0", "--mavlink", url, "--no-zenoh",
                "--set", "timeouts.heartbeat_s=1", "--set", "records.dir=''")  # fmt: skip
    assert r.returncode == ExitCode.UNREACHABLE and "no autopilot heartbeat within 1 s" in r.stderr


def test_no_position_samples_is_setup_failed_exit_7() -> None:
    """The autopilot answers (heartbeat, origin) but never sends LOCAL_POSITION_NED."""
    port = free_port(socket.SOCK_DGRAM)
    with MiniAutopilot(f"udpout:127.0.0.1:{port}") as ap:
        ap.send_positions = False
        ap.start()
        r = run_cli("--config", str(EXAMPLE), "--vehicle", "v0", "--mavlink",
                    f"udpin:127.0.0.1:{port}", "--no-zenoh", "--set", "records.dir=''",
                    "--set", "timeouts.first_sample_s=1")  # fmt: skip
    assert r.returncode == ExitCode.SETUP_FAILED == 7, r.stderr
    assert "setup failed" in r.stderr and "no LOCAL_POSITION_NED within 1 s" in r.stderr
    assert "Traceback" not in r.stderr


def test_unexpected_error_is_internal_exit_70(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """A bug (here: one injected into Service.run) is logged with its traceback and exits 70,
    not Python's 1 (which means 'not done' in the shared table)."""
    from guidance.service import cli as service_cli

    def bug(self: object) -> int:
        raise RuntimeError("injected bug")

    monkeypatch.setattr(service_cli.Service, "run", bug)
    switch = sys.getswitchinterval()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rc = service_cli.main(["--config", str(EXAMPLE), "--vehicle", "v0", "--mavlink",
                               "udpin:127.0.0.1:9", "--no-zenoh", "--set", "records.dir=''"])  # fmt: skip
    finally:
        sys.setswitchinterval(switch)
        for s, h in handlers.items():
            signal.signal(s, h)
    assert rc == ExitCode.INTERNAL == 70
    assert "internal error" in caplog.text and "injected bug" in caplog.text


def test_malformed_zenoh_endpoint_is_a_config_error_exit_2() -> None:
    r = run_cli("--config", str(EXAMPLE), "--vehicle", "v0", "--mavlink", "udpin:127.0.0.1:9",
                "--zenoh", "nonsense", "--set", "records.dir=''")  # fmt: skip
    assert r.returncode == ExitCode.BAD_INPUT == 2 and "--zenoh = 'nonsense'" in r.stderr


@pytest.fixture
def zsession() -> Iterator[tuple[ZenohBus, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with ZenohBus(ZenohConfig(listen=(endpoint,))) as bus:
        yield bus, endpoint


def zquery(bus: ZenohBus, key: str, req: object, timeout_s: float = 2.0) -> dict[str, object]:
    for reply in bus.query(key, json.dumps(req).encode(), timeout_s):
        return json.loads(reply)  # type: ignore[no-any-return]
    return {}


def test_full_run_goals_status_bad_payloads_and_sigterm(
    zsession: tuple[ZenohBus, str], tmp_path: Path
) -> None:
    s, endpoint = zsession
    port = free_port(socket.SOCK_DGRAM)
    ap = MiniAutopilot(f"udpout:127.0.0.1:{port}").start()
    record = tmp_path / "a.csv"
    args = ["--config", str(EXAMPLE), "--vehicle", "a", "--mavlink", f"udpin:127.0.0.1:{port}",
            "--zenoh", endpoint, "--record", str(record)]  # fmt: skip
    for x in SMALL:
        args += ["--set", x]
    proc = subprocess.Popen(cli(*args), cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: zquery(s, status_key("demo", "a"), {}, 0.5).get("active") is True,
                 30.0, "engaged")  # fmt: skip
        for bad, reason in (
            ({"north_m": float("nan"), "east_m": 0.0}, "not finite"),
            ({"north_m": 500.0, "east_m": 0.0}, "outside the geofence"),
            ({"east_m": 0.0}, "bad request"),
        ):
            ack = zquery(s, goal_key("demo", "a"), bad)
            assert ack["accepted"] is False and reason in str(ack["reason"])
        for junk in (b"", b"\x01\x00", b"\x07" * 40):
            s.publish(state_key("demo", "junk"), junk)
        ack = zquery(s, goal_key("demo", "a"), {"north_m": -3.0, "east_m": 2.0})
        assert ack["accepted"] is True
        wait_for(
            lambda: float(zquery(s, status_key("demo", "a"), {}, 0.5)["distance_to_goal_m"]) < 0.5,  # type: ignore[arg-type]
            20.0,
            "goal",
        )
        assert abs(ap.pos[0] + 3.0) < 0.7 and abs(ap.pos[1] - 2.0) < 0.7
        st = zquery(s, status_key("demo", "a"), {})
        assert st["autopilot"] == "px4" and st["mode"] == "OFFBOARD" and st["armed"] is True
        assert st["counters"]["neighbours.rejected"] == 3  # type: ignore[index]
        assert st["counters"]["goal_refused"] == 3  # type: ignore[index]
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(20.0)
        assert rc == 0
        assert ap.mode == (4 << 16) | (3 << 24)  # AUTO.LOITER
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        ap.close()
    assert record.exists() and record.read_text().count("\n") > 50
    assert proc.stderr is not None
    err = proc.stderr.read()
    assert "Traceback" not in err and "vehicle handed to AUTO.LOITER" in err


def port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
        return False


def test_sigint_while_waiting_for_heartbeat_exits_promptly() -> None:
    port = free_port(socket.SOCK_DGRAM)
    url = f"udpin:127.0.0.1:{port}"
    proc = subprocess.Popen(
        cli(
            "--config",
            str(EXAMPLE),
            "--vehicle",
            "v0",
            "--mavlink",
            url,
            "--no-zenoh",
            "--set",
            "records.dir=''",
            "--set",
            "timeouts.heartbeat_s=120",
        ),
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ},
    )
    try:
        wait_for(lambda: port_taken(port), 30.0, "the link to be open")
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(20.0)  # heartbeat_s is 120 s: returning at all means the wait was cut
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
    assert rc == 0
