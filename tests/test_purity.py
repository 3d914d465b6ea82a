"""The numeric core imports nothing of MAVLink, Zenoh, YAML, logging, threads, sockets or the clock.

Every module directly in ``guidance/`` is either in ``CORE`` (checked here) or in ``SHELL`` (named
with the reason it may import more); a new module in neither fails, so it cannot join the package
unchecked. Subpackages (``guidance/service``) are shell.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "guidance"

# The pure core: the paper's math and its parameters. numpy, numba and the listed stdlib only.
CORE = (
    "errors",  # the error hierarchy params raises
    "params",  # LawParams, derive, validate
    "constants",  # the kernels' constants record
    "law",  # eqs. 3-7, 14a, 22-27, 39-41
    "observer",  # eq. 18
    "neighbours",  # the fleet neighbour search
    "sensing",  # bounded sensing-error models
    "mapping",  # paper plant to autopilot setpoint (docs/spec.md section 12)
    "geo",  # flat-earth frames
    "safety",  # the safety filter D18, closing deadband D19, the product's conditions
    "liveness",  # no-progress detection and escape D21
)
# Modules of guidance/ outside the core, and why they may import more.
SHELL = {
    "__init__": "package marker (version only)",
    "config": "YAML loading (pyyaml, pathlib)",
    "wire": "Zenoh payload schema (struct)",
    "ports": "free-port helper (socket, os)",
    "bench": "fts-bench: timing and CLI (time, argparse, importlib)",
    "exitcodes": "the exit-code table of every CLI (enum)",
    "zenoh_session": "the one Zenoh session opener (zenoh, json)",
}
# The standard library the core may use: no I/O, clock, threads, logging, sockets, subprocesses.
STDLIB = {"__future__", "math", "dataclasses", "typing", "collections", "collections.abc"}
NUMERICS = ("numpy", "numba")


def imports(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` in the file names, at any depth."""
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            out.add("." * node.level + (node.module or ""))
    return out


def dynamic_imports(path: Path) -> list[str]:
    """Calls of ``__import__`` / ``importlib`` / ``exec`` / ``eval``: imports the test can't see."""
    tree = ast.parse(path.read_text())
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            if node.func.id in ("__import__", "exec", "eval"):
                found.append(node.func.id)
    return found


def allowed(module: str) -> bool:
    if module in STDLIB:
        return True
    return any(module == n or module.startswith(n + ".") for n in NUMERICS)


def test_every_module_is_core_or_named_shell() -> None:
    present = {p.stem for p in ROOT.glob("*.py")}
    unclassified = present - set(CORE) - set(SHELL)
    assert not unclassified, (
        f"guidance/{sorted(unclassified)}: add to CORE (pure numerics) or SHELL (say why) in "
        "tests/test_purity.py"
    )
    missing = (set(CORE) | set(SHELL)) - present
    assert not missing, f"listed but not in guidance/: {sorted(missing)}"
    assert not set(CORE) & set(SHELL)


@pytest.mark.parametrize("name", CORE)
def test_core_module_imports_only_numerics(name: str) -> None:
    path = ROOT / f"{name}.py"
    bad = {m for m in imports(path) if not (allowed(m) or m.startswith("."))}
    assert not bad, f"guidance/{name}.py imports {sorted(bad)}"
    assert not dynamic_imports(path), f"guidance/{name}.py calls {dynamic_imports(path)}"


@pytest.mark.parametrize("name", CORE)
def test_core_relative_imports_stay_in_the_core(name: str) -> None:
    for m in imports(ROOT / f"{name}.py"):
        if m.startswith("."):
            target = m.lstrip(".").split(".")[0]
            assert not m.startswith(".."), f"guidance/{name}.py imports {m}, outside guidance"
            assert target in CORE, f"guidance/{name}.py imports {m}, outside the core"


def test_the_check_catches_a_shell_import(tmp_path: Path) -> None:
    """The checks above can fail: a module importing a socket or a shell module is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("import socket\nfrom .config import load\n\ndef f():\n    import time\n")
    found = imports(bad)
    assert {"socket", "time", ".config"} <= found
    assert not allowed("socket") and not allowed("time") and allowed("numba.extending")
