"""Runtime goals survive a restart (issue 13.6b), with real processes: fts-sim, fts-guidance
with a state directory, a goal set at run time over Zenoh, the service killed (SIGKILL: no
shutdown of its own) mid-flight and started again. The restarted service resumes the goal it
had accepted (status ``goal_source: resumed``, flag ``goal_resumed``) and the vehicle arrives
there by the simulator's ground truth, not at the config's goal."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
import yaml

from guidance.service.bus import ZenohBus
from guidance.wire import goal_key, status_key
from guidance.zenoh_session import ZenohConfig
from tests.helpers import wait_for
from tests.system.fleet import LiveFleet

FLEET = "restart"
CONFIG_GOAL = (40.0, 0.0)
NEW_GOAL = (10.0, 30.0)
LAW = {
    "d_m": 1.0, "eps_s": 0.5, "delta_e": 0.5, "d_s": 3.0, "R_c": 10.0, "d_r": 3.5,
    "k_1": 4.0, "Delta_e": 0.3, "speed_max": 6.0, "velocity_max": 8.0, "accel_max": 6.0,
    "w_av": [0.0, 0.0], "delta_w": 0.3,
}  # fmt: skip


def test_a_goal_set_at_run_time_survives_kill_9_and_restart(
    live_fleet: Callable[[str], LiveFleet],
) -> None:
    live = live_fleet("restart")
    agents = [{"id": "v0", "start": [0.0, 0.0], "goal": list(CONFIG_GOAL), "altitude_m": 5.0}]
    scen = live.tmp / "scenario.yaml"
    scen.write_text(yaml.safe_dump({
        "schema_version": 1, "name": "restart", "duration_s": 3600.0, "agents": agents,
        "wind": {"kind": "constant"}, "sensing": {"model": "none"}, "law": LAW,
    }))  # fmt: skip
    live.start_sim(scen, "px4", 1, zenoh_fleet=FLEET,
                   args=("--plant", "autopilot", "--record", str(live.tmp / "sim")))  # fmt: skip
    state = live.tmp / "state"
    live.write_config({
        "schema_version": 1,
        "fleet": {"name": FLEET, "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594,
                                            "alt_m": 488.0}},
        "vehicles": [{"id": "v0", "altitude_m": 5.0, "goal_m": list(CONFIG_GOAL)}],
        "records": {"dir": ""}, "state": {"dir": str(state)}, "law": LAW,
    })  # fmt: skip
    live.spawn("v0", "--arm-takeoff")
    assert live.sim_endpoint is not None
    bus = ZenohBus(ZenohConfig(connect=(live.sim_endpoint,)))

    def status() -> dict[str, Any]:
        for reply in bus.query(status_key(FLEET, "v0"), b"", 1.0):
            return json.loads(reply)  # type: ignore[no-any-return]
        return {}

    try:
        wait_for(lambda: status().get("active"), 90.0, "engaged")
        req = json.dumps({"north_m": NEW_GOAL[0], "east_m": NEW_GOAL[1]}).encode()
        ack = json.loads(bus.query(goal_key(FLEET, "v0"), req, 2.0)[0])
        assert ack["accepted"] is True, ack
        assert (state / f"{FLEET}.v0.goal.json").is_file()  # on disk before the reply
        wait_for(lambda: (status().get("distance_to_goal_m") or 0.0) < 25.0, 30.0, "on its way")
        p = live.guidance("v0")
        p.kill()  # SIGKILL: nothing of the service's own shutdown runs
        p.wait(5.0)
        live.spawn("v0")  # the vehicle is airborne, in PX4's offboard-loss Hold
        st = wait_for(lambda: (s := status()).get("active") and s, 60.0, "re-engaged")
        assert st["goal_source"] == "resumed" and "goal_resumed" in st["flags"], st
        assert st["goal"] == {"north_m": NEW_GOAL[0], "east_m": NEW_GOAL[1]}, st["goal"]

        def arrived() -> bool:
            s = status()
            v = s.get("velocity_estimate_mps") or {"north": 9.0, "east": 9.0}
            d = s.get("distance_to_goal_m")
            return d is not None and d < 0.5 and float(np.hypot(v["north"], v["east"])) < 0.3

        wait_for(arrived, 60.0, "v0 at the resumed goal", every_s=0.1)
    finally:
        bus.close()
    rcs = live.stop()
    assert rcs == {"v0": 0}, rcs
    tr = np.load(live.tmp / "sim" / "trajectories.npz")
    end = tr["pos_a_m"][-1, 0]
    assert np.hypot(*(end - np.array(NEW_GOAL))) < 1.0, end
    assert "resumed goal (10, 30)" in live.log("v0").read_text()
