"""Liveness beyond the paper (issue 10 item 4, decision D21): no-progress detection and escape.

The paper's Remark 7 leaves livelock and herding open, and the blended field (6) has stable
zeros (D16, D17) where an agent stalls for good while the speed law keeps it safe. This module
watches each agent's distance to its goal and, when it has not improved for a window while no
resting neighbour blocks the goal, hands the law a *rotated goal* (a temporary sub-goal) for a
while. It only changes the goal the law is given: the direction and speed still come from eqs.
(3)-(7), (39)-(41), and the safety layer (the speed law and the D18 barrier filter, which see
the true neighbours) decides every setpoint, so the manoeuvre never weakens it.

Compiled interface (arrays only; callable from another ``@njit`` loop)::

    liveness_step(carr, r_hat, goal, nbr_pos, nbr_vel, nbr_mask, t_s, dt_s, state, o_goal)

- ``carr``: the law's constants record array (``Law.c_array`` / ``guidance.constants``);
- ``r_hat`` (N, 2) estimated positions, ``goal`` (N, 2) the true goals [m, fleet frame];
- ``nbr_pos`` (N, K, 2), ``nbr_vel`` (N, K, 2), ``nbr_mask`` (N, K): the neighbour slots exactly
  as the law gets them (sensed positions [m] and ground velocities [m/s]); non-finite slots are
  ignored here (the law's D8 brake handles them);
- ``t_s`` the tick's time [s] (any origin, increasing), ``dt_s`` the time since the last call;
- ``state`` (N, W) float64, in/out, W = ``STATE_WIDTH``, created by ``initial_state(n)``;
- ``o_goal`` (N, 2) out: the goal to feed the law this tick (= ``goal`` unless escaping).

State columns (``state[i, COL]``):

- ``BEST_M``: smallest distance to the goal in this episode (inf: none yet);
- ``T_BEST_S``: time of the last new best (or of the last reset of the window);
- ``STALLED``: 1.0 once the best has not improved by ``liveness_progress_m`` for
  ``liveness_window_s`` (and nothing blocks the goal); back to 0.0 at the next new best;
- ``STALL_TIME_S``: total time spent stalled [s] (cumulative over episodes);
- ``ESCAPE_UNTIL_S``: end of the current escape (-inf: not escaping);
- ``ESCAPE_SIDE``: +1 / -1, sense of the current escape's rotation (0: none yet);
- ``ESCAPES``: escapes started (cumulative);
- ``BLOCKED``: 1.0 if a resting neighbour sits at the goal this tick, 2.0 if a neighbour in
  range moves (traffic); either way no stall is counted and an escape under way ends;
- ``GOAL_X``, ``GOAL_Y``: the goal of this episode (a new goal starts a new episode);
- ``RUN_ESCAPES``: escapes since the last new best (sets the side and the length of the next).

Rules per agent (each tick): within ``liveness_progress_m`` of the goal, or ``liveness`` off, or
non-finite input: no detection, ``o_goal = goal``, the episode resets. A new best (closer by
``liveness_progress_m`` than the last best) clears ``STALLED`` and restarts the window. A
neighbour with sensed speed <= ``liveness_rest_mps`` within ``liveness_block_m`` of the goal
blocks it: the window restarts (waiting for an occupied goal is not a stall); so does any
neighbour in range moving faster than that (traffic: the paper's law is resolving a live
encounter, and an escape there only delays it or hands the agent to a herding body). When the window
runs out: ``STALLED`` = 1 and an escape starts for ``liveness_escape_s``: the goal direction is
rotated by ``liveness_escape_rad`` about the agent, o_goal = r_hat + R(side theta)(goal - r_hat)
(same distance, so the nominal speed of eq. 14a is unchanged), the side away from the
neighbours' mean bearing (ties: alternating with the escape count). When it ends the true goal
returns and a new window starts; no new best by then: another escape, on the other side and
twice as long (up to 8 x ``liveness_escape_s``).

Pure: numpy, numba, math.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .constants import ConstantsArray, ConstantsLike, constants_of, load_constants
from .neighbours import hypot_le

if TYPE_CHECKING:  # the type only (guidance.law does not import this module)
    from .law import Neighbours

F64 = NDArray[np.float64]

BEST_M = 0
T_BEST_S = 1
STALLED = 2
STALL_TIME_S = 3
ESCAPE_UNTIL_S = 4
ESCAPE_SIDE = 5
ESCAPES = 6
BLOCKED = 7
GOAL_X = 8
GOAL_Y = 9
RUN_ESCAPES = 10
STATE_WIDTH = 11


def initial_state(n: int) -> F64:
    """The liveness state of ``n`` agents before their first tick."""
    s = np.zeros((n, STATE_WIDTH))
    s[:, BEST_M] = math.inf
    s[:, ESCAPE_UNTIL_S] = -math.inf
    s[:, GOAL_X] = math.nan  # no episode yet
    s[:, GOAL_Y] = math.nan
    return s


@njit(cache=True)
def _reset_episode(state: F64, i: int, gx: float, gy: float, dist: float, t_s: float) -> None:
    state[i, BEST_M] = dist
    state[i, T_BEST_S] = t_s
    state[i, STALLED] = 0.0
    state[i, ESCAPE_UNTIL_S] = -math.inf
    state[i, ESCAPE_SIDE] = 0.0
    state[i, BLOCKED] = 0.0
    state[i, RUN_ESCAPES] = 0.0
    state[i, GOAL_X] = gx
    state[i, GOAL_Y] = gy


@njit(cache=True)
def liveness_step(
    carr: ConstantsArray,
    r_hat: F64,
    goal: F64,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: NDArray[np.bool_],
    t_s: float,
    dt_s: float,
    state: F64,
    o_goal: F64,
) -> None:
    """One tick of no-progress detection and escape for N agents (see the module docstring)."""
    liveness_rows(
        carr, r_hat, goal, nbr_pos, nbr_vel, nbr_mask, t_s, dt_s, state, o_goal, 0,
        r_hat.shape[0],
    )  # fmt: skip


@njit(cache=True)
def liveness_rows(
    carr: ConstantsArray, r_hat: F64, goal: F64, nbr_pos: F64, nbr_vel: F64,
    nbr_mask: NDArray[np.bool_], t_s: float, dt_s: float, state: F64, o_goal: F64, i0: int,
    i1: int,
) -> None:  # fmt: skip
    """``liveness_step`` for agents i0 .. i1-1 (the batch tick's blocks)."""
    c = load_constants(carr[0])
    K = nbr_pos.shape[1]
    for i in range(i0, i1):
        rx, ry = r_hat[i, 0], r_hat[i, 1]
        gx, gy = goal[i, 0], goal[i, 1]
        o_goal[i, 0] = gx
        o_goal[i, 1] = gy
        if not (
            math.isfinite(rx) and math.isfinite(ry) and math.isfinite(gx) and math.isfinite(gy)
        ):
            continue  # the law brakes (D8); the episode is left as it was
        dx, dy = gx - rx, gy - ry
        dist = math.sqrt(dx * dx + dy * dy)
        if (
            not c.liveness
            or dist <= c.liveness_progress_m
            or gx != state[i, GOAL_X]
            or gy != state[i, GOAL_Y]
        ):
            _reset_episode(state, i, gx, gy, dist, t_s)
            continue
        if state[i, STALLED] > 0.0 and dt_s > 0.0:
            state[i, STALL_TIME_S] += dt_s
        if dist < state[i, BEST_M] - c.liveness_progress_m:
            # progress: a new best; an escape under way ends (the agent is moving again)
            state[i, BEST_M] = dist
            state[i, T_BEST_S] = t_s
            state[i, STALLED] = 0.0
            state[i, ESCAPE_UNTIL_S] = -math.inf
            state[i, ESCAPE_SIDE] = 0.0
            state[i, RUN_ESCAPES] = 0.0
        # a resting neighbour at the goal blocks it: waiting is not a stall
        blocked = False
        traffic = False
        mx, my = 0.0, 0.0  # sum of unit bearings to the neighbours in range
        for k in range(K):
            if not nbr_mask[i, k]:
                continue
            px, py = nbr_pos[i, k, 0], nbr_pos[i, k, 1]
            vx, vy = nbr_vel[i, k, 0], nbr_vel[i, k, 1]
            if not (
                math.isfinite(px) and math.isfinite(py) and math.isfinite(vx) and math.isfinite(vy)
            ):
                continue
            resting = hypot_le(vx, vy, c.liveness_rest_mps)  # exactly math.hypot(...) <= ...
            if resting and hypot_le(px - gx, py - gy, c.liveness_block_m):
                blocked = True
            bx, by = px - rx, py - ry
            d = math.sqrt(bx * bx + by * by)
            if d <= c.R_c and not resting:
                traffic = True
            if 1e-9 < d <= c.R_c:
                mx += bx / d
                my += by / d
        state[i, BLOCKED] = 1.0 if blocked else (2.0 if traffic else 0.0)
        if blocked or traffic:
            state[i, T_BEST_S] = t_s
            state[i, STALLED] = 0.0
            state[i, ESCAPE_UNTIL_S] = -math.inf
            continue
        escaping = t_s < state[i, ESCAPE_UNTIL_S]
        if not escaping and t_s - state[i, T_BEST_S] >= c.liveness_window_s:
            # no progress for a window: stalled; start an escape
            state[i, STALLED] = 1.0
            state[i, ESCAPES] += 1.0
            run = state[i, RUN_ESCAPES]
            length = c.liveness_escape_s * min(2.0**run, 8.0)
            state[i, RUN_ESCAPES] = run + 1.0
            state[i, ESCAPE_UNTIL_S] = t_s + length
            state[i, T_BEST_S] = t_s + length  # the next window starts after it
            th = c.liveness_escape_rad
            ux, uy = dx / dist, dy / dist
            # the two candidate directions R(+-th) u; prefer the one away from the neighbours
            ax = math.cos(th) * ux - math.sin(th) * uy
            ay = math.sin(th) * ux + math.cos(th) * uy
            bx = math.cos(th) * ux + math.sin(th) * uy
            by = -math.sin(th) * ux + math.cos(th) * uy
            pa, pb = ax * mx + ay * my, bx * mx + by * my
            prev = state[i, ESCAPE_SIDE]
            if prev != 0.0:
                side = -prev  # the last escape did not bring a new best: the other side
            elif abs(pa - pb) > 1e-6:
                side = 1.0 if pa < pb else -1.0
            else:
                side = 1.0 if int(state[i, ESCAPES]) % 2 == 1 else -1.0
            state[i, ESCAPE_SIDE] = side
            escaping = True
        if escaping:
            th = state[i, ESCAPE_SIDE] * c.liveness_escape_rad
            cs, sn = math.cos(th), math.sin(th)
            o_goal[i, 0] = rx + cs * dx - sn * dy
            o_goal[i, 1] = ry + sn * dx + cs * dy


class Liveness:
    """Per-vehicle (or per-fleet) holder of the liveness state, for Python callers (the batch
    simulator's loop, the service's tick): ``goal(...)`` runs ``liveness_step`` and returns the
    goal to hand the law; ``stalled`` / ``stall_time_s`` / ``escapes`` read the state."""

    def __init__(self, constants: ConstantsLike, n: int) -> None:
        self.carr = constants_of(constants)
        self.state = initial_state(n)
        self._o_goal = np.zeros((n, 2))

    def reset(self) -> None:
        self.state[...] = initial_state(self.state.shape[0])

    def goal(
        self,
        r_hat_m: F64,
        goal_m: F64,
        nbr_pos_m: F64,
        nbr_vel_mps: F64,
        nbr_mask: NDArray[np.bool_],
        t_s: float,
        dt_s: float,
    ) -> F64:
        liveness_step(
            self.carr,
            np.ascontiguousarray(r_hat_m, dtype=np.float64),
            np.ascontiguousarray(goal_m, dtype=np.float64),
            np.ascontiguousarray(nbr_pos_m, dtype=np.float64),
            np.ascontiguousarray(nbr_vel_mps, dtype=np.float64),
            np.ascontiguousarray(nbr_mask, dtype=np.bool_),
            float(t_s),
            float(dt_s),
            self.state,
            self._o_goal,
        )
        return self._o_goal.copy()

    def goal_for(
        self,
        active: bool,
        r_hat_m: F64,
        goal_m: F64,
        neighbours: Neighbours,
        t_s: float,
        dt_s: float,
    ) -> F64:
        """The service's call: ``goal`` with the neighbours the law sees; not ``active`` (not
        commanding, braking, observer restarted): the episode resets and the goal is returned
        as given (a stall is counted only while the law flies the vehicle)."""
        if not active:
            keep = self.state[:, STALL_TIME_S].copy(), self.state[:, ESCAPES].copy()
            self.reset()
            self.state[:, STALL_TIME_S], self.state[:, ESCAPES] = keep
            return np.asarray(goal_m, dtype=np.float64)
        return self.goal(
            r_hat_m, goal_m, neighbours.pos_m, neighbours.vel_mps, neighbours.mask, t_s, dt_s
        )

    @property
    def stalled(self) -> NDArray[np.bool_]:
        return np.asarray(self.state[:, STALLED] > 0.0)

    @property
    def stall_time_s(self) -> F64:
        return np.asarray(self.state[:, STALL_TIME_S].copy())

    @property
    def escapes(self) -> NDArray[np.int64]:
        return np.asarray(self.state[:, ESCAPES], dtype=np.int64)
