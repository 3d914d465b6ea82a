"""One small error hierarchy. Every error names what was wrong (key, value, rule)."""

from __future__ import annotations


class GuidanceError(Exception):
    """Base class of every error raised by fts-guidance."""


class ConfigError(GuidanceError, ValueError):
    """A configuration value is missing, unknown, mistyped or out of range.

    ``key`` is the dotted key (``law.d_r``), ``value`` the offending value, ``rule`` the rule it
    broke, ``source`` the ``file:line`` where it was read, when known.
    """

    def __init__(self, key: str, value: object, rule: str, source: str | None = None) -> None:
        self.key = key
        self.value = value
        self.rule = rule
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key} = {value!r}: {rule}")


class ConfigWarning(UserWarning):
    """A configuration is accepted but breaks a recommendation (for example alpha_2 != 2 alpha_1 - 1)."""
