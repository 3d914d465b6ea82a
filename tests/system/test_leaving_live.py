"""Leaving the fleet cleanly (issue 13.7), with real processes: fts-sim, two fts-guidance
processes crossing, Zenoh between them. Mid-crossing, one service is stopped with Ctrl-C: it
hands its vehicle to the hold mode, waits for it to stop and says so on the bus (held states).
The other keeps avoiding it as a stationary body and never brakes for it (its record has no
service brake, its ground-truth speed never drops to a hover before its goal), keeps the true
separation >= d_m and arrives. Before this, the silent body was "lost and possibly within R_c"
and the other braked until forget_s (60 s)."""

from __future__ import annotations

import json
import math
import signal
from collections.abc import Callable
from typing import Any

import numpy as np

from guidance.service.controller import FLAG_SERVICE_BRAKE
from guidance.service.records import load
from tests.helpers import wait_for
from tests.system.fleet import CROSSING, CROSSING_LAW, LiveFleet, start_crossing_pair, status_of

FLEET = "leave"
AGENTS = CROSSING
LAW = CROSSING_LAW


def _status(bus: Any, vid: str) -> dict[str, Any]:
    return status_of(bus, FLEET, vid)


def test_ctrl_c_mid_crossing_the_other_neither_brakes_nor_loses_separation(
    live_fleet: Callable[[str], LiveFleet],
) -> None:
    live = live_fleet("leave")
    bus = start_crossing_pair(live, FLEET)
    try:
        wait_for(lambda: all(_status(bus, v).get("active") for v in ("v0", "v1")), 90.0,
                 "both engaged")  # fmt: skip

        def v1_before_the_crossing() -> bool:
            p = (_status(bus, "v1").get("position") or {}).get("east_m")
            return p is not None and p > -14.0

        wait_for(v1_before_the_crossing, 60.0, "v1 14 m before v0's lane", every_s=0.05)
        p1 = live.guidance("v1")
        p1.send_signal(signal.SIGINT)  # Ctrl-C
        assert p1.wait(40.0) == 0
        text = live.log("v1").read_text()
        assert "left the fleet held at" in text, text[-2000:]
        flags_seen: set[str] = set()

        def v0_arrived() -> bool:
            st = _status(bus, "v0")
            flags_seen.update(st.get("flags") or ())
            v = st.get("velocity_estimate_mps") or {"north": 9.0, "east": 9.0}
            d = st.get("distance_to_goal_m")
            return d is not None and d < 0.5 and math.hypot(v["north"], v["east"]) < 0.3

        # well before forget_s: a brake until the silent body is forgotten would take 60 s
        wait_for(v0_arrived, 45.0, "v0 at its goal", every_s=0.1)
        st0 = _status(bus, "v0")
        assert "neighbour_lost" not in flags_seen, flags_seen
        assert st0["counters"].get("neighbours.held", 0) >= 1, st0["counters"]
        assert "v1" in st0["link_age_s"]["neighbours"]  # still known, however silent
    finally:
        bus.close()
    rcs = live.stop()
    assert rcs == {"v0": 0, "v1": 0}, rcs
    # ground truth: separation, the other's goal, and no brake for the one that left
    metrics = json.loads((live.tmp / "sim" / "metrics.json").read_text())
    assert metrics["min_separation_m"] >= LAW["d_m"], metrics
    tr = np.load(live.tmp / "sim" / "trajectories.npz")
    pos = tr["pos_a_m"]
    assert np.hypot(*(pos[-1, 0] - np.array(AGENTS[0][2]))) < 1.0, pos[-1, 0]
    rec = load(live.record_path("v0", 0))
    active = rec["active"] > 0.5
    assert not ((rec["flags"].astype(np.int64) & FLAG_SERVICE_BRAKE) != 0)[active].any()
    # v0's true speed from engaged to 5 m before its goal never drops to a hover (a brake)
    d_goal = np.hypot(pos[:, 0, 0] - AGENTS[0][2][0], pos[:, 0, 1] - AGENTS[0][2][1])
    speed = np.hypot(tr["vel_a_mps"][:, 0, 0], tr["vel_a_mps"][:, 0, 1])
    first = int(np.argmax(speed > 1.0))
    window = slice(first, int(np.argmax(d_goal < 5.0)))
    assert window.stop > first + 10 and speed[window].min() > 0.5, speed[window].min()
