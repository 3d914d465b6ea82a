"""fts-swarm --secure (profile fleet-tls) end to end, under a rogue holding a stolen vehicle key:
keys made in the run directory, the router enforcing the generated access control list, fts-sim,
the services and the tools (fts-fleet as the ground station) authenticated by mTLS."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from guidance.service.bus import ZenohBus
from guidance.wire import KIND_VEHICLE, NeighbourState, cmd_key, goal_key, state_key
from guidance.zenoh_session import BusError, ZenohConfig
from tests.helpers import wait_for
from tests.system.fleet import SwarmRun
from tests.system.test_tools_live import AGENTS, fleet_json, scenario


def test_secure_swarm_flies_through_a_rogue_with_a_stolen_vehicle_key(
    swarm: Callable[..., SwarmRun], tmp_path: Path
) -> None:
    run = swarm(scenario(tmp_path), "--secure", "--no-gif", "--timeout", "120")
    info = run.info()
    router = info["zenoh"][0]
    keys = run.out / "keys"
    assert router.startswith("tls/")
    assert "profile: fleet-tls" in (run.out / "fleet.yaml").read_text()
    # the ground-station tools reach both services over mTLS
    wait_for(lambda: len(fleet_json(run.out)) == 2, 60.0, "both vehicles' status via fts-fleet")

    # no certificate (a plain tcp client of a tls/ router is refused by the profile; a session
    # with the fleet CA but no certificate of its own gets no link)
    with pytest.raises(BusError):
        ZenohBus(ZenohConfig((router,), profile="fleet-tls", keys_dir=str(tmp_path), identity="x"))

    # a rogue with v1's certificate: v0's state parked on v1's goal, fresh ids on v0's goal,
    # hold / engage / brake / re-target commands to v0, hold to every vehicle
    rogue = ZenohBus(
        ZenohConfig((router,), profile="fleet-tls", keys_dir=str(keys), identity="v1"),
        link_wait_s=5.0,
    )
    fleet = info["fleet"]
    g0, g1 = AGENTS[0]["goal"], AGENTS[1]["goal"]
    stop = threading.Event()
    replies: list[bytes] = []
    sent = [0]

    def attack() -> None:
        seq = 0
        while not stop.is_set():
            seq += 1
            forged = NeighbourState("v0", KIND_VEHICLE, seq, 0.0, g1[0], g1[1], -6.0, 0.0, 0.0)
            rogue.publish(state_key(fleet, "v0"), forged.encode())
            for j in range(5):
                fresh = NeighbourState(
                    f"x{seq}-{j}", KIND_VEHICLE, 1, 0.0, g0[0], g0[1], -5.0, 0, 0
                )
                rogue.publish(state_key(fleet, fresh.id), fresh.encode())
            for cmd in (b'{"cmd": "hold"}', b'{"cmd": "engage"}', b'{"cmd": "brake"}'):
                replies.extend(rogue.query(cmd_key(fleet, "v0"), cmd, 0.2))
            replies.extend(rogue.query(f"fts/{fleet}/cmd/*", b'{"cmd": "hold"}', 0.2))
            body = json.dumps({"north_m": g1[0], "east_m": g1[1]}).encode()
            replies.extend(rogue.query(goal_key(fleet, "v0"), body, 0.2))
            sent[0] += 1
            stop.wait(0.05)

    t = threading.Thread(target=attack, daemon=True)
    t.start()
    try:
        rc = run.wait(150.0)
    finally:
        stop.set()
        t.join(5.0)
        rogue.close()
    assert rc == 0, run.text()[-3000:]
    assert sent[0] > 10 and replies == []  # attacked throughout; no command got an answer
    metrics: dict[str, Any] = json.loads((run.out / "metrics.json").read_text())
    assert metrics["min_separation_ok"] is True
    assert metrics["min_separation_m"] >= metrics["d_m"]
    assert all(metrics["reached"]), metrics["reached"]
