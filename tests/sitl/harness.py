"""Real PX4 SIH and ArduCopter SITL for the tests: boot, ground truth, services, analysis.

- ``sitl_script(kind)``: the launch script named by ``FTS_PX4_SITL`` / ``FTS_ARDUPILOT_SITL``
  (``px4-sitl INSTANCE LAT LON WORKDIR``, ``arducopter-sitl INSTANCE LAT LON WORKDIR``), or None.
- ``SitlFleet``: boots N instances at once, each in its own WORKDIR with its own instance number
  (claimed with a lock file and a bind check of its ports, so parallel runs on one machine do not
  share one) and its own home; every process in its own process group, owned by this process
  (ArduCopter exits when its parent dies), stopped SIGTERM then SIGKILL (``tools.common.Supervisor``).
- ``Truth``: the autopilot's own state on a second link, never the service's estimate. PX4 SIH:
  HIL_STATE_QUATERNION (25 Hz, the simulator's ground truth) on its display link UDP 19410+i.
  ArduCopter: SIMSTATE (the SITL physics' position and attitude) on SERIAL1, TCP 5762+10i,
  requested at 20 Hz. Both links also carry the autopilot's HEARTBEAT (mode, armed) and, on
  request, ATTITUDE: the autopilot's own heading estimate, kept beside the truth so that a
  heading figure can be split into the control error and the estimator's (EKF) yaw error.
- ``Services``: a Zenoh router in this process (explicit loopback endpoint, multicast scouting
  off) and one real ``fts-guidance`` process per vehicle connected to it.
- ``analyse``: separation, goal error, overshoot, heading and arrival time from the truth.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml

from guidance.geo import GeoPoint, geodetic_to_ned, ned_to_geodetic
from guidance.ports import free_port
from guidance.service.records import load
from guidance.wire import cmd_key, status_key
from guidance.zenoh_session import ZenohConfig
from tests.helpers import poll
from tools.common import Supervisor, open_bus, query_json

ROOT = Path(__file__).resolve().parents[2]
ENV = {"px4": "FTS_PX4_SITL", "ardupilot": "FTS_ARDUPILOT_SITL"}
FLEET_ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)
PX4_OFFBOARD = 6 << 16
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_RTL = (4 << 16) | (5 << 24)
AP_GUIDED, AP_BRAKE = 4, 17
MAV_MODE_FLAG_SAFETY_ARMED = 128
LOCK_DIR = Path(tempfile.gettempdir()) / "fts-sitl-locks"
# Parameters the harness sets on each SITL at boot over its truth link (PARAM_SET, re-sent
# until the autopilot echoes the value; docs/sitl.md "Parameters the SITL gets"). Read from
# the environment as NAME=VALUE,... in FTS_SITL_PX4_PARAMS to try others.
PX4_SITL_PARAMS: dict[str, float] = {}
PARAM_INT = 6  # MAV_PARAM_TYPE_INT32: PX4 sends and takes it bytewise in the float


def sitl_params(kind: str) -> dict[str, float]:
    """The parameters set on a ``kind`` SITL at boot (PX4_SITL_PARAMS, or the env override)."""
    if kind != "px4":
        return {}
    text = os.environ.get("FTS_SITL_PX4_PARAMS")
    if text is None:
        return dict(PX4_SITL_PARAMS)
    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        name, _, value = item.partition("=")
        out[name.strip()] = float(value)
    return out


def sitl_script(kind: str) -> Path | None:
    """The launch script for ``kind`` ('px4' or 'ardupilot') from its env var, if usable."""
    text = os.environ.get(ENV[kind], "").strip()
    if not text:
        return None
    p = Path(text).expanduser()
    return p if p.is_file() and os.access(p, os.X_OK) else None


def skip_reason(kind: str) -> str:
    text = os.environ.get(ENV[kind], "")
    if not text:
        return f"{ENV[kind]} is not set (path to a {kind} SITL launch script; README 'SITL tests')"
    return f"{ENV[kind]}={text!r} is not an executable file"


# ------------------------------------------------------------------------------ instances


def _ports(kind: str, i: int) -> tuple[list[int], list[int]]:
    """(udp, tcp) ports instance i of the firmware binds or sends to (its launch script)."""
    if kind == "px4":  # px4-rc.mavlink: offboard, GCS, payload, gimbal and SIH display links
        udp = [14540, 14580, 18570, 14280, 14030, 13030, 13280, 19410, 19450]
        return [p + i for p in udp], []
    return [5501 + 10 * i], [5760 + 10 * i + k for k in range(4)]


def _bindable(udp: Sequence[int], tcp: Sequence[int]) -> bool:
    socks = []
    try:
        for kind, ports in ((socket.SOCK_DGRAM, udp), (socket.SOCK_STREAM, tcp)):
            for p in ports:
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind(("127.0.0.1", p))  # also refused when another socket holds 0.0.0.0:p
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def claim_instance(kind: str, taken: set[int]) -> tuple[int, IO[str]]:
    """A free instance number (PX4 0-9: above 9 its offboard ports overlap), held by a lock."""
    LOCK_DIR.mkdir(exist_ok=True)
    for i in range(10 if kind == "px4" else 40):
        if i in taken:
            continue
        f = (LOCK_DIR / f"{kind}-{i}.lock").open("w")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if _bindable(*_ports(kind, i)):
            return i, f
        f.close()
    raise RuntimeError(f"no free {kind} SITL instance (all ports in use)")


@dataclass
class Sample:
    wall_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    yaw_rad: float
    est_yaw_rad: float = math.nan  # the autopilot's latest ATTITUDE.yaw (its own estimate)


def _param(value: float) -> tuple[float, int]:
    """(param_value, param_type) for PARAM_SET: an integral value as INT32, bytewise."""
    if float(value).is_integer():
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], PARAM_INT
    return float(value), 9  # MAV_PARAM_TYPE_REAL32


class Truth(threading.Thread):
    """Reads the autopilot's ground truth and heartbeat on its own link (second to the
    service's), until ``stop``."""

    def __init__(self, kind: str, instance: int) -> None:
        super().__init__(name=f"truth-{kind}-{instance}", daemon=True)
        self.kind, self.instance, self.sysid = kind, instance, instance + 1
        self.samples: list[Sample] = []
        self.modes: list[tuple[float, int, bool]] = []  # (wall, custom_mode, armed) on change
        self.texts: list[tuple[float, str]] = []
        self.lock = threading.Lock()
        self.halt = threading.Event()
        self.error: str | None = None
        self.est_yaw_rad = math.nan
        self.params_pending = sitl_params(kind)  # PARAM_SET until echoed
        self.params_set: dict[str, float] = {}

    @property
    def url(self) -> str:
        if self.kind == "px4":
            return f"udpin:127.0.0.1:{19410 + self.instance}"
        return f"tcp:127.0.0.1:{5762 + 10 * self.instance}"

    def _connect(self) -> Any:
        from pymavlink import mavutil

        if self.kind == "ardupilot":  # SITL listens on SERIAL1 only once it runs
            port = 5762 + 10 * self.instance
            while not self.halt.is_set():
                try:
                    socket.create_connection(("127.0.0.1", port), 0.5).close()
                    break
                except OSError:
                    self.halt.wait(0.2)
        dialect = "common" if self.kind == "px4" else "ardupilotmega"
        kw = {"autoreconnect": True} if self.kind == "ardupilot" else {}  # SERIAL1 may drop us
        return mavutil.mavlink_connection(
            self.url, source_system=245, source_component=190, dialect=dialect, **kw
        )

    def run(self) -> None:
        try:
            conn = self._connect()
        except Exception as exc:  # reported through .error
            self.error = f"{self.url}: {exc}"
            return
        last_req = last_param = -math.inf
        try:
            while not self.halt.is_set():
                now = time.monotonic()
                with self.lock:
                    last_sample = self.samples[-1].wall_s if self.samples else -math.inf
                if now - last_req > 2.0 and (
                    time.time() - last_sample > 2.0 or not math.isfinite(self.est_yaw_rad)
                ):
                    # SIMSTATE (164) at 20 Hz (ArduCopter) and ATTITUDE (30) at 25 Hz; again
                    # while they do not stream (SITL booting, or the link was re-established)
                    if self.kind == "ardupilot":
                        conn.mav.command_long_send(self.sysid, 1, 511, 0, 164, 50000, 0, 0, 0, 0, 0)
                    conn.mav.command_long_send(self.sysid, 1, 511, 0, 30, 40000, 0, 0, 0, 0, 0)
                    last_req = now
                if self.params_pending and now - last_param > 1.0 and self.samples:
                    for name, value in list(self.params_pending.items()):
                        conn.mav.param_set_send(self.sysid, 1, name.encode(), *_param(value))
                    last_param = now
                try:
                    m = conn.recv_match(blocking=True, timeout=0.2)
                except OSError:  # the SITL went away (its teardown) or reset the link
                    if self.halt.wait(0.2):
                        break
                    continue
                if m is None or m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
                    continue
                self._on(m, time.time())
        finally:
            with contextlib.suppress(Exception):  # pymavlink's close after a failed reconnect
                conn.close()

    def _on(self, m: Any, wall: float) -> None:
        t = m.get_type()
        if t == "HIL_STATE_QUATERNION":
            w, x, y, z = m.attitude_quaternion
            yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
            s = Sample(wall, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, yaw)
        elif t == "SIMSTATE":
            s = Sample(wall, m.lat * 1e-7, m.lng * 1e-7, math.nan, float(m.yaw))
        elif t == "ATTITUDE":
            self.est_yaw_rad = float(m.yaw)
            return
        elif t == "PARAM_VALUE":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.strip("\x00")
            want = self.params_pending.get(name)
            if want is not None and _param(want)[0] == m.param_value:
                with self.lock:
                    self.params_set[name] = self.params_pending.pop(name)
            return
        elif t == "HEARTBEAT":
            armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            with self.lock:
                if not self.modes or self.modes[-1][1:] != (m.custom_mode, armed):
                    self.modes.append((wall, int(m.custom_mode), armed))
            return
        elif t == "STATUSTEXT":
            with self.lock:
                self.texts.append((wall, str(m.text)))
            return
        else:
            return
        s.est_yaw_rad = self.est_yaw_rad
        with self.lock:
            self.samples.append(s)

    def stop(self) -> None:
        self.halt.set()
        self.join(3.0)

    def save(self, path: Path) -> None:
        """The raw truth (wall_s, lat, lon, alt, yaw) and the mode changes, for a look later."""
        with self.lock:
            raw = np.array([(s.wall_s, s.lat_deg, s.lon_deg, s.alt_m, s.yaw_rad, s.est_yaw_rad)
                            for s in self.samples]).reshape(-1, 6)  # fmt: skip
            modes = np.array(self.modes, dtype=float).reshape(-1, 3)
        np.savez_compressed(path, truth=raw, modes=modes)

    # --- queries ---
    def track(self, t0: float = -math.inf, t1: float = math.inf) -> np.ndarray:
        """(N, 5) wall_s, north_m, east_m, yaw_rad (truth), est_yaw_rad (the autopilot's
        estimate, NaN before its first ATTITUDE) in the fleet frame, between t0 and t1."""
        with self.lock:
            ss = [s for s in self.samples if t0 <= s.wall_s <= t1]
        out = np.empty((len(ss), 5))
        for k, s in enumerate(ss):
            n, e, _ = geodetic_to_ned(GeoPoint(s.lat_deg, s.lon_deg, 0.0), FLEET_ORIGIN)
            out[k] = (s.wall_s, n, e, s.yaw_rad, s.est_yaw_rad)
        return out

    def latest(self, window_s: float = 1.0) -> np.ndarray:
        with self.lock:
            last = self.samples[-1].wall_s if self.samples else 0.0
        return self.track(last - window_s)

    def speed_mps(self, window_s: float = 1.0) -> float:
        tr = self.latest(window_s)
        if len(tr) < 2 or tr[-1, 0] - tr[0, 0] < 0.5 * window_s:
            return math.inf
        return float(np.hypot(*(tr[-1, 1:3] - tr[0, 1:3])) / (tr[-1, 0] - tr[0, 0]))

    def position(self) -> np.ndarray | None:
        tr = self.latest(0.2)
        return None if len(tr) == 0 else tr[-1, 1:3]

    def mode(self) -> tuple[int, bool] | None:
        with self.lock:
            return None if not self.modes else self.modes[-1][1:]


@dataclass
class Vehicle:
    vid: str
    kind: str
    home_m: tuple[float, float]  # fleet frame
    altitude_m: float
    goal_m: tuple[float, float]
    instance: int = -1
    started_wall_s: float = math.nan
    truth: Truth | None = None
    lockf: IO[str] | None = None

    @property
    def sysid(self) -> int:
        return self.instance + 1

    @property
    def mavlink(self) -> str:
        if self.kind == "px4":
            return f"udpin:127.0.0.1:{14540 + self.instance}"
        return f"tcp:127.0.0.1:{5760 + 10 * self.instance}"

    @property
    def home_geo(self) -> GeoPoint:
        return ned_to_geodetic(self.home_m[0], self.home_m[1], 0.0, FLEET_ORIGIN)

    @property
    def engaged_mode(self) -> int:
        return PX4_OFFBOARD if self.kind == "px4" else AP_GUIDED

    @property
    def hold_mode(self) -> int:
        return PX4_LOITER if self.kind == "px4" else AP_BRAKE

    @property
    def t(self) -> Truth:
        assert self.truth is not None
        return self.truth


class SitlFleet:
    """Boots every vehicle's SITL at once; ``close`` stops all (also after a failure)."""

    def __init__(self, vehicles: Sequence[Vehicle], workdir: Path) -> None:
        self.vehicles = {v.vid: v for v in vehicles}
        self.workdir = workdir
        self.sup = Supervisor()
        self._outs: list[IO[str]] = []

    def start(self) -> None:
        taken: dict[str, set[int]] = {"px4": set(), "ardupilot": set()}
        for v in self.vehicles.values():
            script = sitl_script(v.kind)
            assert script is not None, skip_reason(v.kind)
            v.instance, v.lockf = claim_instance(v.kind, taken[v.kind])
            taken[v.kind].add(v.instance)
            geo = v.home_geo
            work = self.workdir / f"{v.vid}-{v.kind}{v.instance}"
            v.truth = Truth(v.kind, v.instance)
            v.truth.start()  # PX4 sends its truth from its first second: listen before it starts
            v.started_wall_s = time.time()
            self.sup.start(
                f"sitl-{v.vid}",
                [
                    str(script),
                    str(v.instance),
                    f"{geo.lat_deg:.8f}",
                    f"{geo.lon_deg:.8f}",
                    str(work),
                ],
                log_path=self.workdir / f"sitl-{v.vid}.err",
                stdout=self._out(v.vid),
                cwd=self.workdir,
            )

    def _out(self, vid: str) -> int:
        f = (self.workdir / f"sitl-{vid}.log").open("w")
        self._outs.append(f)
        return f.fileno()

    def failed(self) -> list[tuple[str, int]]:
        return [(n, rc) for n, rc in self.sup.failed() if n.startswith("sitl-")]

    def close(self) -> None:
        self.sup.stop_all(10.0)
        for v in self.vehicles.values():
            if v.truth is not None:
                v.truth.stop()
                with contextlib.suppress(OSError):
                    v.truth.save(self.workdir / f"truth-{v.vid}.npz")
            if v.lockf is not None:
                v.lockf.close()
                v.lockf = None
        for f in self._outs:
            f.close()


# ------------------------------------------------------------------------------ services

# Timeouts the services get on top of the config (docs/service.md `timeouts`): none. ArduCopter
# SITL sets its EKF origin ~20-28 s after boot and streams LOCAL_POSITION_NED from ~41-45 s; the
# defaults (origin 60 s, first sample 90 s, longer while the autopilot makes progress) fit it
# (issue 13 deliverable 2; they were 10 s each, which fit only fts-sim).
BOOT_TIMEOUTS: tuple[str, ...] = ()


def fleet_config(name: str, vehicles: Sequence[Vehicle], law: dict[str, Any]) -> dict[str, Any]:
    return {
        "schema_version": 1,
        "fleet": {"name": name, "origin": {"lat_deg": FLEET_ORIGIN.lat_deg,
                                           "lon_deg": FLEET_ORIGIN.lon_deg,
                                           "alt_m": FLEET_ORIGIN.alt_m},
                  "geofence": {"north_min_m": -200, "north_max_m": 200, "east_min_m": -200,
                               "east_max_m": 200}},
        "vehicles": [{"id": v.vid, "altitude_m": v.altitude_m, "goal_m": list(v.goal_m),
                      "target_system": v.sysid} for v in vehicles],
        "neighbours": {"max_speed_mps": 12.0, "latency_s": 0.05},
        "sensing": {"model": "uniform", "pos_bound_m": 0.2, "vel_bound_mps": 0.2},
        "records": {"dir": ""},
        "law": law,
    }  # fmt: skip


class Services:
    """One fts-guidance process per vehicle on a Zenoh router owned by this process."""

    def __init__(self, name: str, fleet: SitlFleet, law: dict[str, Any]) -> None:
        self.name, self.fleet, self.law = name, fleet, law
        self.dir = fleet.workdir / name
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cfg_path = self.dir / "fleet.yaml"
        self.cfg_path.write_text(
            yaml.safe_dump(fleet_config(name, list(fleet.vehicles.values()), law))
        )
        self.router = f"tcp/127.0.0.1:{free_port()}"
        self.session = open_bus(ZenohConfig(listen=(self.router,)), mode="router")
        self.procs: dict[str, subprocess.Popen[str]] = {}
        self.records: dict[str, list[Path]] = {}
        self.logs: dict[str, list[Path]] = {}
        self.engaged_wall_s: dict[str, float] = {}

    def spawn(
        self,
        vid: str,
        arm_takeoff: bool,
        sets: Sequence[str] = BOOT_TIMEOUTS,
        extra: Sequence[str] = (),
    ) -> None:
        v = self.fleet.vehicles[vid]
        n = len(self.records.setdefault(vid, []))
        rec, log = self.dir / f"{vid}-{n}.csv", self.dir / f"{vid}-{n}.log"
        self.records[vid].append(rec)
        self.logs.setdefault(vid, []).append(log)
        args = [sys.executable, "-m", "guidance.service.cli", "--config", str(self.cfg_path),
                "--vehicle", vid, "--mavlink", v.mavlink, "--zenoh", self.router,
                "--record", str(rec), "--state-dir", str(self.dir / "state" / vid)]  # fmt: skip
        for s in sets:
            args += ["--set", s]
        if arm_takeoff:
            args.append("--arm-takeoff")
        args += list(extra)
        self.procs[vid] = self.fleet.sup.start(f"svc-{vid}-{n}", args, log_path=log, cwd=ROOT)

    def status(self, vid: str) -> dict[str, Any]:
        replies = query_json(self.session, status_key(self.name, vid), None, 1.0)
        return replies[0] if replies else {}

    def command(self, vid: str, cmd: str) -> dict[str, Any]:
        replies = query_json(self.session, cmd_key(self.name, vid), {"cmd": cmd}, 3.0)
        return replies[0] if replies else {}

    def poll_engaged(self) -> None:
        for vid in self.procs:
            if vid not in self.engaged_wall_s and self.status(vid).get("active"):
                self.engaged_wall_s[vid] = time.time()

    def log_text(self, vid: str) -> str:
        return "\n".join(p.read_text() for p in self.logs.get(vid, []) if p.is_file())

    def debug(self) -> str:
        return "\n".join(f"--- {v}\n{self.log_text(v)[-2500:]}" for v in self.procs)

    def signal(self, vid: str, sig: int) -> int:
        p = self.procs[vid]
        self.fleet.sup.children[_child_name(self.fleet.sup, p)].expected_exit = True
        if p.poll() is None:
            p.send_signal(sig)
        return p.wait(30.0)

    def close(self) -> None:
        names = [n for n in self.fleet.sup.children if n.startswith("svc-")]
        self.fleet.sup.stop(names, 20.0)
        self.session.close()


def _child_name(sup: Supervisor, proc: subprocess.Popen[str]) -> str:
    return next(n for n, c in sup.children.items() if c.proc is proc)


@contextlib.contextmanager
def booted(vehicles: Sequence[Vehicle], workdir: Path) -> Iterator[SitlFleet]:
    fleet = SitlFleet(vehicles, workdir)
    try:
        fleet.start()
        yield fleet
    finally:
        fleet.close()


def wait_until(cond: Any, timeout_s: float, every_s: float = 0.2) -> bool:
    """Whether cond held within timeout_s (no exception: the caller records the outcome and
    the tests assert on it); the suite's one polling loop, ``tests.helpers.poll``."""
    return bool(poll(cond, timeout_s, every_s))


# ------------------------------------------------------------------------------ analysis


def wrap(a: np.ndarray | float) -> Any:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


@dataclass
class Leg:
    """One flight to a set of goals, judged by the autopilots' truth."""

    name: str
    goals: dict[str, tuple[float, float]]
    t0: float  # wall time: every service active (engaged) or the new goal set
    # per vehicle: the wall time its service engaged, if after t0 (its heading is held from then)
    ref_wall_s: dict[str, float] = field(default_factory=dict)
    t1: float = math.nan  # every vehicle settled at its goal (or the wait ended)
    settled: bool = False
    figures: dict[str, Any] = field(default_factory=dict)


def settled(fleet: SitlFleet, svc: Services, goals: dict[str, tuple[float, float]],
            tol_m: float) -> bool:  # fmt: skip
    """Every vehicle still (truth: < 0.2 m/s over 2 s; a hovering PX4 SIH wanders 0.03-0.25 m/s
    in any mode) and its service says it is within tol of the goal."""
    for vid in goals:
        if fleet.vehicles[vid].t.speed_mps(2.0) > 0.2:
            return False
        d = svc.status(vid).get("distance_to_goal_m")
        if d is None or d > tol_m:
            return False
    return True


def fly_leg(fleet: SitlFleet, svc: Services, leg: Leg, law: dict[str, Any],
            timeout_s: float) -> Leg:  # fmt: skip
    leg.settled = wait_until(lambda: settled(fleet, svc, leg.goals, law["Delta_e"]), timeout_s, 0.5)
    leg.t1 = time.time()
    leg.figures = analyse(fleet, leg, law)
    return leg


def analyse(fleet: SitlFleet, leg: Leg, law: dict[str, Any]) -> dict[str, Any]:
    tracks = {vid: fleet.vehicles[vid].t.track(leg.t0 - 1.0, leg.t1) for vid in leg.goals}
    missing = [vid for vid, tr in tracks.items() if len(tr) < 2]
    if missing:
        errs = {vid: fleet.vehicles[vid].t.error for vid in missing}
        return {"error": f"no truth from {missing} ({errs})", "min_separation_m": math.nan,
                "settled": leg.settled, "vehicles": {}}  # fmt: skip
    lo = max(tr[0, 0] for tr in tracks.values())
    hi = min(tr[-1, 0] for tr in tracks.values())
    grid = np.arange(lo, hi, 0.02)
    pos = {
        vid: np.stack([np.interp(grid, tr[:, 0], tr[:, 1]), np.interp(grid, tr[:, 0], tr[:, 2])], 1)
        for vid, tr in tracks.items()
    }
    ids = list(leg.goals)
    min_sep, pair = math.inf, ("", "")
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            d = float(np.min(np.hypot(*(pos[ids[a]] - pos[ids[b]]).T)))
            if d < min_sep:
                min_sep, pair = d, (ids[a], ids[b])
    per: dict[str, Any] = {}
    for vid in ids:
        p, g = pos[vid], np.array(leg.goals[vid])
        tr = tracks[vid]
        start = p[np.searchsorted(grid, leg.t0)] if leg.t0 > lo else p[0]
        u = g - start
        u = u / max(float(np.hypot(*u)), 1e-9)
        dist = np.hypot(*(p - g).T)
        inside = dist <= law["Delta_e"]
        arrival = None
        if inside[-1]:
            k = len(inside) - int(np.argmin(inside[::-1])) if not inside.all() else 0
            arrival = float(grid[k] - leg.t0)
        yaw, est = tr[:, 3], tr[:, 4]
        k0 = min(int(np.searchsorted(tr[:, 0], max(leg.t0, leg.ref_wall_s.get(vid, leg.t0)))),
                 len(yaw) - 1)  # fmt: skip
        yaw0 = float(yaw[k0])
        # the autopilot's own yaw estimate: how far it held the heading it believes it has, and
        # how far that belief is from the truth (what the service cannot see)
        est_drift = np.abs(wrap(est[k0:] - est[k0]))
        est_err = np.abs(wrap(yaw[k0:] - est[k0:]))
        # heading error by truth against the commanded heading (the estimate at engage) minus
        # the estimator's own yaw error at that instant: the control part of the error
        ctl = np.abs(wrap(yaw[k0:] - est[k0])) - est_err
        per[vid] = {
            "goal_error_m": round(float(dist[-1]), 3),
            "overshoot_m": round(float(max(0.0, np.max((p - g) @ u))), 3),
            "arrival_s": None if arrival is None else round(arrival, 1),
            "heading_drift_deg": round(float(np.degrees(np.max(np.abs(wrap(yaw[k0:] - yaw0))))), 1),
            "heading_est_drift_deg": _deg_max(est_drift),
            "ekf_yaw_error_deg": _deg_max(est_err),
            "heading_control_error_deg": _deg_max(ctl),
        }
    return {
        "min_separation_m": round(min_sep, 2),
        "closest_pair": list(pair),
        "duration_s": round(leg.t1 - leg.t0, 1),
        "settled": leg.settled,
        "vehicles": per,
    }


def _deg_max(a: np.ndarray) -> float:
    """max of a [rad] in degrees, NaN entries (no ATTITUDE yet) left out; NaN if none."""
    a = a[np.isfinite(a)]
    return round(float(np.degrees(np.max(a))), 1) if len(a) else math.nan


def nav_error(rec_paths: Sequence[Path], truth: Truth, t: float) -> float:
    """|truth - LOCAL_POSITION_NED in the fleet frame| at wall time t: what the autopilot's own
    estimate and the service's frame conversion miss together (the service cannot see it)."""
    for path in reversed(rec_paths):
        if not path.is_file():
            continue
        rec = load(path)
        if len(rec["wall_s"]) and rec["wall_s"][0] <= t:
            k = int(np.searchsorted(rec["wall_s"], t)) - 1
            tr = truth.track(rec["wall_s"][k] - 0.1, rec["wall_s"][k] + 0.1)
            if len(tr) == 0:
                return math.nan
            y = np.array([rec["y_n_m"][k], rec["y_e_m"][k]])
            return round(float(np.hypot(*(tr[len(tr) // 2, 1:3] - y))), 3)
    return math.nan


def observer_error(rec_paths: Sequence[Path], t0: float, t1: float) -> dict[str, float]:
    """max |y - r_hat| and the largest velocity setpoint while active between wall times t0
    and t1, over a vehicle's service records (a restart writes a new one)."""
    e_max = v_max = -math.inf
    for path in rec_paths:
        if not path.is_file():
            continue
        rec = load(path)
        if len(rec["wall_s"]) == 0:
            continue
        sel = (rec["active"] > 0.5) & (rec["wall_s"] >= t0) & (rec["wall_s"] <= t1)
        if not sel.any():
            continue
        e = np.hypot(rec["y_n_m"] - rec["rhat_n_m"], rec["y_e_m"] - rec["rhat_e_m"])[sel]
        v = np.hypot(rec["vsp_n_mps"], rec["vsp_e_mps"])[sel]
        e_max, v_max = max(e_max, float(e.max())), max(v_max, float(v.max()))
    if not math.isfinite(e_max):
        return {"max_y_minus_rhat_m": math.nan, "max_vsp_mps": math.nan}
    return {"max_y_minus_rhat_m": round(e_max, 3), "max_vsp_mps": round(v_max, 2)}


def rejoin_step(rec_path: Path, truth: Truth, accel_max: float) -> dict[str, float]:
    """At a restarted service's engage: its first velocity setpoint against the vehicle's true
    velocity then, and the largest per-tick change of the setpoint after it, in units of
    accel_max x dt (1.0: exactly the configured limit)."""
    rec = load(rec_path)
    act = rec["active"] > 0.5
    k = int(np.argmax(act))
    t_eng = float(rec["wall_s"][k])
    tr = truth.track(t_eng - 0.5, t_eng + 0.5)
    v_true = (tr[-1, 1:3] - tr[0, 1:3]) / max(tr[-1, 0] - tr[0, 0], 1e-3)
    v_first = np.array([rec["vsp_n_mps"][k], rec["vsp_e_mps"][k]])
    j = max(k - 1, 0)  # the last tick before engage: the step into the first command counts
    # up to 250 ticks, and only while the goal is the one engaged with: a goal change after the
    # rejoin (the test sends the runtime goal again) is the law's own new transient
    goal = np.stack([rec["goal_n_m"], rec["goal_e_m"]], 1)
    changed = np.flatnonzero(np.any(goal[k:] != goal[k], axis=1))
    end = k + min(250, int(changed[0]) if len(changed) else 250)
    vs = np.stack([rec["vsp_n_mps"], rec["vsp_e_mps"]], 1)[j:end]
    dt = np.diff(rec["t_s"][j:end])
    dv = np.hypot(*np.diff(vs, axis=0).T)
    ratio = dv / (accel_max * np.maximum(dt, 1e-3))
    acc = np.stack([rec["asp_n_mps2"], rec["asp_e_mps2"]], 1)[k:end]  # from the first command
    da = np.hypot(*np.diff(acc, axis=0).T)
    return {
        "max_accel_step_mps2": round(float(da.max()), 2) if len(da) else math.nan,
        "true_speed_at_engage_mps": round(float(np.hypot(*v_true)), 2),
        "first_setpoint_speed_mps": round(float(np.hypot(*v_first)), 2),
        "first_setpoint_error_mps": round(float(np.hypot(*(v_first - v_true))), 2),
        "max_step_over_limit": round(float(ratio.max()), 2) if len(ratio) else math.nan,
        "ticks_checked": len(dv),
    }


def hold_drift(
    truth: Truth, t0: float, n_samples: int, yaw_ref: tuple[float, float] = (math.nan, math.nan)
) -> dict[str, float]:
    """Wait for n_samples truth samples after t0 (data, not a fixed sleep): max distance from
    the position at t0 [m], max heading change [deg]; against ``yaw_ref`` = (truth, estimate)
    at engage: the truth heading error [deg] and its control part (the truth against the
    commanded heading, the estimate at engage, less the estimator's own yaw error) [deg]."""
    wait_until(lambda: len(truth.track(t0)) >= n_samples, 3.0 * n_samples / 10.0, 0.2)
    tr = truth.track(t0)
    if len(tr) < 2:
        return {"drift_m": math.inf, "heading_change_deg": math.inf}
    d = float(np.max(np.hypot(*(tr[:, 1:3] - tr[0, 1:3]).T)))
    truth_ref, est_ref = yaw_ref
    err_est = np.abs(wrap(tr[:, 3] - tr[:, 4]))
    return {
        "drift_m": round(d, 2),
        "heading_change_deg": round(
            float(np.degrees(np.max(np.abs(wrap(tr[:, 3] - tr[0, 3]))))), 1
        ),
        "heading_error_truth_deg": _deg_max(np.abs(wrap(tr[:, 3] - truth_ref))),
        "heading_error_deg": _deg_max(np.abs(wrap(tr[:, 3] - est_ref)) - err_est),
        "ekf_yaw_error_deg": _deg_max(err_est),
    }


def yaw_at(truth: Truth, t: float) -> tuple[float, float]:
    """(truth, the autopilot's estimate) heading [rad] nearest wall time t (NaN if none
    within 0.5 s)."""
    tr = truth.track(t - 0.5, t + 0.5)
    if len(tr) == 0:
        return math.nan, math.nan
    k = int(np.argmin(np.abs(tr[:, 0] - t)))
    return float(tr[k, 3]), float(tr[k, 4])


def ring(n: int, radius_m: float, phase_deg: float = 0.0) -> list[tuple[float, float]]:
    """n points on a circle about the fleet origin (north, east)."""
    out = []
    for k in range(n):
        a = math.radians(phase_deg + 360.0 * k / n)
        out.append((round(radius_m * math.cos(a), 3), round(radius_m * math.sin(a), 3)))
    return out


def write_figures(name: str, figures: dict[str, Any]) -> None:
    """Append one test's measured figures to $FTS_SITL_OUT/figures.jsonl (if set)."""
    out = os.environ.get("FTS_SITL_OUT")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        with (Path(out) / "figures.jsonl").open("a") as f:
            f.write(json.dumps({"test": name, **figures}, default=str) + "\n")


def kill9(svc: Services, vid: str) -> None:
    p = svc.procs[vid]
    svc.fleet.sup.children[_child_name(svc.fleet.sup, p)].expected_exit = True
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(10.0)
