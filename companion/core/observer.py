"""Offset-free NMPC: estimate the force and torque the model is missing.

With 20% parameter mismatch the prediction model's hover thrust is wrong by
a fifth of the weight and the controller's prediction is biased; the
independent reference implementation of the paper's controller diverged
that way. This observer
compares the measured change of velocity and body rate over a control period
with what the model (including the current estimate) predicts, and low-pass
filters the difference into ``d = [F_I (3) N, tau_B (3) N m]``, which the
controller adds to its prediction model and to its hover trim (the
controller's step kernel calls ``observer_update`` once per update, on the
observer's own state array). A constant
mismatch is then removed in steady state (the classic disturbance-model
form of offset-free MPC, Pannocchia & Rawlings 2003).
"""

from __future__ import annotations

import numpy as np

from companion.core.dynamics import fc_into
from companion.core.jit import njit
from companion.core.params import HP_G, HP_I, HP_M, HeliParams
from companion.core.state import I_P, I_VN, NX

# The observer's state array, declared once: (name, length) in order.
FIELDS = (
    ("enabled", 1),
    ("time_constant_force", 1),
    ("time_constant_torque", 1),  # 0: no torque estimate
    ("limit_force", 1),
    ("limit_torque", 1),
    ("have_prev", 1),
    ("dist", 6),  # [F_I (3) N, tau_B (3) N m]
    ("x_prev", NX),
    ("work", 2 * NX),
)
_OFFSETS = {}
_o = 0
for _name, _size in FIELDS:
    _OFFSETS[_name] = _o
    _o += _size
SIZE = _o
O_ENABLED = _OFFSETS["enabled"]
O_TC_F = _OFFSETS["time_constant_force"]
O_TC_T = _OFFSETS["time_constant_torque"]
O_LIM_F = _OFFSETS["limit_force"]
O_LIM_T = _OFFSETS["limit_torque"]
O_HAVE_PREV = _OFFSETS["have_prev"]
O_DIST = _OFFSETS["dist"]
O_XPREV = _OFFSETS["x_prev"]
O_WORK = _OFFSETS["work"]


@njit
def observer_step(x_prev, x, u_prev, dt, gain_f, gain_t, limit_f, limit_t, hp, dist, work):
    """One filter step; updates ``dist`` in place. ``gain_f``, ``gain_t``:
    the per-step gains of the force and the torque estimate (0 disables).

    The model's rates are taken at the midpoint of the interval (trapezoid),
    so a smooth motion is not mistaken for a disturbance at first order.
    """
    xm = work[0]
    fd = work[1]
    for k in range(NX):
        xm[k] = 0.5 * (x_prev[k] + x[k])
    fc_into(xm, u_prev, hp, dist, fd)
    m = hp[HP_M]
    inv_dt = 1.0 / dt
    for k in range(3):
        acc = (x[I_VN + k] - x_prev[I_VN + k]) * inv_dt - fd[I_VN + k]
        dist[k] += gain_f * m * acc
        dist[k] = min(max(dist[k], -limit_f), limit_f)
    for r in range(3):
        acc = 0.0
        for c in range(3):
            acc += hp[HP_I + 3 * r + c] * ((x[I_P + c] - x_prev[I_P + c]) * inv_dt - fd[I_P + c])
        dist[3 + r] += gain_t * acc
        dist[3 + r] = min(max(dist[3 + r], -limit_t), limit_t)


@njit
def observer_update(obs, x, u_prev, dt, hp):
    """One update on the state array ``obs`` (layout ``FIELDS``): the filter
    step over the last period if there was one, then x becomes x_prev.
    ``u_prev`` is the input applied over that period."""
    dist = obs[O_DIST : O_DIST + 6]
    xprev = obs[O_XPREV : O_XPREV + NX]
    if obs[O_ENABLED] != 0.0 and obs[O_HAVE_PREV] != 0.0 and dt > 0.0:
        gain_f = min(1.0, dt / obs[O_TC_F])
        gain_t = min(1.0, dt / obs[O_TC_T]) if obs[O_TC_T] > 0.0 else 0.0
        work = obs[O_WORK : O_WORK + 2 * NX].reshape((2, NX))
        observer_step(xprev, x, u_prev, dt, gain_f, gain_t, obs[O_LIM_F], obs[O_LIM_T], hp, dist, work)
    for k in range(NX):
        xprev[k] = x[k]
    obs[O_HAVE_PREV] = 1.0


class DisturbanceObserver:
    """The observer's state, apart from any solver's: it survives a new
    problem or a new solver size, and ``reset`` forgets it."""

    def __init__(
        self,
        model: HeliParams,
        enabled: bool = True,
        time_constant_s: float = 0.2,
        torque_time_constant_s: float = 2.0,
    ) -> None:
        if not time_constant_s > 0.0:
            raise ValueError(f"observer time constant must be > 0 (got {time_constant_s})")
        if not torque_time_constant_s >= 0.0:
            raise ValueError(f"observer torque time constant must be >= 0 (got {torque_time_constant_s})")
        self.state = np.zeros(SIZE)
        self._enabled = enabled
        self._time_constants = (time_constant_s, torque_time_constant_s)
        self.set_model(model)
        self.reset()

    def set_model(self, model: HeliParams) -> None:
        """The model the estimate completes (its bounds follow the model's
        weight and moment limits); keeps the estimate."""
        self._hp = model.packed
        self._params = (
            1.0 if self._enabled else 0.0,
            *self._time_constants,
            # Bounds keep a glitch from teaching the model absurd physics.
            0.5 * model.packed[HP_M] * model.packed[HP_G],
            0.5 * float(np.max(np.abs(model.limits.upper[:2]))),
        )
        self.state[O_ENABLED : O_LIM_T + 1] = self._params

    def reset(self) -> None:
        """Forget the estimate and the last state."""
        self.state[:] = 0.0
        self.state[O_ENABLED : O_LIM_T + 1] = self._params

    @property
    def disturbance(self) -> np.ndarray:
        """The estimate [F_I (3) N, tau_B (3) N m], a view (zeros if disabled)."""
        return self.state[O_DIST : O_DIST + 6]

    def update(self, x: np.ndarray, u_prev: np.ndarray, dt: float) -> np.ndarray:
        """One step outside a controller (for tests and tools); returns a
        copy of the estimate."""
        hp = self._hp
        observer_update(self.state, np.asarray(x, dtype=float), np.asarray(u_prev, dtype=float), float(dt), hp)
        return self.disturbance.copy()
