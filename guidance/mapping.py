"""From the paper's plant to a real autopilot (docs/spec.md section 12), in one place.

The paper's input is an acceleration a_i and its velocity u_i is the air-relative part of
r' = u + w (eq. 1). An autopilot tracks a ground-velocity setpoint with acceleration feed-forward
and rejects wind itself. The mapping used everywhere (service, MAVLink simulator, batch tests):

    velocity setpoint [m/s, fleet NED]      v_sp = u_hat + w_av
    acceleration setpoint [m/s^2, NED]       a_sp = a          (eq. 27)

On the bundled paper plant the acceleration is integrated and the true wind added (eq. 1), and
v_sp is informative only. On a real autopilot w_av ~ 0 and delta_w bounds its velocity-tracking
error, so the observer sees the autopilot's tracking error as the paper's "wind".
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def setpoint_from_state(
    u_hat_mps: F64, accel_mps2: F64, w_av_mps: tuple[float, float]
) -> tuple[F64, F64]:
    """(v_sp, a_sp) in the fleet frame, shapes ``(N, 2)`` (or ``(2,)``), per docs/spec.md section 12."""
    w = np.asarray(w_av_mps, dtype=np.float64)
    return np.asarray(u_hat_mps, np.float64) + w, np.asarray(accel_mps2, np.float64).copy()
