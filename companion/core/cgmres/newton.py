"""The baseline: the paper's "iterative" method (Section VI).

At every step F(U) = 0 is solved to a tolerance with inexact Newton-GMRES
(forward-difference Jacobian-vector products, the preconditioner of
C/GMRES, backtracking on |F|), warm-started from the last U. The same
solver starts C/GMRES: on the zero-length horizon of a (re)start it is
exact in one step.
"""

from __future__ import annotations

import math

from companion.core import fmath
from companion.core.cgmres.continuation import norm
from companion.core.cgmres.gmres import gmres_arnoldi, gmres_begin, gmres_finish
from companion.core.cgmres.preconditioner import precond_setup, precondition_into
from companion.core.cgmres.residual import residual_into
from companion.core.jit import njit


@njit
def newton_solve(x0, U, tol, max_iter, k_inner, precondition, hz, kr, vecs, pre):
    """Solve F(U) = 0 in place; returns (|F|, Newton iterations, F evaluations,
    GMRES iterations in all). A step whose inner solve is not finite is not
    taken, and the returned |F| is then NaN."""
    n = U.shape[0]
    n_steps, sat, cfg = hz.n_steps, hz.sat, hz.cfg
    F, Ft, Ut, d, r, mv = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4], vecs[5]
    V, H, cs, sn, g, y = kr.V, kr.H, kr.cs, kr.sn, kr.g, kr.y
    residual_into(0, x0, U, hz, F)
    fn = norm(F)
    evals = 1
    gm_total = 0
    it = 0
    while it < max_iter and fn > tol:
        # Inexact Newton with an Eisenstat-Walker style forcing term.
        eta = min(0.1, fmath.sqrt(fn))
        hfd = 1e-7 * (1.0 + norm(U))
        if precondition:
            precond_setup(U, n_steps, sat, cfg, pre)
        for i in range(n):
            r[i] = -F[i]
        beta = gmres_begin(r, V, g)
        k = 0
        res = beta
        while k < k_inner and beta > 0.0:
            precondition_into(pre, n_steps, sat, precondition, V[k], mv)
            scale = hfd / max(norm(mv), 1e-300)
            for i in range(n):
                Ut[i] = U[i] + scale * mv[i]
            w = V[k + 1]
            residual_into(0, x0, Ut, hz, w)
            evals += 1
            for i in range(n):
                w[i] = (w[i] - F[i]) / scale
            res = gmres_arnoldi(k, V, H, cs, sn, g)
            k += 1
            if res <= eta * beta or not math.isfinite(res):
                break
        gm_total += k
        if not math.isfinite(res):
            fn = math.nan
            break
        for i in range(n):
            Ut[i] = 0.0
        gmres_finish(k, V, H, g, y, Ut)
        precondition_into(pre, n_steps, sat, precondition, Ut, d)
        # Backtracking on |F| (Armijo on the merit function 1/2 |F|^2).
        step = 1.0
        accepted = False
        fnt = fn
        for _ in range(12):
            for i in range(n):
                Ut[i] = U[i] + step * d[i]
            residual_into(0, x0, Ut, hz, Ft)
            evals += 1
            fnt = norm(Ft)
            if fnt <= (1.0 - 1e-4 * step) * fn:
                accepted = True
                break
            step *= 0.5
        it += 1
        if not accepted:
            break
        for i in range(n):
            U[i] = Ut[i]
            F[i] = Ft[i]
        fn = fnt
    return fn, it, evals, gm_total
