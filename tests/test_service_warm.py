"""Issue 14, deliverable 3: numba out of the start path. ``NUMBA_CACHE_DIR`` defaults under the
user's cache directory; ``fts-guidance --warm-cache`` fills it and exits 0; a read-only install
with a warmed cache starts, flies its first setpoint and compiles nothing (no cache file written,
nothing written into the install). No timing is asserted (start-up time: ``fts-bench
service-start``)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import yaml

from guidance.exitcodes import ExitCode
from guidance.ports import free_port
from guidance.service import numba_cache
from guidance.testing.fakeap import DEFAULT_ORIGIN as O
from guidance.testing.fakeap import MiniAutopilot

ROOT = Path(__file__).resolve().parents[1]


def test_default_cache_dir_under_xdg_or_home(tmp_path: Path) -> None:
    env = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    assert numba_cache.default_cache_dir(env) == tmp_path / "xdg" / "fts-guidance" / "numba"
    assert numba_cache.default_cache_dir({"XDG_CACHE_HOME": "relative"}) == (
        Path.home() / ".cache" / "fts-guidance" / "numba"
    )


def test_configure_keeps_an_operator_setting_and_never_raises(tmp_path: Path) -> None:
    env = {numba_cache.ENV: "/somewhere"}
    assert numba_cache.configure(env)[0] == "/somewhere" and env[numba_cache.ENV] == "/somewhere"
    blocker = tmp_path / "file"
    blocker.write_text("")
    env = {"XDG_CACHE_HOME": str(blocker)}  # a file where the directory should go
    path, why = numba_cache.configure(env)
    if "numba" in sys.modules:  # (this test process imported numba already: too late to set)
        assert path is None and numba_cache.ENV not in env and "already imported" in why
    else:
        assert path is None and numba_cache.ENV not in env and "cannot be made" in why


def _files(root: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def _config(path: Path) -> None:
    path.write_text(
        yaml.safe_dump(
            {
                "schema_version": 1,
                "fleet": {
                    "name": "warm",
                    "origin": {"lat_deg": O.lat_deg, "lon_deg": O.lon_deg, "alt_m": O.alt_m},
                },
                "vehicles": [{"id": "me", "altitude_m": 20.0, "goal_m": [300.0, 200.0]}],
                "records": {"dir": ""},
            }
        )
    )


def test_read_only_install_with_a_warmed_cache_starts_without_compiling(tmp_path: Path) -> None:
    inst = tmp_path / "install"
    shutil.copytree(ROOT / "guidance", inst / "guidance",
                    ignore=shutil.ignore_patterns("__pycache__", "*.nb[ic]"))  # fmt: skip
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(inst)], check=True)
    for p in inst.rglob("*"):
        p.chmod(p.stat().st_mode & ~0o222)
    env = {k: v for k, v in os.environ.items() if k != numba_cache.ENV}
    env.update(PYTHONPATH=str(inst), XDG_CACHE_HOME=str(tmp_path / "xdg"),
               PYTHONDONTWRITEBYTECODE="1")  # fmt: skip
    cache = tmp_path / "xdg" / "fts-guidance" / "numba"
    installed = _files(inst)
    try:
        r = subprocess.run([sys.executable, "-m", "guidance.service.cli", "--warm-cache"],
                           env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                           check=False)  # fmt: skip
        assert r.returncode == ExitCode.OK, r.stderr
        kernels = {Path(p).name.split("-")[0] for p in _files(cache) if p.endswith(".nbi")}
        assert {"law._law_kernel", "observer._observer_kernel"} <= kernels, kernels
        warmed = _files(cache)
        cfg = tmp_path / "c.yaml"
        _config(cfg)
        udp = free_port(socket.SOCK_DGRAM)
        ap = MiniAutopilot(f"udpout:127.0.0.1:{udp}")
        got = threading.Event()

        def on_setpoint(t: float, msg: Any) -> None:
            got.set()

        ap.on_setpoint = on_setpoint
        ap.start()
        proc = subprocess.Popen(
            [sys.executable, "-m", "guidance.service.cli", "--config", str(cfg), "--vehicle",
             "me", "--mavlink", f"udpin:127.0.0.1:{udp}", "--no-zenoh"],
            env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert got.wait(120.0), "no setpoint from the service"
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=30)
            ap.close()
        assert proc.returncode == ExitCode.OK, err
        assert _files(cache) == warmed, "the start compiled a kernel the warm-up did not"
        assert _files(inst) == installed, "the start wrote into the install directory"
    finally:
        for p in [inst, *inst.rglob("*")]:
            p.chmod(p.stat().st_mode | 0o200)
