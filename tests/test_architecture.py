"""The layers of docs/architecture.md: a module imports only its own layer or the ones below.

    core     guidance.{params, law, observer, neighbours, sensing, mapping, geo, errors, ...}
    support  guidance.{config, wire, ports, exitcodes, zenoh_session, bench}
    service  guidance.service.*            (guidance.testing.*: test doubles, beside it)
    sim      sim_bridge.*
    tools    tools.*

The core's own rule (numpy/numba/stdlib maths only) is tests/test_purity.py.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.test_purity import CORE, SHELL

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("guidance", "sim_bridge", "tools")
RANK = {"core": 0, "support": 1, "service": 2, "testing": 2, "sim": 3, "tools": 4}


def layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "tools":
        return "tools"
    if parts[0] == "sim_bridge":
        return "sim"
    if len(parts) >= 2 and parts[1] == "service":
        return "service"
    if len(parts) >= 2 and parts[1] == "testing":
        return "testing"
    if len(parts) == 1 or parts[1] == "__init__" or parts[1] in SHELL:
        return "support"
    if parts[1] in CORE:
        return "core"
    raise AssertionError(f"{module}: in neither CORE nor SHELL of tests/test_purity.py")


def modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts.pop()
            out.append((".".join(parts), path))
    return out


def imported(module: str, path: Path) -> set[str]:
    """Absolute names of the project modules ``path`` imports (relative imports resolved)."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            names.add(mod)
            names |= {f"{mod}.{a.name}" for a in node.names}
    return {n for n in names if n.split(".")[0] in PACKAGES}


MODULES = modules()


def test_every_module_is_classified() -> None:
    assert len(MODULES) > 40
    assert layer("guidance.law") == "core" and layer("guidance.wire") == "support"
    assert layer("guidance.service.loop") == "service" and layer("tools.swarm") == "tools"


@pytest.mark.parametrize("module,path", MODULES, ids=[m for m, _ in MODULES])
def test_imports_point_down(module: str, path: Path) -> None:
    mine = RANK[layer(module)]
    up = sorted(
        n for n in imported(module, path) if RANK[layer(n)] > mine and layer(n) != layer(module)
    )
    assert not up, f"{module} ({layer(module)}) imports above its layer: {up}"


def test_core_and_service_never_import_the_test_doubles() -> None:
    bad = [
        m
        for m, p in MODULES
        if layer(m) != "testing"
        and m != "guidance.service.bench"  # the loop benchmark flies the fake autopilot
        and any(n.startswith("guidance.testing") for n in imported(m, p))
    ]
    assert not bad, f"production modules importing guidance.testing: {bad}"


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    f = tmp_path / "law.py"
    f.write_text("from .service import loop\nimport sim_bridge.batch\n")
    names = imported("guidance.law", f)
    assert "guidance.service.loop" in names and "sim_bridge.batch" in names
    assert max(RANK[layer(n)] for n in names) > RANK["core"]
