"""One process hosting N simulated vehicles: a fixed-rate physics loop and one select loop.

Per tick (``physics_rate_hz``): every vehicle's firmware computes its command from the same
snapshot (two-phase tick), then the one ``sim_bridge.plant.Plant`` (all vehicles, (N, 2), the
batch simulator's code) advances with ``sim_bridge.wind.WindField``; then streams go out and the
truth is recorded at the control rate. Sockets are served between ticks by ``selectors``.

Fleet frame: (north, east) [m] in the tangent plane at the fleet origin (``guidance.geo``). Vehicle
i's home is its start position, so its LOCAL_NED = fleet - start_i (each SITL instance has its own
origin); GPS_GLOBAL_ORIGIN / HOME_POSITION carry the home's lat/lon.
"""

from __future__ import annotations

import logging
import math
import random
import selectors
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from guidance.geo import GeoPoint, LocalFrame, ned_to_geodetic, projection_for
from guidance.params import LawParams
from guidance.wire import KIND_OBSTACLE, NeighbourState, state_key
from guidance.zenoh_session import SIM_IDENTITY, ZenohConfig, open_session
from sim_bridge.metrics import trajectory_metrics, write_json_atomic
from sim_bridge.plant import Plant
from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec, WindSpec
from sim_bridge.trajectory import Trajectory, min_separation

from .config import SimConfig, stream_rates
from .dialect_ardupilot import ArduCopterVehicle
from .dialect_px4 import Px4Vehicle
from .link import LinkBase, MemoryLink, StreamSchedule, TcpServerLink, UdpLink
from .vehicle import VehicleBase

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
Transport = Literal["socket", "memory"]


def builtin_world(n: int, radius_m: float = 100.0, calm: bool = False) -> Scenario:
    """n agents on a circle swapping to the antipodes (the paper's crossing), ids v0..v{n-1}.

    ``calm``: zero mean wind (w_av = 0), for tests of firmware behaviour.
    """
    if not 1 <= n <= 250:
        raise ValueError(f"--vehicles must be in 1..250, got {n}")
    agents = []
    for i in range(n):
        a = 2.0 * math.pi * i / n
        st = (radius_m * math.cos(a), radius_m * math.sin(a))
        agents.append(AgentSpec(f"v{i}", st, (-st[0], -st[1]), 10.0))
    law = LawParams(w_av=(0.0, 0.0)) if calm else LawParams()
    return Scenario(
        name=f"builtin-{n}",
        duration_s=3600.0,
        agents=tuple(agents),
        law=law,
        wind=WindSpec(kind="constant"),
        sensing=SensingSpec(model="none"),
        stop_when_reached=False,
    )


class SimServer:
    """Context manager: ``with SimServer(world, cfg) as s: s.run(stop)`` (or ``step`` by hand)."""

    def __init__(
        self,
        world: Scenario,
        cfg: SimConfig,
        record_dir: str | Path | None = None,
        transport: Transport = "socket",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.world = world
        self.cfg = cfg
        self.record_dir = None if record_dir is None else Path(record_dir)
        self.transport = transport
        self.clock = clock
        self.dt_s = 1.0 / cfg.physics_rate_hz
        self.t_s = 0.0
        self.tick = 0
        self.stats: Counter[str] = Counter()
        self.origin = GeoPoint(cfg.origin_lat_deg, cfg.origin_lon_deg, cfg.origin_alt_m)
        self.wind = world.wind_field()
        self.obstacles = world.obstacle_set()
        self.plant_kind = cfg.plant or world.plant
        self.vehicles: list[VehicleBase] = []
        self.links: list[LinkBase] = []
        self._sel: selectors.BaseSelector | None = None
        self._zenoh: Any = None
        self._zpubs: list[Any] = []
        self._rng = random.Random(cfg.seed)
        self._stream_overrides = stream_rates(cfg.streams)
        n = len(world.agents)
        self.starts = np.array([a.start for a in world.agents], dtype=np.float64).reshape(n, 2)
        self.goals = np.array([a.goal for a in world.agents], dtype=np.float64).reshape(n, 2)
        self.plant = Plant(
            self.plant_kind,
            self.starts.copy(),
            np.zeros((n, 2)),
            w_av_mps=world.law.w_av_vec,
            delta_w_mps=world.law.delta_w,
        )
        self.obs_pos, self.obs_vel = self.obstacles.state(0.0)
        # Class-B bodies fly at the fleet's mean altitude (the paper's plane).
        self.obs_down_m = -float(np.mean([a.altitude_m for a in world.agents]))
        self.control_every = max(1, round(cfg.physics_rate_hz / world.law.control_rate_hz))
        self._rec: dict[str, list[Any]] = {
            k: [] for k in ("t", "pos", "down", "vel", "u", "wg", "armed", "mode", "obs")
        }
        self._gv = np.zeros((n, 2))  # ground velocity of the last tick (fleet frame)
        self._w_av = np.asarray(world.law.w_av, dtype=np.float64)
        self._wall0 = 0.0
        self._opened = False

    # ------------------------------------------------------------------ lifetime
    def __enter__(self) -> SimServer:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        cfg = self.cfg
        cls = Px4Vehicle if cfg.dialect == "px4" else ArduCopterVehicle
        if self.transport == "socket":
            self._sel = selectors.DefaultSelector()
        try:
            for i, a in enumerate(self.world.agents):
                home = ned_to_geodetic(a.start[0], a.start[1], 0.0, self.origin)
                # LOCAL_NED: the firmware's own projection about its home (its EKF origin)
                kind = "px4" if issubclass(cls, Px4Vehicle) else "ardupilot"
                frame = LocalFrame(home, self.origin, projection_for(kind))
                off = frame.offset_m
                v = cls(i, a.id, cfg, home, (off[0], off[1]), cfg.faults_for(i))
                v.frame = frame
                # Heading 0, state at home: local position ~ (0, 0).
                v.pos_ne = frame.from_fleet(a.start[0], a.start[1], 0.0)[:2]
                self.vehicles.append(v)
                for kind in ("offboard", "gcs"):
                    link = self._make_link(v, kind)
                    v.links.append(link)
                    self.links.append(link)
            if cfg.zenoh:
                self._open_zenoh()
        except BaseException:
            self.close()
            raise
        self._wall0 = time.perf_counter()
        self._opened = True

    def _make_link(self, v: VehicleBase, kind: str) -> LinkBase:
        cfg = self.cfg
        i = v.index
        rates = v.default_streams(kind)
        rates.update(self._stream_overrides)
        streams = StreamSchedule(rates)
        faults = v.faults.link if kind == "offboard" else v.faults.gcs
        name = f"{v.id}/{kind}"
        rng = random.Random(self._rng.random())
        link: LinkBase
        key = cfg.signing_secret()
        if self.transport == "memory":
            link = MemoryLink(name, kind, v.sysid, streams, faults, rng, signing_key=key)
        elif cfg.dialect == "px4":
            if kind == "offboard":
                lp = cfg.px4_offboard_local_base + i if cfg.px4_offboard_local_base else 0
                rp = cfg.px4_offboard_remote_base + i
            else:
                lp = cfg.px4_gcs_local_base + i if cfg.px4_gcs_local_base else 0
                rp = cfg.px4_gcs_remote_port
            udp = UdpLink(
                name,
                kind,
                v.sysid,
                streams,
                faults,
                rng,
                bind=(cfg.bind_host, lp),
                remote=(cfg.remote_host, rp),
                signing_key=key,
            )
            assert self._sel is not None
            self._sel.register(
                udp.sock, selectors.EVENT_READ, lambda u=udp: u.on_readable(self.t_s)
            )
            link = udp
        else:
            base = cfg.ap_tcp_base
            port = (
                0
                if base == 0
                else base
                + cfg.ap_instance_stride * i
                + (0 if kind == "offboard" else cfg.ap_gcs_offset)
            )
            tcp = TcpServerLink(
                name, kind, v.sysid, streams, faults, rng, bind=(cfg.bind_host, port),
                signing_key=key,
            )  # fmt: skip
            assert self._sel is not None
            self._sel.register(tcp.sock, selectors.EVENT_READ, lambda s=tcp: self._accept(s))
            tcp.on_client_closed = self._unregister_fd
            link = tcp
        link.on_message = v.handle
        return link

    def _accept(self, link: TcpServerLink) -> None:
        c = link.accept()
        if c is not None and self._sel is not None:
            fd = c.fileno()
            self._sel.register(
                c, selectors.EVENT_READ, lambda f=fd, s=link: s.on_client_readable(f, self.t_s)
            )

    def _unregister_fd(self, fd: int) -> None:
        if self._sel is not None:
            try:
                self._sel.unregister(fd)
            except (KeyError, ValueError):
                pass

    def _open_zenoh(self) -> None:
        zc = ZenohConfig(
            connect=self.cfg.zenoh_connect,
            listen=self.cfg.zenoh_listen,
            profile=self.cfg.zenoh_profile,
            config_file=self.cfg.zenoh_config_file,
            keys_dir=self.cfg.zenoh_keys_dir,
            identity=SIM_IDENTITY,  # fleet-tls: the simulator's certificate (obstacle states)
        )
        self._zenoh = open_session(zc)  # BusError names the endpoints
        self._zpubs = [
            self._zenoh.declare_publisher(state_key(self.cfg.fleet, o.id))
            for o in self.world.obstacles
        ]

    def close(self) -> None:
        if self._opened:
            self._opened = False
            self.write_records()
        for link in self.links:
            close = getattr(link, "close", None)
            if close is not None:
                close()
        self.links.clear()
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        for p in self._zpubs:
            p.undeclare()
        self._zpubs = []
        if self._zenoh is not None:
            self._zenoh.close()
            self._zenoh = None

    # ------------------------------------------------------------------ endpoints
    def endpoints(self) -> list[dict[str, Any]]:
        """Per vehicle: id, sysid and the client connection strings (pymavlink / MAVSDK)."""
        out = []
        for v in self.vehicles:
            e: dict[str, Any] = {"id": v.id, "sysid": v.sysid, "dialect": self.cfg.dialect}
            for link in v.links:
                if isinstance(link, UdpLink):
                    host, port = link.remote
                    e[link.kind] = f"udpin:{host}:{port}"
                    e[f"{link.kind}_mavsdk"] = f"udpin://{host}:{port}"
                    e[f"{link.kind}_local_port"] = link.local[1]
                elif isinstance(link, TcpServerLink):
                    host, port = link.local
                    e[link.kind] = f"tcp:{host}:{port}"
                    e[f"{link.kind}_mavsdk"] = f"tcpout://{host}:{port}"
            e["home"] = [v.home.lat_deg, v.home.lon_deg, v.home.alt_m]
            out.append(e)
        return out

    # ------------------------------------------------------------------ physics
    def step(self) -> None:
        """One physics tick at sim time ``self.t_s``, then streams; advances ``t_s`` by dt."""
        t = self.t_s
        dt = self.dt_s
        cfg = self.cfg
        vs = self.vehicles
        n = len(vs)
        for v in vs:
            v.control(t, dt)
        if n:
            vcmd = np.array([v.cmd_vel_ne for v in vs], dtype=np.float64)
            acmd = np.array([v.cmd_acc_ne for v in vs], dtype=np.float64)
            direct = np.array([v.cmd_direct for v in vs], dtype=bool)
            grounded = np.array([v.landed for v in vs], dtype=bool)
            wind = self.wind(self.plant.pos_m, t)
            vg = self.plant.ground_velocity() if self.tick else np.zeros((n, 2))
            if self.plant_kind == "paper":
                # eq. (1) integrates a; without an acceleration setpoint the firmware's velocity
                # loop supplies one: a = (v_sp - v_ground) / tau + a_ff.
                track = (vcmd - vg) / cfg.track_tau_s + acmd
                acc = np.where(direct[:, None], acmd, track)
                vel_sp = vcmd
            else:
                acc = acmd
                vel_sp = vcmd
            norm = np.hypot(acc[:, 0], acc[:, 1])
            scale = np.minimum(1.0, cfg.accel_max_mps2 / np.maximum(norm, 1e-12))
            acc = acc * scale[:, None]
            prev = self.plant.pos_m
            self.plant.step(vel_sp, acc, wind, dt)
            if grounded.any():
                # On the ground: no horizontal motion; the paper plant's air-relative u = -w.
                pos = self.plant.pos_m
                pos[grounded] = prev[grounded]
                vel = self.plant.vel_mps
                vel[grounded] = -wind[grounded] if self.plant_kind == "paper" else 0.0
            gv = self.plant.ground_velocity()
            if grounded.any():
                gv[grounded] = 0.0
            pos = self.plant.pos_m
            for i, v in enumerate(vs):
                v.pos_ne = v.frame.from_fleet(float(pos[i, 0]), float(pos[i, 1]), 0.0)[:2]
                v.vel_ne = (float(gv[i, 0]), float(gv[i, 1]))
            self._gv = gv
        if self.obstacles.count:
            self.obs_pos, self.obs_vel = self.obstacles.state(t + dt)  # exact motion (batch's)
        if self.tick % self.control_every == 0:
            self._record(t)
            self._publish_obstacles()
        for v in vs:
            v.emit_streams(t)
        for link in self.links:
            if link._delayed:
                link.flush_delayed(t)
        self.tick += 1
        self.t_s = self.tick * dt

    def _record(self, t: float) -> None:
        r = self._rec
        r["t"].append(t)
        r["pos"].append(self.plant.pos_m.copy())
        r["down"].append([v.z_m for v in self.vehicles])
        r["vel"].append(self._gv.copy())
        r["u"].append(self.plant.vel_mps.copy())  # eq. (1)'s u, as the batch records it
        r["wg"].append(np.hypot(*(self.wind(self.goals, t) - self._w_av).T))
        r["armed"].append([v.armed for v in self.vehicles])
        r["mode"].append([v.custom_mode() for v in self.vehicles])
        r["obs"].append(self.obs_pos.copy())

    def _publish_obstacles(self) -> None:
        if not self._zpubs:
            return
        stamp = time.time()
        for k, (oid, pub) in enumerate(zip(self.obstacles.ids, self._zpubs, strict=True)):
            st = NeighbourState(
                oid,
                KIND_OBSTACLE,
                self.tick,
                stamp,
                float(self.obs_pos[k, 0]),
                float(self.obs_pos[k, 1]),
                self.obs_down_m,
                float(self.obs_vel[k, 0]),
                float(self.obs_vel[k, 1]),
            )
            pub.put(st.encode())
            self.stats["zenoh_put"] += 1

    # ------------------------------------------------------------------ loop
    def poll(self, timeout_s: float) -> None:
        """Serve readable sockets for up to ``timeout_s`` (one select)."""
        if self._sel is None:
            return
        for key, _ in self._sel.select(max(0.0, timeout_s)):
            key.data()

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Real time: tick at ``physics_rate_hz`` (deadline scheduling) until stop or duration."""
        dt = self.dt_s
        next_t = self.clock()
        while not stop.is_set():
            if duration_s is not None and self.t_s >= duration_s:
                break
            now = self.clock()
            if now >= next_t:
                self.step()
                next_t += dt
                late = self.clock() - next_t
                if late > 0.25:  # the machine stalled: keep real time, do not burst
                    self.stats["overruns"] += 1
                    next_t = self.clock()
                if late > 0.0:
                    # Behind: still serve what arrived (a starved loop that only stepped would
                    # stop hearing its links and fire every offboard-loss failsafe at once).
                    self.poll(0.0)
                continue
            self.poll(next_t - now)

    def start_thread(self) -> tuple[threading.Thread, threading.Event]:
        """Run in a background thread (tests); set the event and join to stop."""
        stop = threading.Event()
        th = threading.Thread(target=self.run, args=(stop,), name="fts-sim", daemon=True)
        th.start()
        return th, stop

    # ------------------------------------------------------------------ records
    def trajectory(self) -> Trajectory:
        """The ground truth recorded so far (at the control rate), as the one trajectory type."""
        r = self._rec
        n = len(self.vehicles)
        m = self.obstacles.count
        t = np.asarray(r["t"], dtype=np.float64)
        k = len(t)
        pos = np.asarray(r["pos"], dtype=np.float64).reshape(k, n, 2)
        obs = np.asarray(r["obs"], dtype=np.float64).reshape(k, m, 2)
        law = self.world.law
        aa, ab = min_separation(pos, obs, within_m=law.R_c)
        return Trajectory(
            source="fts-sim",
            t_s=t,
            pos_a_m=pos,
            pos_b_m=obs,
            min_sep_m=np.minimum(aa, ab),
            goals_m=self.goals,
            agent_ids=tuple(a.id for a in self.world.agents),
            obstacle_ids=tuple(self.obstacles.ids),
            d_m=law.d_m,
            d_s=law.d_s,
            R_c=law.R_c,
            Delta_e=law.Delta_e,
            u_true_mps=np.asarray(r["u"], dtype=np.float64).reshape(k, n, 2),
            wind_goal_dev_mps=np.asarray(r["wg"], dtype=np.float64).reshape(k, n),
            vel_a_mps=np.asarray(r["vel"], dtype=np.float64).reshape(k, n, 2),
            down_a_m=np.asarray(r["down"], dtype=np.float64).reshape(k, n),
            armed=np.asarray(r["armed"], dtype=bool).reshape(k, n),
            custom_mode=np.asarray(r["mode"], dtype=np.int64).reshape(k, n),
            starts_m=self.starts,
            home_ne_m=np.array([v.home_ne_m for v in self.vehicles], dtype=np.float64).reshape(
                n, 2
            ),
        )

    def write_records(self) -> dict[str, Any] | None:
        """DIR/trajectories.npz (sim_bridge.trajectory, the true state of every body),
        DIR/metrics.json (fts-scenario keys) and DIR/counters.json."""
        if self.record_dir is None:
            return None
        d = self.record_dir
        traj = self.trajectory()
        traj.save(d)
        metrics = trajectory_metrics(
            self.world, traj, time.perf_counter() - self._wall0, extra={"source": "fts-sim"}
        )
        metrics["dialect"] = self.cfg.dialect
        metrics["plant"] = self.plant_kind
        write_json_atomic(d / "metrics.json", metrics)
        counters = {v.id: dict(v.stats) for v in self.vehicles}
        links = {link.name: dict(link.stats) for link in self.links}
        write_json_atomic(
            d / "counters.json", {"server": dict(self.stats), "vehicles": counters, "links": links}
        )
        return metrics
