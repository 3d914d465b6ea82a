"""Strict config loading: every bad input is an error naming the key, the value, the rule and the line."""

from __future__ import annotations

from pathlib import Path

import pytest

from guidance.config import apply_overrides, load_law_config
from guidance.errors import ConfigError
from guidance.params import LawParams

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def test_paper_yaml_is_the_papers_values() -> None:
    cfg, warnings = load_law_config(ROOT / "config" / "paper.yaml")
    assert warnings == []
    assert cfg.law == LawParams()  # the defaults are Sec. V, and the file says the same


def test_unknown_key_names_key_line_and_suggestion(tmp_path: Path) -> None:
    p = write(tmp_path, "schema_version: 1\nlaw:\n  d_m: 4.0\n  d_rr: 30\n")
    with pytest.raises(ConfigError) as exc:
        load_law_config(p)
    e = exc.value
    assert e.key == "law.d_rr"
    assert e.source == f"{p}:4"
    assert "did you mean 'd_r'" in str(e)


def test_wrong_type_names_key(tmp_path: Path) -> None:
    p = write(tmp_path, "law:\n  mu: fast\n")
    with pytest.raises(ConfigError, match=r"c.yaml:2: law.mu = 'fast': must be a number"):
        load_law_config(p)


def test_bool_is_not_a_number(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="must be a number"):
        load_law_config(write(tmp_path, "law:\n  k_1: true\n"))


def test_out_of_range_carries_line(tmp_path: Path) -> None:
    p = write(tmp_path, "law:\n  eps_s: 5\n  alpha_1: 0.4\n")
    with pytest.raises(ConfigError) as exc:
        load_law_config(p)
    assert exc.value.key == "law.alpha_1"
    assert exc.value.source == f"{p}:3"


def test_vector_length(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"law.w_av = \[1.0, 2.0, 3.0\]: must be a list of 2"):
        load_law_config(write(tmp_path, "law:\n  w_av: [1.0, 2.0, 3.0]\n"))


def test_schema_version(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="schema_version"):
        load_law_config(write(tmp_path, "schema_version: 7\n"))


def test_invalid_yaml_names_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"c.yaml:3: .*not valid YAML"):
        load_law_config(write(tmp_path, "law:\n  mu: 3\n  k_1: : 4\n  d_m: 4\n"))


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="cannot be read"):
        load_law_config("/nonexistent/x.yaml")


def test_set_overrides_and_their_errors(tmp_path: Path) -> None:
    p = write(tmp_path, "law:\n  mu: 3\n")
    cfg, _ = load_law_config(p, ["law.mu=50", "law.w_av=[0, 0]", "law.lambda=2"])
    assert cfg.law.mu == 50.0 and cfg.law.w_av == (0.0, 0.0) and cfg.law.lambda_ == 2.0
    with pytest.raises(ConfigError, match="key=value"):
        load_law_config(p, ["law.mu"])
    with pytest.raises(ConfigError, match="--set"):
        load_law_config(p, ["law.mu=5", "law.mu.x=3"])
    with pytest.raises(ConfigError, match=r"law\.nope"):
        load_law_config(p, ["law.nope=1"])


def test_low_mu_warns(tmp_path: Path) -> None:
    _, warnings = load_law_config(write(tmp_path, "law:\n  mu: 2\n"))
    assert any("mu >> 1" in w for w in warnings)


def test_apply_overrides_creates_sections() -> None:
    data: dict[str, object] = {}
    apply_overrides(data, ["a.b.c=1.5"])
    assert data == {"a": {"b": {"c": 1.5}}}
