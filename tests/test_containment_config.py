"""Issue 12, deliverable 7: config strictness. Duplicate keys (both file:lines), YAML anchors and
aliases refused (an alias bomb never expands), every numeric key has a range, cross-field rules
name their keys and file:line, a malformed Zenoh endpoint is a config error (exit 2)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from guidance.config import apply_overrides, load_yaml
from guidance.errors import ConfigError
from guidance.exitcodes import ExitCode
from guidance.service.config import (
    RANGES,
    ServiceConfig,
    check_endpoint,
    load_service_config,
    numeric_values,
    range_pattern,
)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "config" / "fleet-example.yaml"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def example_with(tmp_path: Path, old: str, new: str) -> Path:
    text = EXAMPLE.read_text()
    assert old in text
    return write(tmp_path, text.replace(old, new, 1))


def line_of(path: Path, needle: str) -> int:
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if needle in line:
            return i
    raise AssertionError(needle)


def test_duplicate_key_names_both_lines(tmp_path: Path) -> None:
    p = write(tmp_path, "schema_version: 1\nlaw:\n  mu: 20\n  d_m: 4.0\n  mu: 50\n")
    with pytest.raises(ConfigError) as exc:
        load_yaml(p)
    assert exc.value.key == "law.mu"
    assert f"{p}:3" in str(exc.value) and f"{p}:5" in str(exc.value)


def test_duplicate_key_in_a_list_item_and_at_top_level(tmp_path: Path) -> None:
    p = write(tmp_path, "vehicles:\n  - {id: a, id: b}\nfleet: {}\nfleet: {}\n")
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.id.*c.yaml:2 and .*c.yaml:2"):
        load_yaml(p)
    p = write(tmp_path, "fleet: {}\nrates: {}\nfleet: {}\n")
    with pytest.raises(ConfigError, match=r"fleet.*written twice: .*c.yaml:1 and .*c.yaml:3"):
        load_yaml(p)


def test_anchor_and_alias_are_refused_with_line(tmp_path: Path) -> None:
    p = write(tmp_path, "schema_version: 1\nlaw:\n  d_m: &x 4.0\n  d_s: *x\n")
    with pytest.raises(ConfigError) as exc:
        load_yaml(p)
    assert exc.value.source == f"{p}:3" and "anchor &x is refused" in str(exc.value)
    p = write(tmp_path, "a: *x\n")  # an alias without its anchor: still the alias rule
    with pytest.raises(ConfigError, match=r"c.yaml:1.*alias \*x is refused"):
        load_yaml(p)


def test_alias_bomb_is_refused_before_it_expands(tmp_path: Path) -> None:
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, 9):
        prev, cur = chr(ord("a") + i - 1), chr(ord("a") + i)
        lines.append(f"{cur}: &{cur} [{', '.join([f'*{prev}'] * 9)}]")
    p = write(tmp_path, "\n".join(lines) + "\n")  # 9^9 = 387 million strings if expanded
    with pytest.raises(ConfigError, match=r"c.yaml:1.*anchor &a is refused"):
        load_yaml(p)


def test_set_override_with_an_alias_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"--set.*alias|anchor"):
        apply_overrides({}, ["law.w_av=&w [1, 2]"])


def _numeric_fields(cls: type, prefix: str) -> list[str]:
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        name = f.name.rstrip("_")
        key = f"{prefix}.{name}" if prefix else name
        tp = hints[f.name]
        args = typing.get_args(tp)
        if dataclasses.is_dataclass(tp):
            if key != "law":  # the paper's rules live in guidance.params.validate
                out += _numeric_fields(tp, key)  # type: ignore[arg-type]
        elif tp in (int, float):
            out.append(key)
        elif args and all(a in (int, float, type(None), Ellipsis) for a in args):
            out.append(f"{key}[]")  # a numeric vector (or None)
        elif args and any(typing.get_args(a) for a in args):  # tuple[float, ...] | None
            out.append(f"{key}[]")
        elif typing.get_origin(tp) is tuple and args and dataclasses.is_dataclass(args[0]):
            out += _numeric_fields(args[0], f"{key}[]")  # type: ignore[arg-type]
    return out


def test_every_numeric_key_has_a_range() -> None:
    keys = _numeric_fields(ServiceConfig, "")
    assert "timeouts.sample_s" in keys and "vehicles[].goal_m[]" in keys
    assert "vehicles[].origin_offset_m[]" in keys
    missing = [k for k in keys if k not in RANGES]
    assert missing == []
    cfg, _ = load_service_config(EXAMPLE)  # and the example's values are all within them
    assert {range_pattern(k) for k, _ in numeric_values(cfg)} <= set(RANGES)


@pytest.mark.parametrize(
    ("old", "new", "key", "rule"),
    [
        ("sample_s: 0.5", "sample_s: 1000000000.0", "timeouts.sample_s", "must be in (0, 60]"),
        ("lon_deg: 8.545594", "lon_deg: 200.0", "fleet.origin.lon_deg", "[-180, 180]"),
        ("setpoint_hz: 25.0", "setpoint_hz: 0", "rates.setpoint_hz", "(0, 1000]"),
        ("seed: 0}", "seed: -1}", "sensing.seed", "[0, 4.29497e+09]"),
    ],
)
def test_out_of_range_names_key_value_rule_and_line(
    tmp_path: Path, old: str, new: str, key: str, rule: str
) -> None:
    p = example_with(tmp_path, old, new)
    with pytest.raises(ConfigError) as exc:
        load_service_config(p)
    assert exc.value.key == key and rule in exc.value.rule
    assert exc.value.source == f"{p}:{line_of(p, new)}"


def test_vector_component_out_of_range_has_its_line(tmp_path: Path) -> None:
    p = example_with(
        tmp_path, "origin_offset_m: [0.0, 0.0, 0.0]", "origin_offset_m: [0.0, 2000000.0, 0.0]"
    )
    with pytest.raises(ConfigError) as exc:
        load_service_config(p)
    assert exc.value.key == "vehicles[3].origin_offset_m[1]"
    assert exc.value.source == f"{p}:{line_of(p, '2000000.0')}"


def test_cross_field_rule_names_its_keys_and_line(tmp_path: Path) -> None:
    p = example_with(tmp_path, "hold_s: 2.0", "hold_s: 100.0")
    with pytest.raises(ConfigError) as exc:
        load_service_config(p)
    assert exc.value.key == "neighbours.hold_s" and "neighbours.forget_s" in exc.value.rule
    assert exc.value.source == f"{p}:{line_of(p, 'hold_s: 100.0')}"


@pytest.mark.parametrize(
    "ep",
    ["nonsense", "tcp/", "tcp/127.0.0.1", "tcp/127.0.0.1:0", "tcp/127.0.0.1:70000", "tpc/h:1",
     "tcp/127.0.0.1:74 47", 7447],
)  # fmt: skip
def test_bad_zenoh_endpoint_is_a_config_error(ep: object) -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.connect"):
        check_endpoint("zenoh.connect[0]", ep)


@pytest.mark.parametrize(
    "ep", ["tcp/127.0.0.1:7447", "udp/[::1]:7447", "tcp/localhost:1?prio=1", "unixsock-stream/x"]
)
def test_good_zenoh_endpoints_pass(ep: str) -> None:
    assert check_endpoint("zenoh.connect[0]", ep) == ep


def test_bad_zenoh_endpoint_in_the_config_exits_2(tmp_path: Path) -> None:
    p = example_with(tmp_path, "connect: []", "connect: [tcp/127.0.0.1:99999]")
    r = subprocess.run(
        [sys.executable, "-m", "guidance.service.cli", "--config", str(p), "--vehicle", "v0",
         "--mavlink", "udpin:127.0.0.1:9", "--set", "records.dir=''"],
        capture_output=True, text=True, timeout=60, cwd=ROOT, check=False,
    )  # fmt: skip
    assert r.returncode == ExitCode.BAD_INPUT, r.stderr
    assert f"{p}:{line_of(p, '99999')}: zenoh.connect[0]" in r.stderr
    assert "Traceback" not in r.stderr
