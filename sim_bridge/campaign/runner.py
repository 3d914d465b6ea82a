"""Running a campaign: warm worker processes, one library call per scenario, one row per result.

One code path for both engines: ``concurrent.futures`` futures, from either a local
``ProcessPoolExecutor`` (spawned processes, sized to the machine, warmed once: the law's kernels
compiled before the first scenario) or a Dask distributed cluster (``Client(address)
.get_executor()``: Dask's futures behind the same Executor interface; the workers are warmed with
``Client.run``). The main process keeps a bounded number of scenarios in flight, and stores each
result the moment it arrives (``store.Store.add``: one transaction per scenario), so a run killed
anywhere and started again with the same command runs exactly the indices not yet stored.

A failing scenario (true separation < d_m, an agent not arrived, an exception) is also written as
``DIR/failures/<index>.yaml``: the generated scenario with its seed, which ``fts-scenario run``
replays bit for bit (same metrics except wall time).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import multiprocessing
import os
import signal
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from guidance.errors import ConfigError

from .generate import Generated, generate, scenario_yaml
from .spec import Campaign, load_campaign
from .store import Store, flatten_metrics

log = logging.getLogger(__name__)


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def warm() -> str:
    """Compile the law's kernels in this process (once; numba also caches them on disk)."""
    from guidance.law import make_law, warm_up
    from guidance.params import LawParams

    warm_up(make_law(LawParams()))
    return _worker_name()


def _row(g: Generated, spec_hash: str) -> dict[str, Any]:
    return {
        "spec_hash": spec_hash,
        "idx": g.index,
        "seed": g.seed,
        "family": g.family,
        "accepted": int(g.product_ok),
        "paper_ok": int(g.paper_ok),
        "breaks": g.breaks,
        "break_detected": None if g.break_detected is None else int(g.break_detected),
        "violations": json.dumps([str(v) for v in g.violations]),
        "attempts": g.attempts,
        "n_class_a": len(g.scenario.agents),
    }


def run_index(c: Campaign, index: int) -> dict[str, Any]:
    """Generate and run scenario ``index``: its store row (and, if it failed, the scenario YAML
    under the key ``_scenario_yaml``). Never raises for a scenario's own failure: an exception
    is a result (status ``exception``, the traceback's last lines in ``error``)."""
    from ..batch import result_metrics, run_scenario

    t0 = time.perf_counter()
    cpu0 = time.process_time()
    row: dict[str, Any] = {"spec_hash": c.spec_hash, "idx": index, "worker": _worker_name()}
    g: Generated | None = None
    try:
        g = generate(c, index)
        row.update(_row(g, c.spec_hash))
        res = run_scenario(g.scenario)
        m = result_metrics(res)
        row.update(flatten_metrics(m))
        sep = m.get("min_separation_m")
        d_m = float(m["d_m"])
        row["sep_ratio"] = None if sep is None else float(sep) / d_m
        reached = m.get("reached", [])
        row["all_reached"] = int(all(reached))
        below = sep is not None and float(sep) < d_m
        row["status"] = "violation" if below else ("ok" if all(reached) else "not_arrived")
        row["error"] = None
    except Exception as exc:  # a scenario's crash is a campaign result, never a lost scenario
        row["status"] = "exception"
        tb = traceback.format_exc().strip().splitlines()
        row["error"] = f"{type(exc).__name__}: {exc} | " + " | ".join(tb[-4:])
        if g is None:
            row.setdefault("seed", -1)
            row.setdefault("family", "?")
    row["failed"] = int(row["status"] != "ok")
    if row["failed"] and g is not None:
        row["_scenario_yaml"] = scenario_yaml(
            g.scenario,
            header=(
                f"Campaign {c.spec.name} (spec {c.spec_hash}) scenario {index}, family {g.family}, "
                f"seed {g.seed}: {row['status']}.\n"
                f"Replay: fts-scenario run THIS_FILE --out replay-{index} --no-gif"
            ),
        )
    row["wall_time_s"] = time.perf_counter() - t0
    row["cpu_time_s"] = time.process_time() - cpu0
    return row


@contextmanager
def _local(workers: int) -> Iterator[tuple[cf.Executor, int]]:
    ctx = multiprocessing.get_context("spawn")  # no state forked from the main process
    ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_local)
    try:
        yield ex, workers
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _init_local() -> None:
    # Ctrl-C reaches the whole process group: the main process decides (it lets the running
    # scenarios finish and stores them), the workers do not die half-way through one.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    warm()


@contextmanager
def _dask(address: str) -> Iterator[tuple[cf.Executor, int]]:
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - a dependency
        raise ConfigError("--scheduler", address, f"needs dask[distributed] ({exc})") from None
    try:
        client = Client(address, timeout="30s")  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError) as exc:
        raise ConfigError("--scheduler", address, f"cannot reach the scheduler ({exc})") from None
    try:
        names = client.run(warm)
        slots = max(1, sum(client.nthreads().values()))  # type: ignore[no-untyped-call]
        log.info("dask: %d workers, %d threads: %s", len(names), slots, sorted(names.values()))
        yield client.get_executor(pure=False), slots  # type: ignore[no-untyped-call]
    finally:
        client.close()  # type: ignore[no-untyped-call]


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def prepare_out(c: Campaign, out: Path) -> None:
    """Create DIR (or check it holds this campaign) and register the spec."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "failures").mkdir(exist_ok=True)
    text = Path(c.path).read_text(encoding="utf-8")
    with Store(out / "results.sqlite") as st:
        others = [h for h, _, _ in st.campaigns() if h != c.spec_hash]
        if others:
            raise ConfigError(
                "--out",
                str(out),
                f"holds campaign {others[0]}, not this spec ({c.spec_hash}): use another "
                "directory (a campaign's scenarios depend on every key of its spec but "
                "'scenarios')",
            )
        st.register(c.spec_hash, c.spec.name, str(Path(c.path).resolve()), text, time.time())
    spec_copy = out / "campaign.yaml"
    if not spec_copy.exists():
        tmp = spec_copy.with_name("campaign.yaml.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, spec_copy)


def _store_result(st: Store, out: Path, row: dict[str, Any]) -> None:
    text = row.pop("_scenario_yaml", None)
    if text is not None:
        rel = Path("failures") / f"{int(row['idx']):07d}.yaml"
        path = out / rel
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text.replace("THIS_FILE", str(path)), encoding="utf-8")
        os.replace(tmp, path)  # the file before the row: a stored failure always has its file
        row["scenario_file"] = str(rel)
    row["finished_unix_s"] = time.time()
    st.add(row)


def run_campaign(
    c: Campaign,
    out: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    count: int | None = None,
    progress: bool = True,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[int, int]:
    """Run the scenarios of ``c`` not yet in ``out``; returns (ran now, stored in total)."""
    total = c.spec.scenarios if count is None else count
    prepare_out(c, out)
    with Store(out / "results.sqlite") as st:
        done = st.done(c.spec_hash)
        todo = [i for i in range(total) if i not in done]
        already = total - len(todo)
        log.info(
            "campaign %s (%s): %d scenarios, %d stored, %d to run",
            c.spec.name,
            c.spec_hash,
            total,
            already,
            len(todo),
        )
        if not todo:
            return 0, len(done)
        engine = _dask(scheduler) if scheduler else _local(workers or default_workers())
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=total, initial=already, unit="scen", desc=c.spec.name, file=sys.stderr,
                smoothing=0.05, dynamic_ncols=True,
            )  # fmt: skip
        ran = 0
        fails = 0
        try:
            with engine as (ex, slots):
                pending: set[cf.Future[dict[str, Any]]] = set()
                it = iter(todo)
                in_flight = 2 * slots
                interrupted = False
                while True:
                    while len(pending) < in_flight:
                        i = next(it, None)
                        if i is None:
                            break
                        pending.add(ex.submit(run_index, c, i))
                    if not pending:
                        break
                    try:
                        finished, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                    except KeyboardInterrupt:
                        running = [f for f in pending if not f.cancel()]
                        log.warning(
                            "interrupted: storing the %d scenarios already started first (kill "
                            "the process to stop at once: they run again on the next start)",
                            len(running),
                        )
                        finished, pending = set(running), set()
                        cf.wait(finished)
                        interrupted = True
                    for fut in finished:
                        row = fut.result()
                        _store_result(st, out, row)
                        ran += 1
                        fails += int(row["failed"])
                        if on_row is not None:
                            on_row(row)
                        if bar is not None:
                            bar.set_postfix(failed=fails, refresh=False)
                            bar.update(1)
                    if interrupted:
                        raise KeyboardInterrupt
        finally:
            if bar is not None:
                bar.close()
        return ran, len(st.done(c.spec_hash))


def campaign_from_dir(out: Path) -> Campaign:
    """The campaign stored in ``out`` (its copy of the spec), checked against the stored hash."""
    spec = out / "campaign.yaml"
    if not spec.is_file():
        raise ConfigError("DIR", str(out), "holds no campaign (no campaign.yaml)")
    c = load_campaign(spec)
    with Store(out / "results.sqlite") as st:
        hashes = [h for h, _, _ in st.campaigns()]
    if hashes and c.spec_hash not in hashes:
        raise ConfigError(
            "DIR", str(out), f"campaign.yaml hashes to {c.spec_hash}, the store holds {hashes}"
        )
    return c
