"""Suite ``loop`` of fts-bench: sample-to-setpoint latency and CPU share of one fts-guidance process.

A real ``fts-guidance`` process (``python -m guidance.service.cli``) flies against an in-bench
MAVLink peer (``guidance.testing.fakeap.MiniAutopilot``, UDP loopback) and a Zenoh session that publishes K
neighbour states (inside R_c) at the control rate. The bench sends LOCAL_POSITION_NED at 50 Hz
and times each one until its SET_POSITION_TARGET_LOCAL_NED arrives back: the whole path (socket,
pymavlink parse, observer, neighbour snapshot, law, mapping, pack, socket), both directions
through the kernel. Each sample is tagged by its altitude (the setpoint's v_down = gain x
altitude error is unique per sample), so re-sends of the streamer are never mistaken for it.

``loop_latency_us_fleet_tls`` (K = 50, same run, interleaved): the same path with the ``fleet-tls`` profile
(docs/security.md): the service, the neighbour publisher (identity ``sim``) and the bench's
queries (``gcs``) are mTLS clients of an in-bench router enforcing the generated access control
list, so each neighbour state crosses two TLS links and the router; ``loop_fleet_tls_p99_ratio``
is its p99 over the insecure profile's at K = 50. The keys are made by ``fts-keys`` (a
subprocess: the service layer imports nothing of ``tools``).

``service_cold_start_s`` (suite ``service-start``, ``run_start``): a fresh ``fts-guidance``
process, from its spawn to the first SET_POSITION_TARGET_LOCAL_NED at the MAVLink peer (the
process start, imports, Zenoh session, link setup, kernels, engage; median of several starts;
the peer answers the service's first hello with its heartbeat, so the 0-1 s phase of a 1 Hz
autopilot heartbeat is not counted).
``warm_cache``: the kernels in ``NUMBA_CACHE_DIR`` already (from an earlier run);
``read_only_after_warmup``: the ``guidance`` package copied to an install directory made
read-only and byte-compiled (as pip installs it), ``NUMBA_CACHE_DIR`` unset (so the default under
``$XDG_CACHE_HOME``), after the documented ``fts-guidance --warm-cache``; the bench checks that
no start wrote into the install directory.

``loop_cpu_share``: CPU time (user + system, all threads, Zenoh's included) of the process over
wall time, at 50 Hz with 50 neighbours. 1.0 is one core. ``loop_latency_us`` is the service's own
measurement (status ``loop_latency_us``); ``loop_roundtrip_us`` the peer's (see ``run``).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..ports import free_port
from ..testing.fakeap import DEFAULT_ORIGIN as O
from ..testing.fakeap import MiniAutopilot
from ..wire import KIND_VEHICLE, NeighbourState, cmd_key, state_key, status_key
from ..zenoh_session import ZenohConfig, access_control
from .bus import ZenohBus

RATE_HZ = 50.0
ALT_M = 20.0


def _config(path: Path, zenoh: dict[str, Any] | None = None) -> None:
    cfg: dict[str, Any] = {
        "schema_version": 1,
        "fleet": {
            "name": "bench",
            "origin": {"lat_deg": O.lat_deg, "lon_deg": O.lon_deg, "alt_m": O.alt_m},
        },
        "vehicles": [{"id": "me", "altitude_m": ALT_M, "goal_m": [300.0, 200.0]}],
        # the setpoint streamer re-sends only when no fresh setpoint went out for a period
        "rates": {"setpoint_hz": 10.0},
        "timeouts": {"engage_stream_s": 1.1, "command_stale_s": 1.0, "sample_s": 1.0},
        "records": {"dir": ""},
        "law": {"w_av": [0.0, 0.0], "delta_w": 0.5},
    }
    if zenoh is not None:
        cfg["zenoh"] = zenoh
    path.write_text(yaml.safe_dump(cfg))


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _zenoh_cpu_s(pid: int) -> float:
    """CPU seconds of the process's Zenoh runtime threads (``ZENOH_THREADS``, by name)."""
    total = 0.0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        if name.startswith(ZENOH_THREADS):
            f = stat.rsplit(")", 1)[1].split()
            total += (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _status(bus: ZenohBus) -> dict[str, Any]:
    for reply in bus.query(status_key("bench", "me"), b"", 0.5):
        return json.loads(reply)  # type: ignore[no-any-return]
    return {}


def _secure_buses(tmp: Path, endpoint: str) -> tuple[ZenohBus, ZenohBus, ZenohBus]:
    """fleet-tls: keys by fts-keys, the router with the ACL, the ``sim`` and ``gcs`` clients."""
    cfg, keys = tmp / "bench.yaml", tmp / "keys"
    _config(cfg, {"connect": [endpoint], "profile": "fleet-tls", "keys_dir": str(keys)})
    subprocess.run(
        [sys.executable, "-m", "tools.keys", "--config", str(cfg), "--out", str(keys)],
        check=True,
        capture_output=True,
    )

    def zc(identity: str) -> ZenohConfig:
        return ZenohConfig(
            connect=() if identity == "router" else (endpoint,),
            listen=(endpoint,) if identity == "router" else (),
            profile="fleet-tls",
            keys_dir=str(keys),
            identity=identity,
        )

    router = ZenohBus(zc("router"), "router", acl=access_control("bench", ["me"]))
    return router, ZenohBus(zc("sim"), link_wait_s=5.0), ZenohBus(zc("gcs"), link_wait_s=5.0)


class _Rig:
    """One fts-guidance process under test: its MAVLink peer, its neighbour publisher, and the
    bench's side of the sample -> setpoint timing."""

    def __init__(self, k: int, secure: bool) -> None:
        self.k = k
        self._tmpdir = tempfile.TemporaryDirectory()
        tmp = Path(self._tmpdir.name)
        udp = free_port(socket.SOCK_DGRAM)
        port = free_port(socket.SOCK_STREAM)
        self.router: ZenohBus | None = None
        if secure:
            endpoint = f"tls/127.0.0.1:{port}"
            self.router, self.bus, self.gcs = _secure_buses(tmp, endpoint)
        else:
            endpoint = f"tcp/127.0.0.1:{port}"
            _config(tmp / "bench.yaml")
            self.bus = ZenohBus(ZenohConfig(listen=(endpoint,)))
            self.gcs = self.bus
        ap = MiniAutopilot(f"udpout:127.0.0.1:{udp}", rate_hz=RATE_HZ, pos_ned_m=(0.0, 0.0, -ALT_M))
        ap.send_positions = False  # the bench sends them, one at a time, from a fixed position
        ap.step_once = lambda dt_s: None  # type: ignore[method-assign]
        self.ap = ap
        self.arrivals: dict[int, float] = {}
        self.lock = threading.Lock()

        def on_setpoint(t: float, msg: Any) -> None:
            tag = round(-float(msg.vz) * 1e4)  # v_down = 1.0 x (down_target - down) = -tag x 1e-4
            with self.lock:
                self.arrivals.setdefault(tag, t)

        ap.on_setpoint = on_setpoint
        ap.start()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "guidance.service.cli", "--config", str(tmp / "bench.yaml"),
             "--vehicle", "me", "--mavlink", f"udpin:127.0.0.1:{udp}", "--zenoh", endpoint,
             "--log-level", "WARNING"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        rng = np.random.default_rng(k)
        ang = rng.uniform(0, 2 * np.pi, k)
        rad = rng.uniform(40.0, 95.0, k)
        self.nb = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        self.keys = [state_key("bench", f"n{j}") for j in range(k)]
        self.seq = 0
        self.sent: dict[int, float] = {}
        self.lat: list[float] = []
        self.cpu0 = self.wall0 = self.zcpu0 = self.zenoh_share = 0.0
        self.active = False

    def publish_neighbours(self, group: int = 0, n_groups: int = 1) -> None:
        """The states of neighbours j with j % n_groups == group (all of them by default); the
        sequence number moves on with group 0 (once per period)."""
        if group == 0:
            self.seq += 1
        now = time.time()
        for j in range(group, self.k, n_groups):
            st = NeighbourState(f"n{j}", KIND_VEHICLE, self.seq, now, self.nb[j, 0],
                                self.nb[j, 1], -ALT_M, 0.5, -0.5)  # fmt: skip
            self.bus.publish(self.keys[j], st.encode())

    def send(self, tag: int) -> float:
        self.ap.pos = [0.0, 0.0, -ALT_M + tag * 1e-4]  # v_down tag: see on_setpoint
        t = time.monotonic()
        self.ap.send_position()
        self.ap.t_ms += 20
        return t

    def warm_tick(self, tag: int) -> None:
        """Samples until it is engaged (streams, OFFBOARD)."""
        if self.proc.poll() is not None:
            raise RuntimeError(f"fts-guidance did not engage (exit {self.proc.poll()})")
        self.publish_neighbours()
        self.send(tag)
        if tag % 25 == 0 and not self.active:
            self.active = bool(_status(self.gcs).get("active"))

    def start_window(self) -> None:
        """The service's own latency window starts here."""
        self.gcs.query(cmd_key("bench", "me"), b'{"cmd": "reset_stats"}', 10.0)
        self.cpu0, self.wall0 = _cpu_s(self.proc.pid), time.monotonic()
        self.zcpu0 = _zenoh_cpu_s(self.proc.pid)

    def sample(self, i: int) -> None:
        tag = 1000 + (i % 4000)  # unique within the window a reply can come back in
        with self.lock:
            self.arrivals.pop(tag, None)
        self.sent[tag] = self.send(tag)

    def collect(self) -> None:
        with self.lock:
            for t_tag, t_arr in list(self.arrivals.items()):
                if t_tag in self.sent:
                    self.lat.append((t_arr - self.sent.pop(t_tag)) * 1e6)
                    del self.arrivals[t_tag]

    def finish(self) -> tuple[list[float], float, dict[str, Any]]:
        """(round trips [us], CPU share, the service's latency percentiles); ``zenoh_share``:
        the part of the CPU share in Zenoh's own threads."""
        wall = time.monotonic() - self.wall0
        cpu = (_cpu_s(self.proc.pid) - self.cpu0) / wall
        self.zenoh_share = (_zenoh_cpu_s(self.proc.pid) - self.zcpu0) / wall
        inside = _status(self.gcs).get("loop_latency_us") or {}
        return self.lat, cpu, inside

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(20.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
        self.ap.close()
        for b in {id(x): x for x in (self.gcs, self.bus, self.router) if x is not None}.values():
            b.close()
        self._tmpdir.cleanup()


ZENOH_THREADS = ("rx-", "tx-", "net-", "app-", "acc-")  # Zenoh's runtime threads, by name
ZENOH_SHARE: list[float] = []  # the last _cases': each service's CPU share in Zenoh's threads


def _schedule(n_rigs: int, groups: int) -> list[tuple[float, int, int]]:
    """One period's events, (offset in periods, rig, group), in time order: -1 the rig's
    position sample (rig j at j / n_rigs); else group g of the rig's K neighbours.
    ``groups`` = 1: the K states as one burst half a slot before the rig's sample (all of them
    in at its tick, whatever the profile's path); ``groups`` > 1: each group at its own phase,
    spread over the period (never at a sample's instant), as the unsynchronised vehicles of a
    fleet publish."""
    ev = [(j / n_rigs, j, -1) for j in range(n_rigs)]
    if groups == 1:
        ev += [(((j - 0.5) / n_rigs) % 1.0, j, 0) for j in range(n_rigs)]
    else:
        ev += [((g + (j + 0.5) / n_rigs) / groups, j, g)
               for j in range(n_rigs) for g in range(groups)]  # fmt: skip
    return sorted(ev)


def _cases(
    k: int, n_samples: int, secure: tuple[bool, ...], groups: int = 1
) -> list[tuple[list[float], float, dict[str, Any]]]:
    """One service per entry of ``secure``, all running at once and sampled interleaved: at
    50 Hz each, their samples evenly spaced within each period (so each sees the same machine
    over the same window, and only one of them handles a sample at a time).

    Each rig's K neighbours publish once per period at the phases ``_schedule`` gives: by
    default one burst half a slot before the rig's sample, so every profile has the K states
    in at its tick. (Before, the burst went out just before each sample: the insecure service
    had the states in before its tick, the fleet-tls one, a router and two TLS links further,
    took most of them in during its tick, so its p99 was a tick with the neighbour traffic on
    top against one without it. Measured under load: fewer than 40 of the 50 states were in at
    the tick in 13 % of the ticks insecure, 44 % over fleet-tls.) ``groups`` > 1 spreads them
    over the period (``loop_cpu_share_spread``)."""
    rigs: list[_Rig] = []
    try:
        for sec in secure:
            rigs.append(_Rig(k, sec))
        period = 1.0 / RATE_HZ
        deadline = time.monotonic() + 90.0
        tag = 1
        while not all(r.active for r in rigs):
            if time.monotonic() > deadline:
                raise RuntimeError("fts-guidance did not engage within 90 s")
            for r in rigs:
                r.warm_tick(tag)
            tag = tag % 400 + 1
            time.sleep(period)
        for r in rigs:
            r.start_window()
        events = _schedule(len(rigs), groups)
        next_t = time.monotonic()
        for i in range(n_samples):
            for offset, j, group in events:
                time.sleep(max(next_t + offset * period - time.monotonic(), 0.0))
                if group < 0:
                    rigs[j].sample(i)
                else:
                    rigs[j].publish_neighbours(group, groups)
            next_t += period
            for r in rigs:
                r.collect()
        time.sleep(0.1)
        for r in rigs:
            r.collect()
        out = [r.finish() for r in rigs]
        ZENOH_SHARE[:] = [r.zenoh_share for r in rigs]
        return out
    finally:
        for r in rigs:
            r.close()


def _case(
    k: int, n_samples: int, measure_cpu: bool, secure: bool = False
) -> tuple[list[float], float | None, dict[str, Any]]:
    """One service alone (the earlier entry point, kept)."""
    lat, cpu, inside = _cases(k, n_samples, (secure,))[0]
    return lat, cpu if measure_cpu else None, inside


def _first_setpoint_s(cmd: list[str], env: dict[str, str], cwd: str) -> tuple[float, float]:
    """Spawn ``cmd`` (an fts-guidance): (seconds from the spawn to its first setpoint, CPU
    seconds the process had used by then)."""
    udp = free_port(socket.SOCK_DGRAM)
    port = free_port(socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = ZenohBus(ZenohConfig(listen=(endpoint,)))
    first = threading.Event()
    ap = MiniAutopilot(f"udpout:127.0.0.1:{udp}", rate_hz=RATE_HZ, pos_ned_m=(0.0, 0.0, -ALT_M))
    t_first = [0.0]

    def on_setpoint(t: float, msg: Any) -> None:
        if not first.is_set():
            t_first[0] = t
            first.set()

    ap.on_setpoint = on_setpoint
    handle = ap._handle
    answered = threading.Event()

    def answer_hello(msg: Any) -> None:
        # A real autopilot's 1 Hz heartbeat adds 0-1 s to the start (its phase, not the
        # service's): the peer answers the service's first hello with its heartbeat at once.
        if not answered.is_set() and msg.get_type() == "HEARTBEAT":
            answered.set()
            ap.heartbeat()
        handle(msg)

    ap._handle = answer_hello  # type: ignore[method-assign]
    ap.start()
    proc = None
    try:
        t0 = time.monotonic()
        proc = subprocess.Popen(
            [*cmd, "--mavlink", f"udpin:127.0.0.1:{udp}", "--zenoh", endpoint],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=cwd,
        )  # fmt: skip
        if not first.wait(120.0):
            raise RuntimeError("fts-guidance sent no setpoint within 120 s")
        return t_first[0] - t0, _cpu_s(proc.pid)
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(20.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        ap.close()
        bus.close()


def _tree_state(root: Path) -> set[tuple[str, int]]:
    return {(str(p), p.stat().st_mtime_ns) for p in root.rglob("*")}


def run_start(quick: bool = False) -> dict[str, Any]:
    """{"service_cold_start_s": {"warm_cache": s, "read_only_after_warmup": s}} (medians), and
    ``service_cold_start_cpu_s``: the CPU seconds (all threads) used by then (less sensitive to
    a loaded machine than the wall time)."""
    n = 3 if quick else 5
    py = sys.executable
    src = Path(__file__).resolve().parents[2]  # the directory holding the guidance package
    out: dict[str, float] = {}
    cpu: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cfg = tmp / "bench.yaml"
        _config(cfg)
        svc = ["-m", "guidance.service.cli", "--config", str(cfg), "--vehicle", "me",
               "--log-level", "WARNING"]  # fmt: skip
        # warm cache: this checkout, its own cache directory, filled by a first start
        env = {**os.environ, "PYTHONPATH": str(src), "NUMBA_CACHE_DIR": str(tmp / "numba")}
        subprocess.run([py, "-m", "guidance.service.cli", "--warm-cache"], env=env, cwd=d,
                       check=True, capture_output=True)  # fmt: skip
        starts = [_first_setpoint_s([py, *svc], env, d) for _ in range(n)]
        out["warm_cache"] = round(float(np.median([w for w, _ in starts])), 3)
        cpu["warm_cache"] = round(float(np.median([c for _, c in starts])), 3)
        # read-only install: a byte-compiled copy, write bits off, the documented warm-up
        inst = tmp / "install"
        shutil.copytree(src / "guidance", inst / "guidance",
                        ignore=shutil.ignore_patterns("__pycache__", "*.nb[ic]"))  # fmt: skip
        subprocess.run([py, "-m", "compileall", "-q", str(inst)], check=True)
        for p in inst.rglob("*"):
            p.chmod(p.stat().st_mode & ~0o222)
        env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
        env.update(PYTHONPATH=str(inst), XDG_CACHE_HOME=str(tmp / "xdg"),
                   PYTHONDONTWRITEBYTECODE="1")  # fmt: skip
        before = _tree_state(inst)
        subprocess.run([py, "-m", "guidance.service.cli", "--warm-cache"], env=env, cwd=d,
                       check=True, capture_output=True)  # fmt: skip
        starts = [_first_setpoint_s([py, *svc], env, d) for _ in range(n)]
        if _tree_state(inst) != before:
            raise RuntimeError("a start wrote into the read-only install directory")
        if not any((tmp / "xdg" / "fts-guidance" / "numba").rglob("*.nbi")):
            raise RuntimeError("--warm-cache left no kernels under $XDG_CACHE_HOME")
        out["read_only_after_warmup"] = round(float(np.median([w for w, _ in starts])), 3)
        cpu["read_only_after_warmup"] = round(float(np.median([c for _, c in starts])), 3)
        for p in inst.rglob("*"):  # let the temporary directory go
            p.chmod(p.stat().st_mode | 0o200)
        inst.chmod(0o755)
    return {"service_cold_start_s": out, "service_cold_start_cpu_s": cpu}


def _pct(lat: list[float]) -> dict[str, float]:
    a = np.array(lat)
    return {"p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1)}  # fmt: skip


def _inside(st: dict[str, Any]) -> dict[str, Any]:
    """The service's own latency percentiles: p50, p99, max [us] and n (samples)."""
    return {k: st[k] for k in ("p50", "p99", "max", "n") if k in st}


def run(quick: bool = False) -> dict[str, Any]:
    """{"loop_latency_us": {"0": {"p50", "p99"}, "10": ..., "50": ...}, "loop_cpu_share": x,
    "loop_latency_us_fleet_tls": {"50": ...}, "loop_fleet_tls_p99_ratio": r}.

    ``loop_latency_us``: measured by the service itself, from the LOCAL_POSITION_NED's bytes
    arriving at its socket (select wake-up) to the setpoint handed to the socket write
    (docs/service.md says why not after ``sendto``).
    ``loop_roundtrip_us``: seen from the MAVLink peer, send to receive, which adds both
    pymavlink parsers/packers and the peer's own thread wake-up (a pure pymavlink echo costs
    about 0.7 ms p50 on the 2-core CI machine).
    K = 50: the insecure and the fleet-tls service run at once, sampled interleaved over the
    same window (``_cases``), so ``loop_fleet_tls_p99_ratio`` compares like with like; the
    CPU share is the insecure one's over that window.
    """
    n = 250 if quick else 1500
    # the kernels in the cache first (the services under test load them, never compile them)
    subprocess.run([sys.executable, "-m", "guidance.service.cli", "--warm-cache"], check=True,
                   capture_output=True)  # fmt: skip
    out: dict[str, Any] = {"loop_latency_us": {}, "loop_roundtrip_us": {}}
    for k in (0, 10):
        lat, _cpu, inside = _cases(k, n, (False,))[0]
        if not lat or not inside:
            raise RuntimeError(f"no setpoint came back with {k} neighbours")
        out["loop_latency_us"][str(k)] = _inside(inside)
        out["loop_roundtrip_us"][str(k)] = _pct(lat)
    (lat, cpu, inside), (_lat_s, cpu_s, secure) = _cases(50, n, (False, True))
    if not lat or not inside or not secure:
        raise RuntimeError("no setpoint came back with 50 neighbours")
    zenoh, zenoh_s = ZENOH_SHARE
    out["loop_latency_us"]["50"] = _inside(inside)
    out["loop_roundtrip_us"]["50"] = _pct(lat)
    out["loop_cpu_share"] = round(cpu, 4)
    out["loop_cpu_share_zenoh"] = round(zenoh, 4)
    out["loop_cpu_share_fleet_tls"] = round(cpu_s, 4)
    out["loop_cpu_share_fleet_tls_zenoh"] = round(zenoh_s, 4)
    out["loop_latency_us_fleet_tls"] = {"50": _inside(secure)}
    out["loop_fleet_tls_p99_ratio"] = round(secure["p99"] / inside["p99"], 3)
    # the same K = 50 with each neighbour at its own phase of the period (a fleet whose
    # autopilots are not in step): Zenoh takes every state in by itself, one wake-up each
    lat, cpu, inside = _cases(50, n, (False,), groups=50)[0]
    if not lat or not inside:
        raise RuntimeError("no setpoint came back with 50 spread neighbours")
    out["loop_latency_us_spread"] = {"50": _inside(inside)}
    out["loop_cpu_share_spread"] = round(cpu, 4)
    out["loop_cpu_share_spread_zenoh"] = round(ZENOH_SHARE[0], 4)
    return out


def run_service(quick: bool = False) -> dict[str, Any]:
    """Every service figure: ``service_cold_start_s`` and the ``loop`` suite's."""
    return {**run_start(quick), **run(quick)}


if __name__ == "__main__":
    suite = run_start if "service-start" in sys.argv else run
    print(json.dumps(suite(quick="--quick" in sys.argv), indent=2))
