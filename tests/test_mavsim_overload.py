"""fts-sim behind real time (a starved machine) still serves its sockets: without that, every
vehicle stops hearing its offboard link at once and fires the offboard-loss failsafe (seen in
`make demo` on a loaded machine: all six vehicles switched to RTL at the same instant)."""

from __future__ import annotations

import socket
import threading

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.mavsim.link import UdpLink
from sim_bridge.mavsim.server import SimServer, builtin_world
from tests.mavsim_helpers import sim_config


def test_sim_behind_real_time_still_reads_its_links() -> None:
    now = [0.0]

    def slow_clock() -> float:  # every reading 50 ms later: each physics step (10 ms) overruns
        now[0] += 0.05
        return now[0]

    server = SimServer(builtin_world(1, calm=True), sim_config("px4", 1), clock=slow_clock)
    server.open()
    try:
        link = next(lk for lk in server.vehicles[0].links if isinstance(lk, UdpLink))
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(hb, ("127.0.0.1", link.local[1]))
        server.run(threading.Event(), duration_s=0.5)  # 50 steps, never on time
        assert server.stats["overruns"] > 0  # it was behind all along
        assert link.stats["in_msgs"] >= 1, dict(link.stats)
    finally:
        server.close()
