"""The C/GMRES update (Section IV-B): F held on dF/dt = -zeta F by continuation.

With F0 = F(t, x, U), x1 = x + h f_c(x, u0), F1 = F(t+h, x1, U) and
F2 = F(t+h, x1, U + h dU), the forward differences of Eqs. (28)-(29) give

    A v = (F(t+h, x1, U + h v) - F1) / h
    b   = -zeta F0 - (F1 - F0) / h,

and GMRES solves A v = b from the warm start dU in a fixed ``k_max``
iterations (r0 = b - A dU = (1/h - zeta) F0 - F2 / h), then U <- U + dt v.
That is 3 + k_max evaluations of F per update whatever the state: the
paper's constant cost per step. GMRES is right-preconditioned by the
block-diagonal of ``preconditioner``.
"""

from __future__ import annotations

import math

from companion.core import fmath
from companion.core.cgmres.gmres import gmres_arnoldi, gmres_begin, gmres_finish
from companion.core.cgmres.preconditioner import precond_setup, precondition_into
from companion.core.cgmres.residual import residual_into
from companion.core.dynamics import fc_into
from companion.core.jit import njit
from companion.core.state import NU, NX


@njit
def norm(a):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * a[i]
    return fmath.sqrt(s)


@njit
def cgmres_update(x0, U, dU, dt, h, zeta, k_max, precondition, hz, kr, vecs, xv, pre):
    """One C/GMRES update of U and dU in place; returns (|F0|, residual, k).

    ``hz`` is the horizon record of ``residual``, ``kr`` the Krylov record
    of ``gmres``. A non-finite residual leaves U and dU as they were."""
    n = U.shape[0]
    n_steps, sat = hz.n_steps, hz.sat
    F0, F1, F2, Ut, r, mv = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4], vecs[5]
    V, H, cs, sn, g, y = kr.V, kr.H, kr.cs, kr.sn, kr.g, kr.y
    x1, xd = xv[0], xv[1]
    residual_into(0, x0, U, hz, F0)
    # dx/dt from the model at the current input: the continuation's x(t+h).
    fc_into(x0, U[0:NU], hz.hp, hz.dist, xd)
    for k in range(NX):
        x1[k] = x0[k] + h * xd[k]
    residual_into(1, x1, U, hz, F1)
    for i in range(n):
        Ut[i] = U[i] + h * dU[i]
    residual_into(1, x1, Ut, hz, F2)
    # Eq. (29) by forward differences; r = b - A dU with the warm start dU.
    inv_h = 1.0 / h
    for i in range(n):
        r[i] = (inv_h - zeta) * F0[i] - F2[i] * inv_h
    if precondition:
        precond_setup(U, n_steps, sat, hz.cfg, pre)
    beta = gmres_begin(r, V, g)
    res = beta
    k = 0
    while k < k_max and beta > 0.0:
        # A v by forward differences (Eq. 28), v = M V[k].
        precondition_into(pre, n_steps, sat, precondition, V[k], mv)
        for i in range(n):
            Ut[i] = U[i] + h * mv[i]
        w = V[k + 1]
        residual_into(1, x1, Ut, hz, w)
        for i in range(n):
            w[i] = (w[i] - F1[i]) * inv_h
        res = gmres_arnoldi(k, V, H, cs, sn, g)
        k += 1
        if not math.isfinite(res):
            break
    if not math.isfinite(res):
        return norm(F0), math.nan, k
    for i in range(n):
        Ut[i] = 0.0
    gmres_finish(k, V, H, g, y, Ut)
    precondition_into(pre, n_steps, sat, precondition, Ut, mv)
    for i in range(n):
        dU[i] += mv[i]
        U[i] += dt * dU[i]
    return norm(F0), res, k
