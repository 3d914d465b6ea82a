"""The paper's numbers and the parameter rules (docs/spec.md section 2, issue 2 item 2)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from guidance.errors import ConfigError
from guidance.params import (
    LawParams,
    bump_coefficients,
    derive,
    solve_R1,
    transient_overshoot,
    validate,
)


def test_R1_and_k2_are_the_papers() -> None:
    d = derive(LawParams())
    assert d.R_1 == pytest.approx(0.40172, abs=5e-6)  # eq. (16), alpha_r = 0.9
    assert d.k_2 == pytest.approx(4.3335, abs=5e-5)  # eq. (15), k_1 = 5


@pytest.mark.parametrize("alpha_r", [0.1, 0.5, 0.9, 0.99])
def test_R1_solves_eq16(alpha_r: float) -> None:
    r = solve_R1(alpha_r)
    t = math.tanh(r)
    assert 1.0 - t * t == pytest.approx(alpha_r * t / r, rel=1e-10)


def test_bump_coefficients_match_print() -> None:
    a, b, c, d = bump_coefficients(36.0, 101.5)
    q = (36.0 - 101.5) ** 3
    assert a == pytest.approx(-2 / q)
    assert b == pytest.approx(3 * (36.0 + 101.5) / q)
    assert c == pytest.approx(-6 * 36.0 * 101.5 / q)
    assert d == pytest.approx(101.5**2 * (3 * 36.0 - 101.5) / q)


def test_thm5_bound_from_stated_bounds() -> None:
    p = LawParams()
    d = derive(p)
    assert d.r_e == pytest.approx(transient_overshoot(11.0, 3.0, 0.8))
    assert d.d_s_lower == pytest.approx(p.d_m + d.r_e + p.delta_e + p.eps_s)
    assert d.d_s_lower <= p.d_s  # the paper's d_s = 29 covers r_e ~ 4.94 m
    assert validate(p) == []


def test_d_s_below_thm5_bound_warns() -> None:
    w = validate(LawParams(u_ide0_max=20.0))
    assert any("Thm 5" in x and "law.d_s" in x for x in w)


def test_alpha2_off_lemma3_warns() -> None:
    w = validate(LawParams(alpha_2=0.7))
    assert any("alpha_2" in x and "Lemma 3" in x for x in w)


BAD = [
    ("alpha_r", 1.0, "0 < alpha_r < 1"),
    ("alpha_r", 0.0, "0 < alpha_r < 1"),
    ("alpha_1", 0.5, "0.5 < alpha_1 < 1"),
    ("alpha_2", 1.0, "alpha_2 < 1"),
    ("eps_i", 1.0, "eps_i < 1"),
    ("eps_i", 0.0, "eps_i < 1"),
    ("d_r", 4.0, "d_m = 4.0 < d_r"),
    ("d_r", 101.5, "d_r < R_c"),
    ("R_c", 58.0, "2 d_s"),
    ("d_s", 3.0, "d_m"),
    ("k_1", 0.0, "> 0"),
    ("k_3", -1.0, "> 0"),
    ("mu", 0.0, "> 0"),
    ("lambda_", 0.0, "> 0"),
    ("beta_2", 1.5, "beta_2 < 1"),
    ("delta_w", -0.1, ">= 0"),
    ("accel_max", math.nan, "finite"),
    ("speed_law", "eq12", "eq39"),
]


@pytest.mark.parametrize(("key", "value", "rule"), BAD)
def test_rules_name_key_value_rule(key: str, value: object, rule: str) -> None:
    p = dataclasses.replace(LawParams(), **{key: value})
    with pytest.raises(ConfigError) as exc:
        validate(p)
    assert exc.value.key == f"law.{key}"
    assert rule in exc.value.rule
    assert repr(value) in str(exc.value) or str(value) in str(exc.value)


def test_parameters_doc_is_in_sync() -> None:
    from pathlib import Path

    from guidance.params import parameters_markdown

    doc = Path(__file__).resolve().parents[1] / "docs" / "parameters.md"
    assert doc.read_text() == parameters_markdown(), (
        "regenerate docs/parameters.md from parameters_markdown()"
    )


# ---- the kernels' constants: every parameter and derived value, by name ------------------------


def test_constants_record_holds_every_parameter_by_name() -> None:
    from guidance.constants import FIELD_NAMES, constants_of, make_constants

    p = LawParams(w_av=(1.25, -0.5), speed_law="eq24", d_r=40.0)
    d = derive(p)
    c = make_constants(p)
    rec = c.record
    for f in dataclasses.fields(LawParams):
        if f.name == "w_av":
            assert (rec.w_av_x, rec.w_av_y) == (1.25, -0.5)
        elif f.name == "speed_law":
            assert bool(rec.cooperative) is True
        else:
            assert rec[f.name] == getattr(p, f.name), f.name
    for name in d._fields:
        assert rec[name] == getattr(d, name), name
    assert len(FIELD_NAMES) == len(dataclasses.fields(LawParams)) + 1 + len(d._fields)
    assert bool(make_constants(LawParams()).record.cooperative) is False
    with pytest.raises(ValueError, match="read-only"):
        c.array[0]["d_s"] = 1.0  # bound once: the kernels' constants can't drift
    assert constants_of(rec) is c.array and constants_of(c) is c.array
    from numba.core.errors import TypingError

    from guidance.observer import observer_step

    z = np.zeros((1, 2))
    with pytest.raises(TypingError):  # slots of a float array are not constants
        observer_step(np.zeros(41), z, z, z, z, 0.02)
