"""The truth plant: Eq. (5) integrated with RK4.

It reuses the numeric core's right-hand side (one copy of the physics) with
the simulator's own parameters, disturbances and integration step, which
is independent of the control rate. ``transition`` is stateless so the
physics can be tested without sockets; ``Plant`` is the thin stateful
wrapper.
"""

from __future__ import annotations

import numpy as np

from companion.core.dynamics import fc_into
from companion.core.jit import njit
from companion.core.params import HeliParams
from companion.core.state import NX


@njit
def rk4_into(x, u, hp, dist, dt, out, k):
    """out = x advanced by one classical Runge-Kutta step of length dt."""
    tmp = k[4]
    fc_into(x, u, hp, dist, k[0])
    for i in range(NX):
        tmp[i] = x[i] + 0.5 * dt * k[0, i]
    fc_into(tmp, u, hp, dist, k[1])
    for i in range(NX):
        tmp[i] = x[i] + 0.5 * dt * k[1, i]
    fc_into(tmp, u, hp, dist, k[2])
    for i in range(NX):
        tmp[i] = x[i] + dt * k[2, i]
    fc_into(tmp, u, hp, dist, k[3])
    for i in range(NX):
        out[i] = x[i] + dt / 6.0 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])


@njit
def integrate_into(x, u, hp, dist, dt, substeps, k):
    """Advance x in place by ``substeps`` RK4 steps of ``dt`` (zero-order hold on u)."""
    nxt = k[5]
    for _ in range(substeps):
        rk4_into(x, u, hp, dist, dt, nxt, k)
        for i in range(NX):
            x[i] = nxt[i]


def transition(
    x: np.ndarray,
    u: np.ndarray,
    params: HeliParams,
    dt: float,
    disturbance: np.ndarray | None = None,
    max_step: float = 0.002,
) -> np.ndarray:
    """State after ``dt`` seconds at constant input u, RK4 with steps <= max_step."""
    substeps = max(1, int(np.ceil(dt / max_step - 1e-9)))
    out = np.array(x, dtype=float)
    dist = np.zeros(6) if disturbance is None else np.asarray(disturbance, dtype=float)
    integrate_into(out, np.asarray(u, dtype=float), params.packed, dist, dt / substeps, substeps, np.empty((6, NX)))
    return out
