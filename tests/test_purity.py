"""The numeric core imports nothing of MAVLink, Zenoh, YAML, logging, threads or the clock."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = ["law.py", "observer.py", "params.py", "mapping.py", "sensing.py", "errors.py", "safety.py"]
ALLOWED = {
    "__future__",
    "math",
    "dataclasses",
    "typing",
    "numpy",
    "numba",
    "numpy.typing",
    "collections.abc",
}
ROOT = Path(__file__).resolve().parents[1] / "guidance"


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            out.add("." * node.level + (node.module or ""))
    return out


@pytest.mark.parametrize("name", CORE)
def test_core_module_imports_only_numerics(name: str) -> None:
    bad = {m for m in imports(ROOT / name) if not (m in ALLOWED or m.startswith("."))}
    assert not bad, f"guidance/{name} imports {sorted(bad)}"


def test_relative_imports_stay_in_the_core() -> None:
    for name in CORE:
        for m in imports(ROOT / name):
            if m.startswith("."):
                assert m.lstrip(".").split(".")[0] + ".py" in CORE, f"{name} imports {m}"
