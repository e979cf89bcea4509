"""Right preconditioner of the GMRES solves: block-Jacobi on each step's inputs.

Per horizon step and input, the 3 x 3 block of dF/dU that couples u_j, its
dummy v_j and its multiplier mu_j through that step's own terms (R and the
bound equality), inverted in closed form. Both solvers use it: C/GMRES
solves A M y = b and applies v = M y (Eq. 29 with a right
preconditioner), Newton the same in every inner solve.
"""

from __future__ import annotations

from companion.core.cgmres.residual import C_R, C_UMAX, C_UMIN
from companion.core.jit import njit


@njit
def precond_setup(U, n_steps, sat, cfg, pre):
    """Block-Jacobi preconditioner: per step and input, the inverse of the
    Hessian of that step's own terms (R, and with bounds the dummy-input
    constraint), ignoring the coupling through the dynamics. It collapses
    the spread that the input units and the bound terms put into dF/dU,
    leaving a cluster near 1 and a few outliers from the tracking terms
    (docs/tuning.md)."""
    nb = 12 if sat else 4
    for i in range(n_steps):
        for j in range(4):
            rjj = cfg[C_R + 5 * j]
            o = i * 4 + j
            if not sat:
                pre[o, 0] = 1.0 / rjj
                continue
            lo, hi = cfg[C_UMIN + j], cfg[C_UMAX + j]
            half = 0.5 * (hi - lo)
            z = (U[i * nb + j] - 0.5 * (hi + lo)) / half
            v = U[i * nb + 4 + j]
            mu = U[i * nb + 8 + j]
            a = rjj + 2.0 * mu / (half * half)
            b = 2.0 * z / half
            c = 2.0 * mu
            d = 2.0 * v
            # K = [[a, 0, b], [0, c, d], [b, d, 0]] is symmetric; K^-1 = cof / det.
            det = -(a * d * d + b * b * c)
            if abs(det) > 1e-12 * (abs(a) * d * d + b * b * abs(c)) and abs(det) > 1e-300:
                inv = 1.0 / det
                pre[o, 0] = -d * d * inv
                pre[o, 1] = b * d * inv
                pre[o, 2] = -b * c * inv
                pre[o, 3] = b * d * inv
                pre[o, 4] = -b * b * inv
                pre[o, 5] = -a * d * inv
                pre[o, 6] = -b * c * inv
                pre[o, 7] = -a * d * inv
                pre[o, 8] = a * c * inv
            else:
                for k in range(9):
                    pre[o, k] = 0.0
                pre[o, 0] = 1.0 / rjj
                pre[o, 4] = 1.0
                pre[o, 8] = 1.0


@njit
def precond_apply(pre, n_steps, sat, v, out):
    """out = M v with the block-Jacobi preconditioner of ``precond_setup``."""
    if not sat:
        for i in range(n_steps):
            for j in range(4):
                out[i * 4 + j] = pre[i * 4 + j, 0] * v[i * 4 + j]
        return
    for i in range(n_steps):
        for j in range(4):
            o = i * 4 + j
            iu, iv, im = i * 12 + j, i * 12 + 4 + j, i * 12 + 8 + j
            a, b, c = v[iu], v[iv], v[im]
            out[iu] = pre[o, 0] * a + pre[o, 1] * b + pre[o, 2] * c
            out[iv] = pre[o, 3] * a + pre[o, 4] * b + pre[o, 5] * c
            out[im] = pre[o, 6] * a + pre[o, 7] * b + pre[o, 8] * c


@njit
def precondition_into(pre, n_steps, sat, enabled, v, out):
    """out = M v, or out = v with the preconditioner off."""
    if enabled:
        precond_apply(pre, n_steps, sat, v, out)
    else:
        for i in range(v.shape[0]):
            out[i] = v[i]
