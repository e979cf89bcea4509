"""Offset-free NMPC: estimate the force and torque the model is missing.

With 20% parameter mismatch the prediction model's hover thrust is wrong by
a fifth of the weight and the controller's prediction is biased; the
reference implementation of PAPER_NOTES diverged that way. This observer
compares the measured change of velocity and body rate over a control period
with what the model (including the current estimate) predicts, and low-pass
filters the difference into ``d = [F_I (3) N, tau_B (3) N m]``, which the
controller adds to its prediction model and to its hover trim (the
controller's step kernel calls it once per update). A constant
mismatch is then removed in steady state (the classic disturbance-model
form of offset-free MPC, Pannocchia & Rawlings 2003).
"""

from __future__ import annotations

from companion.core.dynamics import fc_into
from companion.core.jit import njit
from companion.core.params import HP_I, HP_M
from companion.core.state import NX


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
        acc = (x[3 + k] - x_prev[3 + k]) * inv_dt - fd[3 + k]
        dist[k] += gain_f * m * acc
        dist[k] = min(max(dist[k], -limit_f), limit_f)
    for r in range(3):
        acc = 0.0
        for c in range(3):
            acc += hp[HP_I + 3 * r + c] * ((x[9 + c] - x_prev[9 + c]) * inv_dt - fd[9 + c])
        dist[3 + r] += gain_t * acc
        dist[3 + r] = min(max(dist[3 + r], -limit_t), limit_t)
