"""Golden inputs and outputs of the law (``Law.__call__``) and the observer (``observer_step``).

Recorded once from the kernel as it was before it was split into named steps (issue 9), and kept
so that every later change to the kernels' structure is held to the same numbers (bit-identical
is expected; the test allows 1e-12). Inputs are seeded random batches plus the edge cases of
docs/decisions.md: at the goal (D6), coincident neighbour (D7), NaN / inf in own state and in a
neighbour slot (D8), r_ji . n_i ~ 0 (D4), a neighbour at R_c and at d_s / d_r (D10), |F| = 0
(D5), saturations (D1), and multi-tick runs through the derivative filter (D2) including
dt <= 0 and non-finite dt.

Regenerate (only when a change of behaviour is intended, and say so in the commit):
``.venv/bin/python -m tests.law_golden``. The inputs are stored with the outputs, so the test
does not depend on this file's random streams.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from guidance.law import ControlMemory, Neighbours, make_law
from guidance.observer import observer_step
from guidance.params import LawParams, bump_coefficients

PATH = Path(__file__).resolve().parent / "data" / "law_golden.npz"

# Parameter sets: the paper's (eq. 39), the cooperative option (eq. 24), and a small, stiff set
# (R_c = 10 m, low saturations) so that the saturations and the den floor act often.
PARAM_SETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "eq24": {"speed_law": "eq24"},
    "small": {
        "d_m": 1.0,
        "d_s": 3.0,
        "d_r": 4.0,
        "R_c": 10.0,
        "speed_max": 4.0,
        "velocity_max": 6.0,
        "accel_max": 5.0,
        "udot_max": 3.0,
        "den_floor": 0.5,
        "w_av": (0.7, -0.4),
    },
}
# The golden outputs are the paper's law as recorded before the product's additions (issue 10):
# the safety filter (D18) and the closing-speed deadband (D19) off.
PAPER_LAW: dict[str, Any] = {"safety_filter": False, "closing_deadband_mps": 0.0}
OUT_FIELDS = (
    "speed_mps",
    "direction",
    "u_id_mps",
    "u_id_dot_mps2",
    "accel_mps2",
    "flags",
    "nearest_m",
    "in_range",
)
N_TICKS = 4
DTS = (0.02, 0.02, 0.0, math.nan)  # per tick: D2's derivative path, then dt <= 0, non-finite dt


def _sigma(d: float, p: LawParams) -> float:
    a, b, c, dd = bump_coefficients(p.d_r, p.R_c)
    if d < p.d_r:
        return 1.0
    if d > p.R_c:
        return 0.0
    return ((a * d + b) * d + c) * d + dd


def _unit(ang: float) -> np.ndarray:
    return np.array([math.cos(ang), math.sin(ang)])


def _edge_rows(p: LawParams, k: int) -> list[dict[str, Any]]:
    """One agent per row: r, u, e, goal (2,), pos, vel (k, 2), mask (k,)."""
    rows: list[dict[str, Any]] = []
    far = 1e6  # invalid / unused slot position

    def row(r, goal, nb=(), u=(0.0, 0.0), e=(0.0, 0.0), invalid_garbage=False):
        pos = np.full((k, 2), far)
        vel = np.zeros((k, 2))
        mask = np.zeros(k, bool)
        for s, (pp, vv) in enumerate(nb):
            pos[s], vel[s], mask[s] = pp, vv, True
        if invalid_garbage and len(nb) < k:
            pos[len(nb)] = (math.nan, math.inf)
            vel[len(nb)] = (math.nan, -math.inf)
        rows.append(
            {
                "r": np.asarray(r, float),
                "u": np.asarray(u, float),
                "e": np.asarray(e, float),
                "goal": np.asarray(goal, float),
                "pos": pos,
                "vel": vel,
                "mask": mask,
            }
        )

    o = (0.0, 0.0)
    g = (300.0, 400.0)
    # free flight, far and near the goal (both branches of eq. 14a, R_1)
    row(o, g)
    row(o, (0.2, 0.1))
    row(o, (0.4017, 0.0))
    # at the goal (D6): exactly, within goal_eps, with a neighbour in range
    row((5.0, 5.0), (5.0, 5.0))
    row((5.0, 5.0), (5.0 + 1e-7, 5.0))
    row((5.0, 5.0), (5.0, 5.0), [((5.0 + 0.5 * p.R_c, 5.0), (1.0, 0.0))])
    # coincident neighbour (D7): d = 0, d < coincident_eps, at the goal too
    row(o, g, [(o, (0.0, 0.0))])
    row(o, g, [((1e-7, 0.0), (1.0, 1.0))])
    row(o, o, [(o, (0.0, 0.0))])
    # non-finite own state (D8), each input in turn
    for field in ("r", "u", "e", "goal"):
        for bad in (math.nan, math.inf, -math.inf):
            vals = {"r": o, "u": (1.0, -1.0), "e": (0.1, 0.2), "goal": g}
            vals[field] = (bad, 0.0)
            row(vals["r"], vals["goal"], [((20.0, 0.0), (0.0, 0.0))], u=vals["u"], e=vals["e"])
    # non-finite valid neighbour slot: brake, not dropped (D8); garbage in an invalid slot: ignored
    row(o, g, [((math.nan, 0.0), (0.0, 0.0))], u=(2.0, 1.0))
    row(o, g, [((20.0, 0.0), (math.inf, 0.0))], u=(2.0, 1.0))
    row(o, g, [((20.0, 0.0), (0.0, 0.0))], invalid_garbage=True)
    # r_ji . n_i ~ 0 (D4): the blended field exactly perpendicular to r_ji (test_den_zero_is_floored)
    for d in (0.5 * (p.d_r + p.R_c) + 0.1 * (p.R_c - p.d_r), 0.9 * p.R_c):
        sig = _sigma(d, p)
        if 0.0 < sig < 0.5:
            phi = math.acos(sig / (1.0 - sig))
            row(o, (500.0, 0.0), [((d * math.cos(phi), d * math.sin(phi)), (-3.0, 0.0))])
            row(o, (500.0, 0.0), [((d * math.cos(phi), -d * math.sin(phi)), (3.0, 1.0))])
    # |F| = 0 (D5): one neighbour straight ahead where sigma = 1/2 (Fig. 1)
    row(o, (300.0, 0.0), [((0.5 * (p.d_r + p.R_c), 0.0), (0.0, 0.0))])
    row(o, (300.0, 0.0), [((0.5 * (p.d_r + p.R_c), 0.0), (0.0, 0.0))], e=(0.01, 0.0))
    # neighbour at R_c (D10), just beyond, at d_s, at d_r; closing and opening
    for d in (p.R_c, p.R_c + 1e-9, p.R_c - 1e-9, p.d_s, p.d_r, 0.5 * p.d_s):
        for vj in ((-2.0, 0.0), (2.0, 0.5)):
            row(o, (0.0, 500.0), [((-d, 0.0), vj)])
            row(o, (500.0, 0.0), [((d, 0.0), vj)])
    # saturations (D1): speed (fast closing neighbour), velocity and accel (large e, u_hat)
    row(o, (200.0, 0.0), [((0.2 * p.R_c, 1.0), (-30.0, 0.0))])
    row(o, (200.0, 0.0), [((0.2 * p.R_c, 1.0), (30.0, 0.0))])
    row(o, (200.0, 0.0), e=(400.0, 0.0), u=(-30.0, 0.0))
    row(o, (200.0, 0.0), e=(1e-300, 0.0), u=(1e3, -1e3))
    # several neighbours: inside d_s, between d_s and R_c, beyond; mixed closing
    ring = [
        ((0.8 * p.d_s, 0.3), (-1.0, 0.0)),
        ((0.0, 1.2 * p.d_s), (0.0, -4.0)),
        ((-0.7 * p.R_c, 0.7 * p.R_c), (3.0, 3.0)),
        ((2.0 * p.R_c, 0.0), (0.0, 0.0)),
    ]
    row(o, g, ring[:k], u=(1.0, 2.0), e=(0.3, -0.4))
    return rows


def _random_batch(p: LawParams, rng: np.random.Generator, n: int, k: int) -> dict[str, Any]:
    r = rng.uniform(-200.0, 200.0, (n, 2))
    gd = 10.0 ** rng.uniform(-8.0, 3.0, n)
    goal = r + gd[:, None] * np.stack([np.cos(a := rng.uniform(0, 2 * np.pi, n)), np.sin(a)], 1)
    nd = rng.uniform(0.0, 1.3 * p.R_c, (n, k))
    na = rng.uniform(0, 2 * np.pi, (n, k))
    pos = r[:, None, :] + nd[..., None] * np.stack([np.cos(na), np.sin(na)], -1)
    vel = rng.uniform(-8.0, 8.0, (n, k, 2))
    mask = rng.uniform(size=(n, k)) < 0.8
    pos[~mask] = rng.uniform(-1e3, 1e3, (int((~mask).sum()), 2))
    em = 10.0 ** rng.uniform(-6.0, 1.5, n)
    e = em[:, None] * np.stack([np.cos(b := rng.uniform(0, 2 * np.pi, n)), np.sin(b)], 1)
    u = rng.uniform(-10.0, 10.0, (n, 2))
    return {"r": r, "u": u, "e": e, "goal": goal, "pos": pos, "vel": vel, "mask": mask}


def inputs(p: LawParams, seed: int) -> dict[str, np.ndarray]:
    """Batch inputs for one parameter set: (N, 2) states, (N, K, 2) neighbours, per-tick drift."""
    rng = np.random.default_rng(seed)
    k = 6
    edge = _edge_rows(p, k)
    batch = _random_batch(p, rng, 120, k)
    out: dict[str, np.ndarray] = {}
    for key in ("r", "u", "e", "goal", "pos", "vel", "mask"):
        out[key] = np.concatenate([np.stack([row[key] for row in edge]), batch[key]])
    n = out["r"].shape[0]
    # per tick, the agents and neighbours move a little so that u_hat_id changes between ticks
    out["drift"] = rng.uniform(-0.5, 0.5, (N_TICKS, n, 2))
    return out


def evaluate(p: LawParams, inp: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Run the law for N_TICKS ticks (memory carried) and the observer on the same arrays."""
    law = make_law(p)
    n = inp["r"].shape[0]
    mem = ControlMemory.initial(n)
    res: dict[str, list[np.ndarray]] = {}
    for t in range(N_TICKS):
        shift = inp["drift"][t]
        r = inp["r"] + t * shift
        nb = Neighbours(inp["pos"] + t * shift[:, None, :] * 0.5, inp["vel"], inp["mask"])
        out, mem = law(r, inp["u"] + t * shift, inp["e"], inp["goal"], nb, DTS[t], mem)
        for f in OUT_FIELDS:
            res.setdefault(f, []).append(np.array(getattr(out, f)))
        res.setdefault("mem_u_id_prev", []).append(np.array(mem.u_id_prev))
        res.setdefault("mem_u_id_dot", []).append(np.array(mem.u_id_dot))
        res.setdefault("mem_has_prev", []).append(np.array(mem.has_prev))
    # observer (eq. 18, D9): the same states as (r_hat, u_hat, e), a from the last tick, and dt
    # including 0, < 0, non-finite and a long gap (the k_3 cap acts)
    a = res["accel_mps2"][1]
    for name, dt in (("obs_dt0", 0.02), ("obs_dt1", 5.0), ("obs_dt2", 1e-6)):
        rr, uu = observer_step(law, inp["r"], inp["u"], inp["e"], a, dt)
        res[name + "_r"], res[name + "_u"] = [rr], [uu]
    for name, dt in (("obs_zero", 0.0), ("obs_neg", -1.0), ("obs_nan", math.nan)):
        rr, uu = observer_step(law, inp["r"], inp["u"], inp["e"], a, dt)
        res[name + "_r"], res[name + "_u"] = [rr], [uu]
    return {key: np.stack(v) for key, v in res.items()}


def build() -> dict[str, np.ndarray]:
    data: dict[str, np.ndarray] = {}
    for seed, (name, kw) in enumerate(PARAM_SETS.items()):
        p = LawParams(**kw, **PAPER_LAW)
        inp = inputs(p, 1000 + seed)
        for key, v in inp.items():
            data[f"{name}/in/{key}"] = v
        for key, v in evaluate(p, inp).items():
            data[f"{name}/out/{key}"] = v
    return data


def recorded(name: str) -> tuple[LawParams, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(params, inputs, outputs) stored for one parameter set."""
    with np.load(PATH) as z:
        inp = {k.split("/")[-1]: z[k] for k in z.files if k.startswith(f"{name}/in/")}
        out = {k.split("/")[-1]: z[k] for k in z.files if k.startswith(f"{name}/out/")}
    return LawParams(**PARAM_SETS[name], **PAPER_LAW), inp, out


def assert_matches(got: dict[str, np.ndarray], want: dict[str, np.ndarray], prefix: str) -> None:
    """Every stored output whose key starts with prefix: floats within 1e-12 (NaN and inf at the
    same places), integers and booleans equal."""
    keys = [k for k in want if k.startswith(prefix)]
    assert keys
    for key in keys:
        g, w = got[key], want[key]
        assert g.shape == w.shape and g.dtype == w.dtype, key
        if w.dtype.kind == "f":
            np.testing.assert_allclose(g, w, rtol=0.0, atol=1e-12, equal_nan=True, err_msg=key)
        else:
            np.testing.assert_array_equal(g, w, err_msg=key)


def main() -> None:
    PATH.parent.mkdir(exist_ok=True)
    np.savez_compressed(PATH, **build())  # type: ignore[arg-type]
    print(f"wrote {PATH}")


if __name__ == "__main__":
    main()
