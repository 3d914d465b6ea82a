"""``fts-preflight``: arm and take off every vehicle to its altitude band, or land them all (MAVSDK).

    fts-preflight takeoff --swarm runs/demo             (the swarm's ground-station links)
    fts-preflight land    --swarm runs/demo [--vehicle a0 ...]
    fts-preflight takeoff --config FLEET.yaml --connect v0=udpin://0.0.0.0:14550 \
                          --connect v1=udpin://0.0.0.0:14550
    fts-preflight takeoff --config FLEET.yaml --connect v0=tcp:127.0.0.1:5762

It talks to the autopilots through MAVSDK (the ``mavsdk`` package) as a ground station, on a
link other than the one fts-guidance uses (fts-sim's GCS link; on PX4 SITL the GCS port 14550
that every instance sends to; on ArduPilot SITL SERIAL1 = TCP 5762+10i). A vehicle is found by
its sysid (``vehicles[].target_system`` of the config, or the swarm's sysid); with sysid 0 its
link must carry that vehicle only. ``--connect`` takes pymavlink or MAVSDK URLs.

takeoff, per vehicle (all in parallel), with the Action plugin:
- PX4: ``arm()``, ``takeoff()`` (to the firmware's MIS_TAKEOFF_ALT; the parameter is not
  written: a preflight tool should not change a vehicle's parameters), then, if the band is
  elsewhere, a climb with an Offboard position setpoint and ``Offboard.stop()`` (PX4: Hold).
- ArduPilot: ``set_takeoff_altitude(band)`` (MAVSDK keeps it; NAV_TAKEOFF param7 = above home),
  GUIDED through ``Offboard.start()`` (zero velocity), ``arm()``, ``takeoff()``; the vehicle
  holds in GUIDED at the band.
The band: ``vehicles[].altitude_m`` is the height above the fleet origin; above home that is
``altitude_m - (home AMSL - origin AMSL)``.

land: ``land()`` for every vehicle, then wait until each is disarmed (touchdown / auto-disarm).

Exit codes (``guidance.exitcodes``, README "Exit codes"): 0 every vehicle done, 1 some vehicle
failed (the reason is printed), 3 some vehicle not found on its link, 2 bad input.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from guidance.exitcodes import ExitCode

from .common import (
    EXIT_BAD_INPUT,
    FleetView,
    ToolError,
    ToolParser,
    add_fleet_args,
    fleet_from_args,
    mavsdk_url,
)

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_NOT_FOUND = ExitCode.OK, ExitCode.NOT_DONE, ExitCode.UNREACHABLE
ALT_TOL_M = 0.5  # [m] the take-off is done within this of the band


class VehicleFailed(Exception):
    """One vehicle could not do what was asked; the message says why."""


class NotFound(VehicleFailed):
    """No autopilot with the vehicle's sysid on its link."""


@dataclass(frozen=True)
class Target:
    id: str
    url: str  # MAVSDK URL
    sysid: int  # 0: the only autopilot on that link
    altitude_m: float  # band: height above the fleet origin
    origin_alt_m: float


def targets(fleet: FleetView, connect: Sequence[str], only: Sequence[str]) -> list[Target]:
    urls: dict[str, str] = {vid: link.gcs_mavsdk for vid, link in fleet.links.items()}
    sysids = {v.id: v.target_system for v in fleet.cfg.vehicles}
    sysids.update({vid: link.sysid for vid, link in fleet.links.items()})
    for item in connect:
        vid, sep, url = item.partition("=")
        if not sep or not url:
            raise ToolError(f"--connect {item!r}: expected ID=URL (v0=udpin://0.0.0.0:14550)")
        urls[fleet.check_vehicle(vid.strip())] = mavsdk_url(url.strip())
    ids = [fleet.check_vehicle(v) for v in only] if only else fleet.ids
    out = []
    for v in fleet.cfg.vehicles:
        if v.id not in ids:
            continue
        if v.id not in urls:
            raise ToolError(
                f"no MAVLink link for {v.id}: give --connect {v.id}=URL (or --swarm DIR)"
            )
        out.append(
            Target(v.id, urls[v.id], sysids[v.id], v.altitude_m, fleet.cfg.fleet.origin.alt_m)
        )
    by_url: dict[str, list[Target]] = {}
    for t in out:
        by_url.setdefault(t.url, []).append(t)
    for url, ts in by_url.items():
        if len(ts) > 1 and any(t.sysid == 0 for t in ts):
            raise ToolError(
                f"{url} carries {', '.join(t.id for t in ts)}: set vehicles[].target_system "
                "(sysid) for each in the config"
            )
    return out


def _poll(fn: Callable[[], Any], pred: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    value: Any = None
    while True:
        try:
            value = fn()
        except Exception as exc:  # MAVSDK raises its own error types per plugin
            value = exc
        else:
            if pred(value):
                return value
        if time.monotonic() >= deadline:
            raise VehicleFailed(f"{what} not within {timeout_s:g} s (last: {value})")
        time.sleep(0.1)


def _retry(fn: Callable[[], Any], timeout_s: float, what: str) -> None:
    """Call an Action until it succeeds (an EKF may need a moment before the vehicle arms)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fn()
            return
        except Exception as exc:  # ActionError / OffboardError
            if time.monotonic() >= deadline:
                raise VehicleFailed(f"{what} refused: {exc}") from None
        time.sleep(0.5)


class Client:
    """One MAVSDK instance per distinct URL; systems found by sysid."""

    def __init__(self) -> None:
        self.instances: dict[str, Any] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _mk() -> Any:
        from mavsdk import ComponentType, Configuration, Mavsdk

        return Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))

    def connect(self, url: str) -> Any:
        with self._lock:
            m = self.instances.get(url)
            if m is None:
                m = self._mk()
                rc = m.add_any_connection(url)
                if int(rc) != 0:
                    m.destroy()
                    raise ToolError(f"MAVSDK cannot open {url} ({rc})")
                self.instances[url] = m
            return m

    def system(self, t: Target, timeout_s: float) -> Any:
        m = self.connect(t.url)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for s in m.get_systems():
                if s.has_autopilot() and (t.sysid == 0 or s.get_system_id() == t.sysid):
                    return s
            time.sleep(0.05)
        raise NotFound(f"no autopilot with sysid {t.sysid or 'any'} on {t.url} in {timeout_s:g} s")

    def close(self) -> None:
        for m in self.instances.values():
            m.destroy()
        self.instances.clear()


def _autopilot(s: Any) -> str:
    from mavsdk import Autopilot

    ap = _poll(s.autopilot_type, lambda a: a in (Autopilot.PX4, Autopilot.ARDUPILOT), 5.0,
               "autopilot type")  # fmt: skip
    return "px4" if ap == Autopilot.PX4 else "ardupilot"


def _first_value(
    subscribe: Callable[..., Any], unsubscribe: Callable[[Any], None], timeout_s: float, what: str
) -> Any:
    """The first value a telemetry subscription delivers (the cached getters read a default,
    e.g. armed() False, until the plugin has decoded a message itself)."""
    got: list[Any] = []
    ev = threading.Event()

    def cb(value: Any, _ud: Any) -> None:
        got.append(value)
        ev.set()

    handle = subscribe(cb)
    try:
        if not ev.wait(timeout_s):
            raise VehicleFailed(f"no {what} within {timeout_s:g} s")
        return got[0]
    finally:
        unsubscribe(handle)


def _armed(tel: Any) -> bool:
    return bool(_first_value(tel.subscribe_armed, tel.unsubscribe_armed, 5.0, "armed state"))


def _band_above_home(t: Target, tel: Any) -> float:
    """The band as a height above home [m] (home AMSL from telemetry, else at the origin)."""
    try:
        home = tel.home()
        home_amsl = float(home.absolute_altitude_m)
    except Exception:  # no HOME_POSITION yet: the fleet origin's altitude
        home_amsl = math.nan
    offset = home_amsl - t.origin_alt_m if math.isfinite(home_amsl) else 0.0
    return t.altitude_m - offset


def takeoff(client: Client, t: Target, timeout_s: float) -> str:
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw, VelocityNedYaw
    from mavsdk.plugins.telemetry import Telemetry

    s = client.system(t, min(timeout_s, 15.0))
    kind = _autopilot(s)
    act, tel, off = Action(s), Telemetry(s), Offboard(s)
    if _armed(tel) and tel.in_air():
        return f"already armed and in the air at {tel.position().relative_altitude_m:.1f} m"
    for rate in (tel.set_rate_position, tel.set_rate_position_velocity_ned):
        try:
            rate(10.0)  # ArduPilot streams nothing until asked (SRn_* = 0)
        except Exception as exc:  # a firmware may refuse a rate: telemetry is then slower
            log.info("%s: rate request refused: %s", t.id, exc)
    rel = _poll(lambda: tel.position().relative_altitude_m, math.isfinite, 10.0, "position")
    band = _band_above_home(t, tel)
    if band < 1.0:
        raise VehicleFailed(f"band {t.altitude_m:g} m is {band:.1f} m above home: too low")

    def alt() -> float:
        return float(tel.position().relative_altitude_m)

    if kind == "ardupilot":
        act.set_takeoff_altitude(band)  # kept by MAVSDK; sent as NAV_TAKEOFF param7
        _retry(act.arm, 15.0, "arm")
        off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, float("nan")))
        _retry(off.start, 5.0, "GUIDED (offboard start)")
        _retry(act.takeoff, 5.0, "takeoff")
        _poll(alt, lambda a: abs(a - band) < ALT_TOL_M, timeout_s, f"climb to {band:.1f} m")
        rel = alt()
        return f"armed, took off to {rel:.1f} m above home (band {t.altitude_m:g} m), GUIDED"
    _retry(act.arm, 15.0, "arm")
    _retry(act.takeoff, 5.0, "takeoff")
    _poll(lambda: (alt(), tel.flight_mode()), lambda v: v[0] > 0.8 and v[1].name == "HOLD",
          timeout_s, "take-off")  # fmt: skip
    if abs(alt() - band) > ALT_TOL_M:
        pv = tel.position_velocity_ned().position
        yaw = float(tel.attitude_euler().yaw_deg) if hasattr(tel, "attitude_euler") else 0.0
        sp = PositionNedYaw(float(pv.north_m), float(pv.east_m), -band, yaw)
        off.set_position_ned(sp)
        _retry(off.start, 5.0, "offboard start")
        _poll(alt, lambda a: abs(a - band) < 0.2, timeout_s, f"climb to {band:.1f} m")
        # Hold (AUTO.LOITER) at the band before the setpoints stop: without RC, PX4's offboard
        # loss would fly RTL (climb to RTL_RETURN_ALT).
        _retry(act.hold, 5.0, "hold")
        _poll(tel.flight_mode, lambda m: m.name == "HOLD", 5.0, "Hold mode")
        off.stop()
    rel = alt()
    return f"armed, took off to {rel:.1f} m above home (band {t.altitude_m:g} m), {tel.flight_mode().name}"


def land(client: Client, t: Target, timeout_s: float) -> str:
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry

    s = client.system(t, min(timeout_s, 15.0))
    _autopilot(s)
    act, tel = Action(s), Telemetry(s)
    for rate in (tel.set_rate_position, tel.set_rate_in_air):
        try:
            rate(5.0)
        except Exception as exc:
            log.info("%s: rate request refused: %s", t.id, exc)
    if not _armed(tel):
        return "already on the ground, disarmed"
    _retry(act.land, 5.0, "land")
    _poll(lambda: _armed(tel), lambda a: a is False, timeout_s, "landed and disarmed")
    return "landed, disarmed"


def _parser() -> ToolParser:
    p = ToolParser(
        prog="fts-preflight", description="Arm + take off to the bands, or land (MAVSDK)."
    )
    p.add_argument("action", choices=("takeoff", "land"))
    add_fleet_args(p)
    p.add_argument("--connect", action="append", default=[], metavar="ID=URL",
                   help="MAVLink link of a vehicle (pymavlink or MAVSDK URL); repeat")  # fmt: skip
    p.add_argument("--vehicle", action="append", default=[], help="only these vehicles (repeat)")
    p.add_argument("--timeout", type=float, default=60.0, help="per vehicle [s] (default 60)")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    try:
        if not (math.isfinite(args.timeout) and args.timeout > 0):
            raise ToolError(f"--timeout {args.timeout}: must be > 0")
        fleet = fleet_from_args(args)
        tgts = targets(fleet, args.connect, args.vehicle)
        client = Client()
    except ToolError as exc:
        print(f"fts-preflight: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    job = takeoff if args.action == "takeoff" else land
    results: dict[str, tuple[int, str]] = {}

    def work(t: Target) -> None:
        try:
            results[t.id] = (EXIT_OK, job(client, t, args.timeout))
        except NotFound as exc:
            results[t.id] = (EXIT_NOT_FOUND, str(exc))
        except (VehicleFailed, ToolError) as exc:
            results[t.id] = (EXIT_FAILED, str(exc))
        except Exception as exc:  # a MAVSDK error type not caught above: report, never hang
            results[t.id] = (EXIT_FAILED, f"{type(exc).__name__}: {exc}")

    try:
        threads = [threading.Thread(target=work, args=(t,), daemon=True) for t in tgts]
        for th in threads:
            th.start()
        for th in threads:
            th.join(args.timeout + 60.0)
    except ToolError as exc:
        print(f"fts-preflight: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        client.close()
    code = EXIT_OK
    for t in tgts:
        rc, text = results.get(t.id, (EXIT_FAILED, "no result (timed out)"))
        print(f"{t.id}: {'ok' if rc == EXIT_OK else 'FAILED'}: {text}", flush=True)
        if rc == EXIT_NOT_FOUND and code == EXIT_OK:
            code = EXIT_NOT_FOUND
        elif rc == EXIT_FAILED:
            code = EXIT_FAILED
    return code


if __name__ == "__main__":
    sys.exit(main())
