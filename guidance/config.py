"""Strict configuration loading: YAML (safe_load) -> frozen dataclasses, with errors that name
the key, the value, the rule and the file:line.

- ``load_yaml(path)`` returns the data and a map from dotted key to ``file:line``.
- ``apply_overrides(data, ["law.mu=50", ...])`` applies ``--set key=value`` (value parsed as YAML).
- ``build(cls, mapping, prefix, marks)`` builds a (nested) frozen dataclass: an unknown or
  misspelt key, a missing required key, a wrong type or a wrong length is a ``ConfigError``.
- ``load_law_config(path, overrides)`` is the guidance config: ``schema_version`` and ``law``.

This is the shell around the pure core: it may read files; ``guidance.params`` does not.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

from .errors import ConfigError
from .params import LawParams, validate

T = TypeVar("T")
Marks = dict[str, str]
SCHEMA_VERSION = 1


MAX_YAML_BYTES = 1 << 20  # a config file larger than 1 MiB is refused before it is parsed


class _Refused(yaml.YAMLError):
    """A YAML feature the strict loader refuses (aliases, anchors, duplicate keys)."""

    def __init__(self, rule: str, line: int) -> None:
        super().__init__(rule)
        self.rule = rule
        self.line = line  # 1-based


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses anchors and aliases (an alias bomb expands a few lines into
    gigabytes; a config never needs them) at the composer, before anything is expanded."""

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()  # type: ignore[no-untyped-call]
        line = event.start_mark.line + 1 if event.start_mark is not None else 0
        if isinstance(event, yaml.AliasEvent):
            raise _Refused(f"YAML alias *{event.anchor} is refused (write the value out)", line)
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            raise _Refused(f"YAML anchor &{anchor} is refused (write the value out)", line)
        return super().compose_node(parent, index)


def _check_duplicates(node: yaml.Node, prefix: str, source: str) -> None:
    """A key written twice in one mapping is an error naming both lines (YAML says keys are
    unique; PyYAML silently keeps the last)."""
    if isinstance(node, yaml.MappingNode):
        first: dict[str, int] = {}
        for key_node, value_node in node.value:
            key = str(key_node.value)
            dotted = f"{prefix}.{key}" if prefix else key
            line = key_node.start_mark.line + 1
            if key in first:
                raise ConfigError(
                    dotted,
                    key,
                    f"is written twice: {source}:{first[key]} and {source}:{line}",
                    f"{source}:{line}",
                )
            first[key] = line
            _check_duplicates(value_node, dotted, source)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_duplicates(item, f"{prefix}[{i}]", source)


def _compose_marks(node: yaml.Node, prefix: str, source: str, marks: Marks) -> None:
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = str(key_node.value)
            dotted = f"{prefix}.{key}" if prefix else key
            marks[dotted] = f"{source}:{key_node.start_mark.line + 1}"
            _compose_marks(value_node, dotted, source, marks)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            dotted = f"{prefix}[{i}]"
            marks[dotted] = f"{source}:{item.start_mark.line + 1}"
            _compose_marks(item, dotted, source, marks)


def load_yaml(path: str | Path) -> tuple[dict[str, Any], Marks]:
    """Read a YAML mapping; return (data, marks). Errors name the file and line."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("config", str(p), f"cannot be read ({exc.strerror})") from None
    if len(text) > MAX_YAML_BYTES:
        raise ConfigError("config", str(p), f"is larger than {MAX_YAML_BYTES} bytes", str(p))
    marks: Marks = {}
    loader = _StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is not None:
            _check_duplicates(node, "", str(p))
        data = loader.construct_document(node) if node is not None else None
    except _Refused as exc:
        raise ConfigError("config", str(p), exc.rule, f"{p}:{exc.line}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{p}:{mark.line + 1}" if mark is not None else str(p)
        raise ConfigError("config", str(p), f"is not valid YAML ({exc})", where) from None
    finally:
        loader.dispose()
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("config", type(data).__name__, "top level must be a mapping", str(p))
    if node is not None:
        _compose_marks(node, "", str(p), marks)
    return data, marks


def apply_overrides(
    data: dict[str, Any], overrides: Sequence[str], marks: Marks | None = None
) -> None:
    """Apply ``key.sub=value`` overrides in place; value is parsed as YAML (``1.5``, ``[1, 2]``)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError("--set", item, "must be key=value (for example law.mu=50)")
        key, _, raw = item.partition("=")
        key = key.strip()
        if not key or any(not part for part in key.split(".")):
            raise ConfigError("--set", item, "key must be a dotted name like law.mu")
        loader = _StrictLoader(raw)
        try:
            vnode = loader.get_single_node()
            value = loader.construct_document(vnode) if vnode is not None else None
        except _Refused as exc:
            raise ConfigError(key, raw, f"--set value: {exc.rule}", "--set") from None
        except yaml.YAMLError as exc:
            raise ConfigError(key, raw, f"--set value is not valid YAML ({exc})") from None
        finally:
            loader.dispose()
        node: dict[str, Any] = data
        parts = key.split(".")
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(key, raw, f"--set: {part} is not a section")
            node = nxt
        node[parts[-1]] = value
        if marks is not None:
            marks[key] = "--set"


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, key: str, marks: Marks) -> Any:
    src = marks.get(key)
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(key, value, f"must be one of {', '.join(map(repr, choices))}", src)
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, key, marks)
            except ConfigError as exc:
                errors.append(exc.rule)
        raise ConfigError(key, value, " or ".join(errors), src)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            raise ConfigError(key, value, f"must be a mapping ({_type_name(tp)})", src)
        return build(tp, value, key, marks)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, value, "must be a number", src)
        if not math.isfinite(float(value)):
            raise ConfigError(key, value, "must be finite", src)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, value, "must be an integer", src)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, value, "must be true or false", src)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, value, "must be a string", src)
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, value, "must be a list", src)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]", marks) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(key, value, f"must be a list of {len(args)} values", src)
        return tuple(
            _convert(a, v, f"{key}[{i}]", marks)
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin in (dict, Mapping):
        kt, vt = get_args(tp)
        if not isinstance(value, Mapping):
            raise ConfigError(key, value, "must be a mapping", src)
        return {
            _convert(kt, k, key, marks): _convert(vt, v, f"{key}.{k}", marks)
            for k, v in value.items()
        }
    raise ConfigError(key, value, f"unsupported field type {tp!r}", src)


def build(
    cls: type[T], mapping: Mapping[str, Any], prefix: str = "", marks: Marks | None = None
) -> T:
    """Build the frozen dataclass ``cls`` from ``mapping``; strict about keys and types."""
    marks = {} if marks is None else marks
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    init_fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    # A trailing underscore (lambda_) is Python's, not the user's: accept "lambda" in YAML.
    aliases = {name.rstrip("_"): name for name in init_fields if name.endswith("_")}
    kwargs: dict[str, Any] = {}
    for raw_key, value in mapping.items():
        key = str(raw_key)
        name = aliases.get(key, key)
        dotted = f"{prefix}.{key}" if prefix else key
        if name not in init_fields:
            known = sorted(set(init_fields) | set(aliases))
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(
                dotted, value, f"unknown key{hint}; known: {', '.join(known)}", marks.get(dotted)
            )
        kwargs[name] = _convert(hints[name], value, dotted, marks)
    for name, f in init_fields.items():
        if (
            name not in kwargs
            and f.default is dataclasses.MISSING
            and f.default_factory is dataclasses.MISSING
        ):
            dotted = f"{prefix}.{name}" if prefix else name
            raise ConfigError(dotted, None, "is required", marks.get(prefix) if prefix else None)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(
            prefix or cls.__name__, dict(mapping), str(exc), marks.get(prefix)
        ) from None


def check_schema_version(
    data: Mapping[str, Any], marks: Marks, expected: int = SCHEMA_VERSION
) -> None:
    v = data.get("schema_version", expected)
    if v != expected:
        raise ConfigError(
            "schema_version",
            v,
            f"this build reads schema_version {expected}",
            marks.get("schema_version"),
        )


def validated_law(law: LawParams, marks: Marks, prefix: str = "law") -> tuple[LawParams, list[str]]:
    """Run ``params.validate``; attach the file:line of the offending key to its error."""
    try:
        warnings = validate(law, prefix)
    except ConfigError as exc:
        raise ConfigError(exc.key, exc.value, exc.rule, marks.get(exc.key, exc.source)) from None
    return law, warnings


@dataclass(frozen=True)
class LawConfig:
    """The guidance config file: ``schema_version`` and the ``law`` section (config/paper.yaml)."""

    schema_version: int = SCHEMA_VERSION
    law: LawParams = field(default_factory=LawParams)


def load_file(cls: type[T], path: str | Path, overrides: Sequence[str] = ()) -> tuple[T, Marks]:
    """Read ``path``, apply ``--set`` overrides, check ``schema_version``, build ``cls`` strictly.
    Returns the object and the key -> ``file:line`` marks (for errors found later)."""
    data, marks = load_yaml(path)
    apply_overrides(data, overrides, marks)
    check_schema_version(data, marks)
    return build(cls, data, "", marks), marks


def load_law_config(path: str | Path, overrides: Sequence[str] = ()) -> tuple[LawConfig, list[str]]:
    """Load, override, build and validate; returns (config, warnings)."""
    cfg, marks = load_file(LawConfig, path, overrides)
    _, warnings = validated_law(cfg.law, marks)
    return cfg, warnings
