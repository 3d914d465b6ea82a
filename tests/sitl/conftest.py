"""Real SITL in the test suite (issue 13): PX4 SIH and ArduCopter SITL fly real fts-guidance
processes. The firmware is found through ``FTS_PX4_SITL`` / ``FTS_ARDUPILOT_SITL`` (paths to the
launch scripts ``px4-sitl`` / ``arducopter-sitl``: ``SCRIPT INSTANCE LAT LON WORKDIR``, one
instance in the foreground); without them every test here is skipped with the reason. The
Makefile points them at ``../shared/sitl/`` when that exists. README 'SITL tests'.

Every test of a module shares that module's instances (booted once, in parallel); each test
says which state it starts from. Assertions come from the autopilots' own truth (harness.Truth).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from .harness import sitl_script, skip_reason

# The law at the scale a real multirotor flies in a minute (fleet config `law:`). Every rule of
# guidance.params.validate holds, and the Thm 5 bound: r_e (eq. 36) with |u_ide(0)| <= 6 m/s
# (a hovering start, k_1 = 5) is 2.39 m, d_m + r_e + delta_e + eps_s = 10.39 <= d_s = 12;
# R_c = 26 > 2 d_s; goals >= 2 R_c = 52 m apart (docs/decisions.md D16) on a 40 m ring (3: 69 m,
# 4: 57 m). delta_e = 4 m covers the observer error measured on PX4 SIH (1.6-3.1 m before the
# measured velocity entered the observer, 0.6-1.6 m since; ArduCopter 12-16 m before, 0.2-0.4 m
# since: docs/decisions.md A3).
LAW: dict[str, Any] = {
    "d_m": 3.0, "eps_s": 1.0, "delta_e": 4.0, "d_s": 12.0, "R_c": 26.0, "d_r": 13.0,
    "Delta_e": 0.8824, "k_1": 5.0, "speed_max": 8.0, "velocity_max": 10.0, "accel_max": 6.0,
    "u_ide0_max": 6.0, "w_av": [0.0, 0.0], "delta_w": 0.5,
}  # fmt: skip
RING_M = 40.0  # homes on a ring about the fleet origin, goals opposite (through the centre)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "sitl: real PX4 / ArduCopter SITL (FTS_PX4_SITL, FTS_ARDUPILOT_SITL)"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.sitl)
            item.add_marker(pytest.mark.slow)


def require(*kinds: str) -> None:
    """Skip (with the reason) unless every named firmware's launch script is there."""
    for k in kinds:
        if sitl_script(k) is None:
            pytest.skip(skip_reason(k))
