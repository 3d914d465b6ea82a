"""Leaving the fleet cleanly (issue 13.7): a vehicle its service handed to the autopilot's hold
says so (``wire.KIND_HELD``: its position, stationary); a neighbour keeps avoiding it without
braking, however long it is silent. Only an unexplained silence ages into the brake rule."""

from __future__ import annotations

import math

import pytest

from guidance.service.loop import HELD_SPEED_MPS
from guidance.service.neighbours import NeighbourTable, StaleRule
from guidance.wire import KIND_HELD, KIND_VEHICLE, NeighbourState, WireError

RULE = StaleRule(stale_s=0.3, hold_s=2.0, forget_s=60.0, max_speed_mps=10.0)


def _st(kind: int, t: float, n: float, vn: float = 0.0, seq: int = 1) -> bytes:
    return NeighbourState("v1", kind, seq, t, n, 0.0, -5.0, vn, 0.0).encode()


def test_held_kind_round_trips_and_unknown_kinds_are_refused() -> None:
    st = NeighbourState("v1", KIND_HELD, 3, 10.0, 1.0, 2.0, -5.0, 0.0, 0.0)
    assert NeighbourState.decode(st.encode()) == st
    raw = bytearray(st.encode())
    raw[1] = 3
    with pytest.raises(WireError, match="kind"):
        NeighbourState.decode(bytes(raw))


def test_a_silent_vehicle_brakes_its_neighbour_a_held_one_does_not() -> None:
    """The same last position 8 m away, then 30 s of silence: as a vehicle it is lost and
    possibly within R_c (brake); as held it stays where it said, in range, never lost."""
    silent, held = NeighbourTable("me", 10.0, RULE), NeighbourTable("me", 10.0, RULE)
    silent.offer(_st(KIND_VEHICLE, 0.0, 8.0), 0.0)
    held.offer(_st(KIND_VEHICLE, 0.0, 8.0, vn=0.3), 0.0)
    held.offer(_st(KIND_HELD, 0.02, 8.0, vn=0.3, seq=2), 0.02)  # velocity zeroed on receipt
    for now in (1.0, 2.5, 30.0, 600.0):
        s = silent.snapshot((0.0, 0.0), now)
        h = held.snapshot((0.0, 0.0), now)
        assert h.lost_near == () and h.ids == ("v1",) and math.isclose(h.nearest_m, 8.0)
        assert h.neighbours.vel_mps[0, 0, 0] == 0.0  # stationary: never extrapolated
        if now > RULE.hold_s and now <= RULE.forget_s:
            assert s.lost_near == ("v1",)  # the silence rule: brake
    assert silent.counters["forgotten"] == 1 and held.counters.get("forgotten", 0) == 0
    assert held.counters["held"] == 1


def test_a_newer_normal_state_ends_the_hold() -> None:
    """The service re-engaged (or restarted): its states age and extrapolate again."""
    tb = NeighbourTable("me", 10.0, RULE)
    tb.offer(_st(KIND_HELD, 0.0, 8.0), 0.0)
    tb.offer(_st(KIND_VEHICLE, 100.0, 8.0, vn=1.0, seq=1), 100.0)  # restarted: seq from 1
    snap = tb.snapshot((0.0, 0.0), 105.0)
    assert snap.lost_near == ("v1",)  # silent again, as a vehicle: the brake rule applies


def test_held_speed_is_a_hover() -> None:
    assert 0.0 < HELD_SPEED_MPS <= 1.0


def test_an_unreliable_own_position_is_never_announced_as_held() -> None:
    """Held states are published only while parked, slow and with a trusted own position."""
    from pathlib import Path

    from guidance.service.config import load_service_config
    from guidance.service.controller import TickResult
    from guidance.service.link import BRAKE
    from guidance.service.loop import TickLoop
    from guidance.service.streamer import Streamer
    from guidance.testing.fakelink import FakeLink
    from guidance.testing.memorybus import MemoryBus, MemoryHub

    cfg, _ = load_service_config(Path(__file__).resolve().parents[1] / "config" /
                                 "fleet-example.yaml", ["records.dir=''"])  # fmt: skip
    link, bus = FakeLink(), MemoryBus(MemoryHub())
    streamer = Streamer(link, 25.0, 0.25, 1.0, lambda: 0.0, limits=cfg.envelope_limits("v0"))
    loop = TickLoop(cfg, "v0", link, bus, streamer, None, lambda: 100.0)
    loop.parked = lambda: True
    r = TickResult(0.0, (1.0, 2.0), -5.0, (1.0, 2.0), (0.0, 0.0), (0.1, 0.0), (0.0, 0.0),
                   (0.0, 0.0), (0.0, 0.0), BRAKE, 0, 0, 99.0, 0.02)  # fmt: skip

    def kind() -> int:
        loop._publish_state(r)
        return NeighbourState.decode(bus.published[-1][1]).kind

    assert kind() == KIND_HELD
    loop.flags.add("position_unreliable")
    assert kind() == KIND_VEHICLE and loop.held_published == 0
    loop.flags.discard("position_unreliable")
    loop.parked = lambda: False
    assert kind() == KIND_VEHICLE
