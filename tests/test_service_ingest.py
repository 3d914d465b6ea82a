"""Issue 14, deliverable 3: the service's compiled hot paths do what the Python they replace did.

``ingest.offer_batch`` (a tick's neighbour states in one compiled pass) against
``NeighbourTable.offer`` one by one, on streams with every kind of state the gates see: the same
table, rows and counters. ``snapcore.classify`` (the staleness rule, compiled) against
``classify_numpy`` (the numpy reference): the same output, bit for bit."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from guidance.service.ingest import HEAD_DTYPE, gate_vector, offer_batch
from guidance.service.neighbours import Gates, NeighbourTable, StaleRule
from guidance.service.snapcore import classify, classify_numpy
from guidance.wire import KIND_OBSTACLE, KIND_VEHICLE, STATE_STRUCT, NeighbourState

GATES = Gates(clock_skew_s=1.0, vehicle_speed_mps=12.0, obstacle_speed_mps=3.0,
              fence_m=(-500.0, 500.0, -500.0, 500.0), jump_slack_m=2.0, max_rate_hz=100.0,
              max_bodies=12)  # fmt: skip


def test_head_dtype_is_the_wire_struct() -> None:
    assert HEAD_DTYPE.itemsize == STATE_STRUCT.size
    raw = STATE_STRUCT.pack(1, 1, 3, 77, 12.5, -3.25, 4.0, -20.0, 0.5, -0.25)
    h = np.frombuffer(raw, HEAD_DTYPE)[0]
    assert tuple(h.item()) == STATE_STRUCT.unpack(raw)


def _stream(rng: np.random.Generator, n_ticks: int, now0: float) -> list[list[tuple[str, bytes]]]:
    """Ticks of (key id, payload): mostly good updates, and every case offer decides alone."""
    ids = [f"n{j}" for j in range(16)]  # more than max_bodies: evictions
    pos = {vid: rng.uniform(-80, 80, 2) for vid in ids}
    seq = dict.fromkeys(ids, 0)
    ticks = []
    for t in range(n_ticks):
        now = now0 + 0.02 * t
        items: list[tuple[str, bytes]] = []
        for vid in rng.choice(ids, size=int(rng.integers(5, 14)), replace=False):
            seq[vid] += 1
            pos[vid] = pos[vid] + rng.normal(0, 0.1, 2)
            kind = KIND_OBSTACLE if vid == "n3" else KIND_VEHICLE
            stamp, (n, e), vn, ve = now - rng.uniform(0, 0.05), pos[vid], 1.0, -0.5
            case = rng.integers(0, 24)
            key = vid
            if case == 0:
                stamp = now + 5.0  # future
            elif case == 1:
                stamp = now - 5.0  # past
            elif case == 2:
                vn = 30.0  # speed
            elif case == 3:
                n = 900.0  # outside
            elif case == 4:
                n = n + 50.0  # jump
            elif case == 5:
                seq[vid] -= 2  # old (same stamp region, lower seq)
                stamp = now - 1.0
            elif case == 6:
                key = "n0" if vid != "n0" else "n1"  # id mismatch
            elif case == 7:
                vid = key = "me"  # our own
            st = NeighbourState(str(vid), kind, seq.get(str(vid), 1), stamp, float(n), float(e),
                                -20.0, vn, ve)  # fmt: skip
            payload = st.encode()
            if case == 8:
                payload = payload[:10]  # short
            elif case == 9:
                payload = payload[:-1] + b"\xff"  # id not UTF-8
            elif case == 10:
                payload = bytes([2]) + payload[1:]  # schema version
            elif case == 11:
                payload = payload[:12] + struct.pack("<d", math.nan) + payload[20:]  # NaN stamp
            items.append((f"fts/f/state/{key}", payload))
            if case == 12:  # the same id twice in one tick (rate gate, ordering)
                st2 = NeighbourState(str(vid), kind, seq[str(vid)] + 1, stamp + 0.001,
                                     float(n), float(e), -20.0, vn, ve)  # fmt: skip
                seq[str(vid)] += 1
                items.append((f"fts/f/state/{key}", st2.encode()))
        ticks.append(items)
    return ticks


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_offer_batch_is_offer_one_by_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    now0 = 1.7e9
    ticks = _stream(rng, 150, now0)
    one = NeighbourTable("me", 100.0, StaleRule(), None, GATES)
    many = NeighbourTable("me", 100.0, StaleRule(), None, GATES)
    gv = gate_vector(many)
    for t, items in enumerate(ticks):
        now = now0 + 0.02 * t + 0.01
        for key, payload in items:
            one.offer(payload, now, key.rpartition("/")[2])
        offer_batch(many, items, now, gv)
        n = len(one._ids)
        assert many._ids == one._ids and many._rows == one._rows
        np.testing.assert_array_equal(many._data[:n], one._data[:n])
    assert many.counters == one.counters
    for name in ("accepted", "own", "id_mismatch", "rejected", "gate_future", "gate_past",
                 "gate_speed", "gate_outside", "gate_jump", "gate_rate", "old", "evicted"):  # fmt: skip
        assert one.counters[name] > 0, name  # every case was met


def test_classify_is_the_numpy_rule_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    rule = StaleRule(stale_s=0.3, hold_s=2.0, forget_s=60.0, max_speed_mps=20.0)
    for _ in range(300):
        n = int(rng.integers(1, 40))
        now = 1000.0
        raw = np.empty((n, 7))
        raw[:, 0:2] = rng.uniform(-150, 150, (n, 2))
        raw[:, 2:4] = rng.uniform(-5, 5, (n, 2))
        age = rng.choice([0.0, 0.1, 0.5, 1.9, 2.5, 30.0, 70.0], n) + rng.uniform(0, 0.05, n)
        raw[:, 4] = now - age
        raw[:, 5] = now - age * rng.uniform(0.5, 1.0, n)
        raw[:, 6] = rng.integers(0, 100, n)
        if rng.random() < 0.2:
            raw[0, 0:2] = (3.0, 4.0)  # at the own position: d = 0 (no pull direction)
            raw[0, 2:4] = 0.0
        sx, sy = (3.0, 4.0)
        args = (raw, now, sx, sy, rule.stale_s, rule.hold_s, rule.forget_s, rule.max_speed_mps,
                100.0)  # fmt: skip
        a, b = classify(*args), classify_numpy(*args)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_missed_ticks_are_the_periods_without_a_tick() -> None:
    from pathlib import Path

    from guidance.service.config import load_service_config
    from guidance.service.loop import TickLoop
    from guidance.service.streamer import Streamer
    from guidance.testing.fakelink import FakeLink
    from tools.swarm import missed_ticks

    cfg, _ = load_service_config(Path(__file__).resolve().parents[1] / "config/fleet-example.yaml")
    link = FakeLink()
    loop = TickLoop(cfg, "v0", link, None, Streamer(link, 10.0, 1.0, limits=cfg.envelope_limits("v0")),
                    None, lambda: 0.0)  # fmt: skip
    period = 1.0 / cfg.position_hz
    for k in (0, 1, 2, 5, 6, 7):  # periods 3 and 4 without a tick
        loop._count_tick(100.0 + k * period + 0.3 * period)  # (jitter within a period)
    assert loop.counters["ticks"] == 6 and loop.counters["missed_ticks"] == 2
    share = missed_ticks({"v0": {"counters": dict(loop.counters)},
                          "v1": {"counters": {"ticks": 92, "missed_ticks": 0}}, "v2": {}})  # fmt: skip
    assert share["missed_tick_share"] == round(2 / 100, 5)
    assert share["missed_tick_share_max"] == round(2 / 8, 5)
    assert set(share["missed_ticks"]) == {"v0", "v1"}


def test_encode_state_is_the_dataclass_encode() -> None:
    """The service's own state, packed without the dataclass (wire.encode_state), is
    ``NeighbourState.encode``'s bytes, and refuses the same non-finite fields by name."""
    from guidance.wire import WireError, encode_state

    vals: list[float] | tuple[float, ...]
    for kind, vals in ((0, (1.7e9, 3.0, -4.5, -20.0, 0.5, -0.25)), (2, (1.0, 0.0, 0.0, 0.0, 0.0,
                       0.0)), (1, (2.5, 1e300, -1e300, 3.0, 1e30, -1e30))):  # fmt: skip
        st = NeighbourState("v\u00e9", kind, 2**33 + 5, *vals)
        assert encode_state("v\u00e9".encode(), kind, 2**33 + 5, *vals) == st.encode()
    for i, name in enumerate(("stamp_s", "north_m", "east_m", "down_m", "vn_mps", "ve_mps")):
        for bad in (math.nan, math.inf, -math.inf):
            vals = [1.0] * 6
            vals[i] = bad
            with pytest.raises(WireError) as ref:
                NeighbourState("v0", 0, 1, *vals).encode()
            with pytest.raises(WireError) as got:
                encode_state(b"v0", 0, 1, *vals)
            assert got.value.field == ref.value.field == name


def test_offer_batch_through_key_cache_resets(monkeypatch: pytest.MonkeyPatch) -> None:
    """A flood of fresh ids (more keys than the cache keeps, batches longer than a chunk, so the
    cache starts again in the middle of a batch): still ``offer`` one by one, state by state."""
    from guidance.service import ingest

    monkeypatch.setattr(ingest, "MAX_KEYS", 64)
    monkeypatch.setattr(ingest, "CHUNK", 16)
    rng = np.random.default_rng(11)
    now0 = 1.7e9
    gates = Gates(clock_skew_s=1.0, vehicle_speed_mps=12.0, fence_m=(-500.0, 500.0, -500.0, 500.0),
                  jump_slack_m=2.0, max_rate_hz=100.0, max_bodies=40)  # fmt: skip
    one = NeighbourTable("me", 100.0, StaleRule(), None, gates)
    many = NeighbourTable("me", 100.0, StaleRule(), None, gates)
    gv = gate_vector(many)
    for t in range(40):
        now = now0 + 0.02 * t
        items = []
        for _ in range(int(rng.integers(10, 60))):
            j = int(rng.integers(0, 300))  # fresh ids and known ones, repeated keys
            key_id = f"n{j}" if rng.random() > 0.05 else f"n{j + 1}"  # some mismatches
            st = NeighbourState(f"n{j}", KIND_VEHICLE, t + 1, now - 0.01, float(j % 50),
                                float(j // 50), -20.0, 0.5, 0.0)  # fmt: skip
            items.append((f"fts/f/state/{key_id}", st.encode()))
        for key, payload in items:
            one.offer(payload, now + 0.005, key.rpartition("/")[2])
        offer_batch(many, items, now + 0.005, gv)
        n = len(one._ids)
        assert many._ids == one._ids and many._rows == one._rows
        np.testing.assert_array_equal(many._data[:n], one._data[:n])
    assert many.counters == one.counters
    assert one.counters["evicted"] > 0 and one.counters["id_mismatch"] > 0
    assert many.ingest_cache.epoch > 0  # type: ignore[attr-defined]  # (it did start again)
