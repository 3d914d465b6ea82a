"""``fts-guidance``: one process per vehicle.

    fts-guidance --config FILE --vehicle ID --mavlink URL [--zenoh ENDPOINTS] [--listen EP]
                 [--zenoh-config ZENOH.json5]
                 [--set key=value ...] [--arm-takeoff] [--no-engage] [--record FILE]
    fts-guidance --warm-cache [--config FILE]

``--warm-cache`` compiles every kernel of the tick into numba's cache and exits 0 (images whose
install directory is read-only: docs/service.md, "Start-up and the numba cache"). The cache is
``NUMBA_CACHE_DIR``, by default under the user's cache directory (``numba_cache``): it is set
here, before anything imports numba (numba reads it once, at import), hence the late imports.

Exit codes (``guidance.exitcodes.ExitCode``, the README's table; scripts rely on them):
    0  clean shutdown (SIGINT / SIGTERM: brake, hold mode, stop streaming)
    2  configuration error (bad file, unknown key, value out of range, unknown vehicle, a
       malformed Zenoh endpoint in the config or --zenoh / --listen)
    3  autopilot unreachable (cannot open the URL, or no heartbeat within timeouts.heartbeat_s)
    5  Zenoh session could not be opened (a well-formed endpoint that does not work)
    7  setup failed (no origin, no position samples)
    70 internal error (a bug: please report with the log)
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from . import numba_cache

NUMBA_CACHE = numba_cache.configure()  # before numba is imported (by .config, .service)

from ..errors import ConfigError  # noqa: E402
from ..exitcodes import ExitCode  # noqa: E402
from .bus import BusError, ZenohBus  # noqa: E402
from .config import check_endpoint, load_service_config, load_signing_key  # noqa: E402
from .link import LinkError, MavlinkLink  # noqa: E402
from .service import Service, SetupError  # noqa: E402

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fts-guidance",
        description="Fly the finite-time observer + robust collision-avoidance law on one vehicle.",
        epilog="Exit codes: 0 ok, 2 config, 3 autopilot unreachable, 5 zenoh, 7 setup, "
        "70 internal (the README's table).",
    )
    p.add_argument("--config", help="fleet YAML (config/fleet-example.yaml); required")
    p.add_argument("--vehicle", help="vehicle id in the config's vehicles list; required")
    p.add_argument(
        "--mavlink", help="pymavlink URL: udpin:0.0.0.0:14540, tcp:127.0.0.1:5760; required"
    )
    p.add_argument(
        "--warm-cache",
        action="store_true",
        help="compile every kernel into the numba cache (NUMBA_CACHE_DIR) and exit 0",
    )
    p.add_argument(
        "--zenoh",
        default=None,
        help="comma-separated Zenoh connect endpoints (tcp/127.0.0.1:7447); overrides the config",
    )
    p.add_argument("--listen", default=None, help="comma-separated Zenoh listen endpoints")
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="ZENOH.json5",
        help="a Zenoh configuration file merged under the fleet's settings (zenoh.config_file)",
    )
    p.add_argument("--no-zenoh", action="store_true", help="fly alone, without the fleet bus")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override")
    p.add_argument("--arm-takeoff", action="store_true", help="arm and take off to the band")
    p.add_argument("--no-engage", action="store_true", help="wait for an engage command")
    p.add_argument("--record", default=None, help="per-run CSV path (default: records.dir)")
    p.add_argument(
        "--state-dir",
        default=None,
        help="keep the latest accepted goal here across restarts (overrides state.dir)",
    )
    p.add_argument("--log-level", default="INFO")
    return p


def _split(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _warm_cache(args: argparse.Namespace) -> int:
    """``--warm-cache``: exit 0 with the kernels in the cache, 2 on a bad ``--config``."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from .warm import warm_cache

    cfg = None
    if args.config is not None:
        try:
            cfg, _ = load_service_config(args.config, args.set)
        except ConfigError as exc:
            log.error("config error: %s", exc)
            return ExitCode.BAD_INPUT
    n, took_s = warm_cache(cfg)
    log.info("%s: %d files, warm-up %.1f s", NUMBA_CACHE[1], n, took_s)
    return ExitCode.OK


def main(argv: Sequence[str] | None = None) -> int:
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("signal %d: shutting down", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    parser = _parser()
    args = parser.parse_args(argv)
    if args.warm_cache:
        return _warm_cache(args)
    missing = [f"--{n}" for n in ("config", "vehicle", "mavlink") if getattr(args, n) is None]
    if missing:
        parser.error(f"the following arguments are required: {', '.join(missing)}")
    # The control tick waits for the GIL when Zenoh callbacks run: a 1 ms switch interval (5 ms
    # by default) bounds that wait, which is most of the p99 sample-to-setpoint latency.
    sys.setswitchinterval(0.001)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        cfg, warnings = load_service_config(args.config, args.set)
        cfg.vehicle(args.vehicle)
        for flag, text in (("--zenoh", args.zenoh), ("--listen", args.listen)):
            for ep in _split(text) or ():
                check_endpoint(flag, ep)
        key_file = cfg.mavlink.signing_key_file
        signing_key = load_signing_key(key_file) if key_file else None
    except ConfigError as exc:
        log.error("config error: %s", exc)
        return ExitCode.BAD_INPUT
    for w in warnings:
        log.warning("config: %s", w)
    log.debug("%s", NUMBA_CACHE[1])
    # the kernels load from the cache meanwhile (Zenoh, the heartbeat); Service.setup waits for them
    from .warm import prime

    threading.Thread(target=prime, args=(cfg,), name="kernels", daemon=True).start()
    if args.state_dir is not None:
        cfg = dataclasses.replace(cfg, state=dataclasses.replace(cfg.state, dir=args.state_dir))
    record: Path | None
    if args.record:
        record = Path(args.record)
    elif cfg.records.dir:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        record = Path(cfg.records.dir) / f"{args.vehicle}-{stamp}.csv"
    else:
        record = None

    bus = None
    if not args.no_zenoh:
        connect = _split(args.zenoh)
        listen = _split(args.listen)
        try:
            bus = ZenohBus(
                dataclasses.replace(
                    cfg.zenoh,
                    connect=cfg.zenoh.connect if connect is None else connect,
                    listen=cfg.zenoh.listen if listen is None else listen,
                    config_file=args.zenoh_config or cfg.zenoh.config_file,
                    identity=args.vehicle,  # fleet-tls: this vehicle's certificate
                )
            )
        except BusError as exc:
            log.error("%s", exc)
            return ExitCode.BUS
    vcfg = cfg.vehicle(args.vehicle)
    link = MavlinkLink(
        args.mavlink,
        vcfg.target_system,
        target_component=vcfg.target_component,
        signing_key=signing_key,
    )
    svc = Service(
        cfg,
        args.vehicle,
        link,
        bus,
        arm_takeoff=args.arm_takeoff,
        engage=not args.no_engage,
        record_path=record,
        stop_event=stop,
    )
    try:
        return svc.run()
    except LinkError as exc:
        if stop.is_set():
            return ExitCode.OK
        log.error("autopilot unreachable: %s", exc)
        return ExitCode.UNREACHABLE
    except SetupError as exc:
        log.error("setup failed: %s", exc)
        return ExitCode.SETUP_FAILED
    except Exception as exc:  # a bug: say so with the traceback, and an exit code that says it
        log.exception("internal error (please report with this log)")
        log.error("stopped on an internal error (%s: %s); vehicle %s; exit %d",
                  type(exc).__name__, exc,
                  "handed to hold" if svc.hold_confirmed else "not confirmed in hold",
                  ExitCode.INTERNAL)  # fmt: skip
        return ExitCode.INTERNAL
    finally:
        if bus is not None:
            bus.close()


if __name__ == "__main__":
    sys.exit(main())
