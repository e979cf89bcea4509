"""The horizon: its length T(t), its inputs at the nodes, and the shift of U.

Schedule (Ohtsuka's, so the start is well posed as Eq. (28) assumes): after
every (re)start the horizon grows as T(t) = T_f (1 - exp(-a (t - t0))), so
the first problem is a zero-length horizon that Newton solves exactly and
C/GMRES then follows the solution as the horizon grows; a = 0 keeps T = T_f.

Inputs: the leaders' forecasts, the desired outputs and the neighbours'
forecasts, read at the nodes t + i dtau(t) and (t + h) + i dtau(t + h).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from companion.core import fmath
from companion.core.formation import GEO, geometry_rate_into
from companion.core.jit import njit, njit_inline
from companion.core.state import NX
from companion.core.target import desired_into


class Forecasts(NamedTuple):
    """The forecasts an update is given, on the grid t + k dgrid (k = 0, 1, ...)."""

    leaders: np.ndarray  # (n_leaders, n_nodes, 12)
    leader_rates: np.ndarray  # their time derivatives (read only if have_rates)
    have_rates: bool
    obst: np.ndarray  # neighbours' positions (n, n_nodes, 3)
    obst_rates: np.ndarray
    have_obst_rates: bool
    dgrid: float


@njit_inline
def horizon_step(t, t_start, growth, dtau_final):
    """T(t)/N: the step of a horizon that grows after the (re)start at
    ``t_start`` with rate ``growth`` towards N ``dtau_final``."""
    if growth > 0.0:
        age = max(t - t_start, 0.0)
        return -dtau_final * fmath.expm1(-growth * age)
    return dtau_final


@njit_inline
def _forecast_at(grid, rates, have_rates, dgrid, tau, out, dout):
    """A forecast on the grid t + k dgrid read at offset tau (``out``) with its
    rate (``dout``): the node at or below tau moved along its rate (given, or
    the difference to the next node), so a constant-velocity forecast is
    reproduced exactly."""
    ng = grid.shape[0]
    k = fmath.trunc_int(tau / dgrid) if dgrid > 0.0 else 0
    k = min(max(k, 0), ng - 1)
    ds = tau - k * dgrid
    for c in range(out.shape[0]):
        if have_rates:
            rate = rates[k, c]
        elif ng > 1:
            k0 = k if k < ng - 1 else ng - 2
            rate = (grid[k0 + 1, c] - grid[k0, c]) / dgrid
        else:
            rate = 0.0
        out[c] = grid[k, c] + ds * rate
        dout[c] = rate


@njit
def prepare_into(t, h, dts, fc, tp, hp, lgeo, yd, obst_out, tmp):
    """Horizon inputs at the nodes t + i dts[0] and (t + h) + i dts[1]:
    leader geometry, desired outputs and neighbour positions. The shifted
    set is the first moved along its rate over the (tiny) shift."""
    leaders, leader_rates, have_rates, dgrid = fc.leaders, fc.leader_rates, fc.have_rates, fc.dgrid
    obst, obst_rates, have_obst_rates = fc.obst, fc.obst_rates, fc.have_obst_rates
    n1 = lgeo.shape[2]
    st, rt, fr, dg = tmp[0, :NX], tmp[1, :NX], tmp[2, :15], tmp[3, :GEO]
    for i in range(n1):
        tau0 = i * dts[0]
        delta = h + i * dts[1] - tau0
        for j in range(leaders.shape[0]):
            _forecast_at(leaders[j], leader_rates[j], have_rates, dgrid, tau0, st, rt)
            geometry_rate_into(st, rt, hp, fr, lgeo[0, j, i], dg)
            for c in range(GEO):
                lgeo[1, j, i, c] = lgeo[0, j, i, c] + delta * dg[c]
        desired_into(tp, t + tau0, yd[0, i])
        desired_into(tp, t + tau0 + delta, yd[1, i])
        for j in range(obst.shape[0]):
            _forecast_at(obst[j], obst_rates[j], have_obst_rates, dgrid, tau0, st[:3], rt[:3])
            for c in range(3):
                obst_out[0, j, i, c] = st[c]
                obst_out[1, j, i, c] = st[c] + delta * rt[c]


@njit
def shift_core(U, nb, steps):
    """The paper's shift by a (possibly fractional) number of steps: u_i <-
    u(tau_i + steps dtau), holding the last step (Section IV-B)."""
    n_steps = U.shape[0] // nb
    last = n_steps - 1
    for i in range(n_steps):
        s = i + steps
        i0 = fmath.floor(s)
        if i0 >= last:
            for k in range(nb):
                U[i * nb + k] = U[last * nb + k]
            continue
        w = s - i0
        for k in range(nb):
            U[i * nb + k] = (1.0 - w) * U[i0 * nb + k] + w * U[(i0 + 1) * nb + k]
