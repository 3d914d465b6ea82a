"""Benchmark (suite ``sim`` of fts-bench): 48 PX4-dialect vehicles in one fts-sim process, each
streaming LOCAL_POSITION_NED at 50 Hz over real UDP to a sink process, in real time.

``sim48_cpu_share``: CPU time (user + system, this process, ``os.times``) over a fixed window of
wall time, divided by the window: the fraction of one core the simulator takes. The sink runs
in a child process (its CPU is not counted) and checks the delivered rate.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from guidance.ports import free_udp_base

from .config import SimConfig
from .server import SimServer, builtin_world

N_VEHICLES = 48
LPN_HZ = 50.0

_SINK = r"""
import select, socket, sys, time
base, n, window = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
msg_id, v2_marker, iflag_signed = int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
socks = []
for k in range(n):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind(("127.0.0.1", base + k)); s.setblocking(False); socks.append(s)
print("bound", flush=True)
count = 0
t0 = None
end = None
while True:
    r, _, _ = select.select(socks, [], [], 0.5)
    now = time.monotonic()
    for s in r:
        while True:
            try:
                d = s.recv(2048)
            except BlockingIOError:
                break
            if s is socks[-1]:
                continue  # the GCS port: received, not counted
            # Several MAVLink 2 frames per datagram (as PX4 sends them): walk the frames.
            # Frame: 0xFD, len, incompat, compat, seq, sys, comp, msgid (3 bytes), payload, crc.
            i = 0
            while i + 12 <= len(d) and d[i] == v2_marker:
                if d[i + 7] | d[i + 8] << 8 | d[i + 9] << 16 == msg_id:
                    if t0 is None:
                        t0, end = now, now + window
                    if now < end:
                        count += 1
                i += 12 + d[i + 1] + (13 if d[i + 2] & iflag_signed else 0)
    if end is not None and now >= end:
        break
print(count / window / (n - 1), flush=True)
"""


def run(quick: bool = False) -> dict[str, Any]:
    """Returns {"sim48_cpu_share": fraction of one core, "sim48_lpn_rate_hz": delivered rate}."""
    window_s = 3.0 if quick else 10.0
    base = free_udp_base(N_VEHICLES + 1)
    cfg = SimConfig(
        dialect="px4",
        px4_offboard_remote_base=base,
        px4_gcs_remote_port=base + N_VEHICLES,
        px4_offboard_local_base=0,
        px4_gcs_local_base=0,
        streams=(f"LOCAL_POSITION_NED={LPN_HZ:g}",),
        ekf_delay_s=0.0,
    )
    sink = subprocess.Popen(
        # N offboard ports + the one GCS port (as a QGC on 14550 would).
        # the sink parses frames without pymavlink: these three numbers are all it needs
        [
            sys.executable,
            "-c",
            _SINK,
            str(base),
            str(N_VEHICLES + 1),
            str(window_s),
            str(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
            str(mavlink.PROTOCOL_MARKER_V2),
            str(mavlink.MAVLINK_IFLAG_SIGNED),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert sink.stdout is not None
        if sink.stdout.readline().strip() != "bound":
            raise RuntimeError("benchmark sink did not start")
        server = SimServer(builtin_world(N_VEHICLES), cfg)
        server.open()
        stop = threading.Event()
        th = threading.Thread(target=server.run, args=(stop,), daemon=True)
        try:
            th.start()
            time.sleep(1.0)  # warm-up (benchmarks are not tests)
            c0, w0 = os.times(), time.perf_counter()
            time.sleep(window_s)
            c1, w1 = os.times(), time.perf_counter()
        finally:
            stop.set()
            th.join(5.0)
            server.close()
        cpu = (c1.user - c0.user) + (c1.system - c0.system)
        rate = float(sink.communicate(timeout=window_s + 10.0)[0].strip() or "nan")
        return {
            "sim48_cpu_share": cpu / (w1 - w0),
            "sim48_lpn_rate_hz": rate,
            "sim48_overruns": int(server.stats["overruns"]),
        }
    finally:
        if sink.poll() is None:
            sink.kill()
            sink.wait()


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv))
