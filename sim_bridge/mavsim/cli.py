"""``fts-sim``: a scenario's vehicles as MAVLink systems (PX4 or ArduPilot SITL style).

    fts-sim --scenario FILE [--dialect px4|ardupilot] [--plant paper|autopilot]
            [--record DIR] [--set key=value ...] [--duration S]
    fts-sim --vehicles N ...     (built-in crossing on a 100 m circle, no scenario file)
    fts-sim ... --sim-config FILE  (a YAML ``sim:`` mapping: per-vehicle dialect, boot, dynamics)

``--set sim.<key>=<value>`` sets the simulator (``sim_bridge.mavsim.config.SimConfig``: ports,
firmware parameters, faults, Zenoh); any other ``--set`` goes to the scenario (``law.mu=50``).

At start one line per vehicle on stdout, then ``ready``:

    vehicle v0 sysid 1 dialect px4 mavlink udpin:127.0.0.1:14540 gcs udpin:127.0.0.1:14550 \
        mavsdk udpin://127.0.0.1:14540 home 47.3977420,8.5455940,488.00

Runs until SIGINT / SIGTERM (or ``--duration`` simulated seconds), then writes the records.
Exit codes (``guidance.exitcodes``, README "Exit codes"): 0 clean, 2 configuration error, 3 a port
cannot be bound, 5 Zenoh cannot be opened.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from guidance.config import apply_overrides, build, load_yaml
from guidance.errors import ConfigError
from guidance.exitcodes import ExitCode
from guidance.zenoh_session import BusError

from .config import SimConfig
from .server import SimServer, builtin_world

log = logging.getLogger(__name__)

EXIT_OK, EXIT_CONFIG = ExitCode.OK, ExitCode.BAD_INPUT
EXIT_PORT, EXIT_ZENOH = ExitCode.UNREACHABLE, ExitCode.BUS


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fts-sim", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenario", help="scenario YAML (config/scenarios/*.yaml)")
    src.add_argument("--vehicles", type=int, help="built-in crossing with N vehicles")
    p.add_argument("--dialect", choices=("px4", "ardupilot"), help="firmware (default px4)")
    p.add_argument("--plant", choices=("paper", "autopilot"), help="default: the scenario's")
    p.add_argument("--record", metavar="DIR", help="write trajectories.npz and metrics.json here")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override: sim.<key> for the simulator, anything else for the scenario",
    )
    p.add_argument(
        "--sim-config",
        metavar="FILE",
        help="YAML with a sim: mapping (e.g. per-vehicle dialects: sim.vehicles.<i>.dialect); "
        "--set sim.* applies on top",
    )
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    return p


def sim_config(
    overrides: Sequence[str],
    dialect: str | None,
    plant: str | None,
    sim_file: str | None = None,
) -> SimConfig:
    """SimConfig from a ``--sim-config`` YAML file (its ``sim:`` mapping) and ``sim.*``
    overrides on top (strict: unknown keys are a ConfigError naming the key and the file)."""
    data: dict[str, Any] = {}
    marks: dict[str, str] = {}
    if sim_file is not None:
        loaded, marks = load_yaml(sim_file)
        unknown = sorted(set(loaded) - {"sim"})
        if unknown:
            raise ConfigError(unknown[0], sim_file, "a --sim-config file has one key: sim")
        data = {"sim": loaded.get("sim") or {}}
        if not isinstance(data["sim"], dict):
            raise ConfigError("sim", sim_file, "must be a mapping of simulator settings")
        for key in ("faults", "vehicles"):  # YAML's int keys as --set's string keys
            per = data["sim"].get(key)
            if isinstance(per, dict):
                data["sim"][key] = {str(k): v for k, v in per.items()}
    apply_overrides(data, list(overrides), marks)
    sim = data.get("sim", {})
    if not isinstance(sim, dict):
        raise ConfigError("sim", sim, "must be a mapping of simulator settings")
    if dialect is not None:
        sim["dialect"] = dialect
    if plant is not None:
        sim["plant"] = plant
    for key in ("faults", "vehicles"):
        per = sim.get(key)
        if isinstance(per, dict):
            sim[key] = {str(k): v for k, v in per.items()}
    return build(SimConfig, sim, "sim", marks)


def endpoint_line(e: dict[str, Any]) -> str:
    lat, lon, alt = e["home"]
    return (
        f"vehicle {e['id']} sysid {e['sysid']} dialect {e['dialect']} mavlink {e['offboard']} "
        f"gcs {e['gcs']} mavsdk {e['offboard_mavsdk']} home {lat:.7f},{lon:.7f},{alt:.2f}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    sim_overrides = [o for o in args.overrides if o.strip().startswith("sim.")]
    scen_overrides = [o for o in args.overrides if not o.strip().startswith("sim.")]
    try:
        cfg = sim_config(sim_overrides, args.dialect, args.plant, args.sim_config)
        if args.scenario is not None:
            from sim_bridge.scenario import load_scenario

            world, warnings = load_scenario(args.scenario, scen_overrides)
            for w in warnings:
                log.warning("%s", w)
        else:
            if scen_overrides:
                raise ConfigError("--set", scen_overrides, "scenario keys need --scenario")
            try:
                world = builtin_world(args.vehicles)
            except ValueError as exc:
                raise ConfigError("--vehicles", args.vehicles, str(exc)) from None
    except ConfigError as exc:
        print(f"fts-sim: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    server = SimServer(world, cfg, record_dir=args.record)
    try:
        server.open()
    except BusError as exc:  # before OSError: a BusError is a ConnectionError
        print(f"fts-sim: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return EXIT_ZENOH
    except OSError as exc:
        print(f"fts-sim: {exc}", file=sys.stderr)
        return EXIT_PORT
    try:
        for e in server.endpoints():
            print(endpoint_line(e))
        print("ready", flush=True)
        server.run(stop, args.duration)
    finally:
        server.close()
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
