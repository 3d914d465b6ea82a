"""``fts-guidance --warm-cache``: compile every kernel the service's tick uses, into the cache.

The warm-up runs the service's own tick objects, not a list of kernels kept by hand: the
``Controller`` (observer eq. 18, the law, the mapping), the ``NeighbourTable`` snapshot with
every sensing-error model and the batch ingest of neighbour states, through the first tick (observer start), ticks with neighbours in
range, a tick with none and the brake. Whatever kernel the tick calls is compiled with the
argument types the live service passes, and written to numba's cache (``NUMBA_CACHE_DIR``,
``guidance.service.numba_cache``). The kernels' types do not depend on the parameters' values
(those travel in a constants record), so one warm-up serves every fleet config; ``--config``
adds the config's own law and sensing model all the same.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..law import make_law, warm_up
from ..params import LawParams
from ..sensing import SENSING_MODELS, SensingError, SensingModel
from ..wire import KIND_VEHICLE, NeighbourState
from .config import ServiceConfig
from .controller import Controller
from .ingest import gate_vector, offer_batch
from .link import PositionSample
from .neighbours import Gates, NeighbourTable, StaleRule

log = logging.getLogger(__name__)


def _cache_files(root: str | None) -> int:
    if not root or not os.path.isdir(root):
        return 0
    return sum(1 for p in Path(root).rglob("*") if p.suffix in (".nbi", ".nbc"))


def _tick_path(params: LawParams, gates: Gates, sensing: SensingError | None) -> None:
    """The service's tick, as TickLoop runs it: controller + snapshot, K = 3, 0, brake."""
    law = make_law(params)
    table = NeighbourTable("me", params.R_c, StaleRule(), sensing, gates)
    now = time.time()
    ctl = Controller(law, (100.0, 0.0), (0.0, 0.0, 0.0), -20.0)
    for j, (n, e) in enumerate(((10.0, 0.0), (0.0, 12.0), (-9.0, -9.0))):
        table.offer(NeighbourState(f"n{j}", KIND_VEHICLE, 1, now, n, e, -20.0, 0.5, 0.0).encode(),
                    now, f"n{j}")  # fmt: skip

    # the tick's batch ingest (ingest.py): updates of the ids just stored, 20 ms later
    later = [(f"n{j}", NeighbourState(f"n{j}", KIND_VEHICLE, 2, now + 0.02, n, e, -20.0, 0.5,
              0.0).encode()) for j, (n, e) in enumerate(((10.0, 0.0), (0.0, 12.0)))]  # fmt: skip
    offer_batch(table, later, now + 0.02, gate_vector(table))

    def at(r: tuple[float, float]) -> tuple[object, bool]:
        snap = table.snapshot(r, time.time())
        return snap.neighbours, bool(snap.lost_near)

    far = NeighbourTable("me", params.R_c, StaleRule(), sensing, gates)

    def none_at(r: tuple[float, float]) -> tuple[object, bool]:
        snap = far.snapshot(r, time.time())
        return snap.neighbours, bool(snap.lost_near)

    for i in range(4):  # start (dt = 0), then advancing ticks
        ctl.tick(PositionSample(1000 + 20 * i, 0.1 * i, 0.0, -20.0), at, True)  # type: ignore[arg-type]
    ctl.tick(PositionSample(1100, 0.5, 0.0, -20.0), none_at, True)  # type: ignore[arg-type]
    ctl.tick(PositionSample(1120, 0.6, 0.0, -20.0), at, True, brake=True)  # type: ignore[arg-type]
    ctl.tick(PositionSample(1140, 0.7, 0.0, -20.0), at, False)  # type: ignore[arg-type]


def warm_cache(cfg: ServiceConfig | None = None) -> tuple[int, float]:
    """Compile (or load) every kernel of the tick; returns (cache files now in
    ``NUMBA_CACHE_DIR``, seconds taken)."""
    t0 = time.monotonic()
    params = cfg.law if cfg is not None else LawParams()
    warm_up(make_law(params))
    models: tuple[SensingModel, ...] = SENSING_MODELS  # type: ignore[assignment]
    for model in models:
        sens = None if model == "none" else SensingError(model, 0.1, 0.1, 1, 0, 0)
        _tick_path(params, Gates(), sens)
    if cfg is not None:
        s = cfg.sensing
        sens = (
            None
            if s.model == "none"
            else SensingError(s.model, s.pos_bound_m, s.vel_bound_mps, 1, 0, s.seed)
        )
        _tick_path(params, Gates(), sens)  # (the gates' values are no type: none, no log)
    return _cache_files(os.environ.get("NUMBA_CACHE_DIR")), time.monotonic() - t0


@contextmanager
def _numba_without_cffi() -> Iterator[None]:
    """numba's first dispatch loads its typing registries, cffi's among them: importing cffi's C
    parser costs ~0.1-0.15 s of the start. The service's kernels use no cffi, so while the
    registries load, ``import cffi`` fails (numba then skips its cffi support); afterwards cffi
    imports normally again. Nothing if cffi is imported already."""
    if "cffi" in sys.modules:
        yield
        return
    sys.modules["cffi"] = None  # type: ignore[assignment]
    try:
        yield
    finally:
        if "cffi" in sys.modules and sys.modules["cffi"] is None:
            del sys.modules["cffi"]


def prime(cfg: ServiceConfig | None) -> None:
    """The service's start (a thread of ``fts-guidance``): load the tick's kernels from the
    cache while the main thread opens Zenoh and waits for the autopilot. Never raises: a
    failure is logged and the service's own warm-up (``Service.setup``) meets it again."""
    t0 = time.monotonic()
    try:
        with _numba_without_cffi():
            warm_cache(cfg)
    except Exception:
        log.exception("kernel warm-up failed (the service's setup compiles them again)")
        return
    log.debug("kernels ready in %.3f s", time.monotonic() - t0)
