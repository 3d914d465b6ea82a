"""The one Zenoh layer (``guidance.zenoh_session``, ``guidance.service.bus``, ``guidance.wire``),
the goal rules the service and fts-goal share (``guidance.service.goals``) and the fts-bench
dispatcher above the packages it times. Real sessions on loopback, scouting off."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from guidance.ports import free_port, free_udp_base
from guidance.service.bus import ZenohBus
from guidance.service.config import Geofence, load_service_config
from guidance.service.goals import check_goal
from guidance.wire import (
    WireError,
    cmd_key,
    goal_key,
    goal_wildcard,
    state_key,
    state_wildcard,
    status_key,
    status_wildcard,
)
from guidance.zenoh_session import BusError, ZenohConfig, session_config
from tests.helpers import wait_for
from tools.common import FleetView, ToolError, fleet_status, open_bus
from tools.goal import check_goals

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "config" / "fleet-example.yaml"


def listening_sockets() -> set[tuple[str, str]]:
    """(table, local address) of every TCP socket of this process in LISTEN state and every UDP
    socket it holds, from /proc (addresses as the kernel prints them: hex IP:port)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = set()
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/self/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes and (f[3] == "0A" or table.startswith("udp")):  # 0A: LISTEN
                out.add((table, f[1]))
    return out


LOOPBACK_V4 = "0100007F"  # 127.0.0.1 as /proc/net/tcp prints it


# --- sessions ---------------------------------------------------------------------------------


def test_connect_only_session_listens_on_loopback_only() -> None:
    """Zenoh 1.x's default for a peer without listen endpoints is tcp/[::]:0 (every
    interface); the one opener listens on 127.0.0.1 only, and opens no other socket that
    waits for anyone (no UDP: multicast scouting off)."""
    hub_ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohBus(ZenohConfig(listen=(hub_ep,))) as hub:
        before = listening_sockets()
        with ZenohBus(ZenohConfig(connect=(hub_ep,)), link_wait_s=5.0) as tool:
            new = listening_sockets() - before
            assert new, "a peer needs a listener (loopback) so that others can link to it"
            for table, addr in new:
                assert table == "tcp" and addr.split(":")[0] == LOOPBACK_V4, (table, addr)
            # and the link works both ways through it
            got = threading.Event()
            tool.serve("t/q", lambda k, p: b"pong:" + p)
            hub.subscribe("t/s", lambda k, p: got.set())

            def linked() -> bool:
                tool.publish("t/s", b"1")
                return got.wait(0.1)

            wait_for(linked, 10.0, "a sample from the tool at the hub", every_s=0.0)
            assert hub.query("t/q", b"ping", 2.0) == [b"pong:ping"]


def test_explicit_listen_endpoint_is_the_only_listener() -> None:
    port = free_port()
    before = listening_sockets()
    with ZenohBus(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",))):
        new = listening_sockets() - before
    assert new == {("tcp", f"{LOOPBACK_V4}:{port:04X}")}


def test_session_config_explicit_and_scouting_off() -> None:
    conf = session_config(ZenohConfig(connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"
    router = session_config(ZenohConfig(listen=("tcp/127.0.0.1:7447",)), mode="router")
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(router.get_json("mode")) == "router"


def test_bad_endpoint_is_a_bus_error_naming_it() -> None:
    with pytest.raises(BusError, match="nonsense"):
        ZenohBus(ZenohConfig(connect=("nonsense",)))
    with pytest.raises(ToolError, match="nonsense"):
        open_bus(ZenohConfig(connect=("nonsense",)))
    with pytest.raises(ToolError, match="no Zenoh endpoint"):
        open_bus(ZenohConfig())


def test_fts_sim_bad_zenoh_endpoint_exit_5() -> None:
    base = free_udp_base(2)
    r = subprocess.run(
        [sys.executable, "-m", "sim_bridge.mavsim.cli", "--vehicles", "1",
         "--set", "sim.zenoh=true", "--set", "sim.zenoh_listen=[nonsense]",
         "--set", f"sim.px4_offboard_remote_base={base}", "--set", f"sim.px4_gcs_remote_port={base + 1}",
         "--set", "sim.px4_offboard_local_base=0", "--set", "sim.px4_gcs_local_base=0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 5, r.stderr
    assert "nonsense" in r.stderr and "Traceback" not in r.stderr


def test_tools_read_statuses_through_the_bus() -> None:
    """fleet_status over a real bus: one reply per status queryable, by the id it reports;
    a reply without an id or not JSON is ignored, not a crash."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ZenohBus(ZenohConfig(listen=(ep,))) as svc:
        svc.serve(status_key("f", "a"), lambda k, p: json.dumps({"id": "a", "x": 1}).encode())
        svc.serve(status_key("f", "b"), lambda k, p: json.dumps({"id": "b", "x": 2}).encode())
        svc.serve(status_key("f", "c"), lambda k, p: b'{"no": "id"}')
        svc.serve(status_key("f", "d"), lambda k, p: b"not json")
        with open_bus(ZenohConfig(connect=(ep,))) as tool:
            st = wait_for(
                lambda: s if len(s := fleet_status(tool, "f", 1.0)) >= 2 else None,
                10.0,
                "the two well-formed statuses",
                every_s=0.0,
            )
    assert {k: v["x"] for k, v in st.items()} == {"a": 1, "b": 2}


# --- keys -------------------------------------------------------------------------------------


def test_every_key_from_wire() -> None:
    assert state_key("f", "a") == "fts/f/state/a" and state_wildcard("f") == "fts/f/state/*"
    assert goal_key("f", "a") == "fts/f/goal/a" and goal_wildcard("f") == "fts/f/goal/*"
    assert status_key("f", "a") == "fts/f/status/a" and status_wildcard("f") == "fts/f/status/*"
    assert cmd_key("f", "a") == "fts/f/cmd/a"
    for fn in (cmd_key, goal_key, status_key, state_key):
        with pytest.raises(WireError, match="id"):
            fn("f", "a/b")
    with pytest.raises(WireError, match="fleet"):
        goal_wildcard("f*")


def test_no_key_expression_built_outside_wire() -> None:
    """No module but guidance/wire.py writes an ``fts/...`` key by hand."""
    offenders = []
    for pkg in ("guidance", "sim_bridge", "tools"):
        for path in (ROOT / pkg).rglob("*.py"):
            if path == ROOT / "guidance" / "wire.py":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.JoinedStr | ast.Constant):
                    text = ast.unparse(node) if isinstance(node, ast.JoinedStr) else node.value
                    if isinstance(text, str) and "fts/{" in text:
                        offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not offenders, offenders


# --- goal rules -------------------------------------------------------------------------------

FENCE = Geofence(-100.0, 100.0, -100.0, 100.0)


def test_goal_rules() -> None:
    nan = check_goal((float("nan"), 0.0), {}, FENCE, 10.0)
    assert nan.broken == "finite" and not nan.accepted(False) and "not finite" in nan.reason(False)
    out = check_goal((150.0, 0.0), {}, FENCE, 10.0)
    assert out.broken == "geofence" and not out.accepted(False)
    assert "outside the geofence north [-100, 100] east [-100, 100]" in out.reason(False)
    near = check_goal((0.0, 0.0), {"b": (15.0, 0.0), "c": (50.0, 0.0)}, FENCE, 10.0)
    assert near.broken is None and len(near.problems) == 1 and "b's goal" in near.problems[0]
    assert near.accepted(False) and near.reason(False).startswith("warning: goal is 15.0 m")
    assert not near.accepted(True) and "Assumption 3" in near.reason(True)
    ok = check_goal((0.0, 0.0), {"c": (50.0, 0.0)}, FENCE, 10.0)
    assert ok.accepted(True) and ok.reason(True) == "ok"


def test_fts_goal_and_the_service_apply_the_same_rules() -> None:
    cfg, _ = load_service_config(EXAMPLE)
    fleet = FleetView(cfg, ())
    R_c = cfg.law.R_c
    current = {v.id: v.goal_m for v in cfg.vehicles}
    # v0 lands R_c from v1's current goal (v1 is not re-goaled), v3 outside the geofence
    goals = {"v0": (0.0, 250.0 - R_c), "v3": (700.0, 0.0), "v2": (-250.0, 10.0)}
    verdicts = check_goals(fleet, goals, current)
    v0 = verdicts["v0"]
    assert v0.accepted(False) and not v0.accepted(True)
    assert v0.problems == (
        f"goal is {R_c:.1f} m from v1's goal, Assumption 3 wants >= 2 R_c = {2 * R_c:g} m",
    )
    assert verdicts["v3"].broken == "geofence" and not verdicts["v3"].accepted(False)
    assert verdicts["v2"].accepted(True) and verdicts["v2"].reason(True) == "ok"
    with pytest.raises(ToolError, match="v2: goal \\(nan"):
        check_goals(fleet, {"v2": (float("nan"), 0.0)}, current)


# --- layers -----------------------------------------------------------------------------------


def test_bench_dispatches_from_tools() -> None:
    """The dispatcher lives above what it times (the layers: tests/test_architecture.py)."""
    from tools.bench import SUITES, main

    assert set(SUITES) == {"core", "tick", "scenario", "sim", "loop", "service-start"}
    with pytest.raises(SystemExit) as exc:
        main(["no-such-suite"])
    assert exc.value.code == 2


def test_bench_core_quick_prints_json() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "tools.bench", "core", "--quick", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["vehicle_step_us"]) == {"0", "10", "50", "200"}
    assert all(v > 0 for v in out["batch_agent_steps_per_s"].values())
