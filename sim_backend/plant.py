"""The truth plant: Eq. (5) integrated with RK4.

It reuses the numeric core's right-hand side (one copy of the physics) with
the simulator's own parameters, disturbances and integration step, which
is independent of the control rate. ``transition`` is stateless so the
physics can be tested without sockets; ``Plant`` is the thin stateful
wrapper.
"""

from __future__ import annotations

import math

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


@njit
def step_into(x, u, hp, dist, dt, substeps, ground_down, k):
    """Advance x in place by dt (``substeps`` RK4 steps, zero-order hold on u)
    with the ground at NED z = ``ground_down``; returns True if on the ground.

    Nothing goes below the ground: a helicopter that reaches it stops there
    (no bounce), level on its skids with its heading kept, until its thrust
    lifts it again (the next step's rates then point up).
    """
    h = dt / substeps
    nxt = k[5]
    on_ground = False
    for _ in range(substeps):
        rk4_into(x, u, hp, dist, h, nxt, k)
        for i in range(NX):
            x[i] = nxt[i]
        if x[2] >= ground_down:
            on_ground = True
            x[2] = ground_down
            for i in (3, 4, 5, 6, 7, 9, 10, 11):
                x[i] = 0.0
    return on_ground


class Plant:
    """The stateful wrapper: one helicopter's truth state and parameters."""

    def __init__(self, params: HeliParams, x0: np.ndarray, ground_down: float = 0.0, max_step: float = 0.002) -> None:
        self.params = params
        self.x = np.array(x0, dtype=float)
        self.ground_down = float(ground_down)
        self.max_step = float(max_step)
        self.on_ground = bool(self.x[2] >= self.ground_down)
        self._k = np.empty((6, NX))
        self._hp = params.packed
        self._substeps: dict[float, int] = {}

    def step(self, u: np.ndarray, dt: float, disturbance: np.ndarray) -> np.ndarray:
        substeps = self._substeps.get(dt)
        if substeps is None:
            substeps = self._substeps[dt] = max(1, math.ceil(dt / self.max_step - 1e-9))
        self.on_ground = step_into(self.x, u, self._hp, disturbance, dt, substeps, self.ground_down, self._k)
        return self.x
