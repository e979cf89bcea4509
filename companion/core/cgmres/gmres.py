"""Matrix-free GMRES in three pieces, so the caller supplies the mat-vec.

The caller writes ``A V[k]`` into ``V[k+1]`` between the pieces::

    beta = gmres_begin(r0, V, g)
    k = 0
    while k < k_max and beta > 0.0:
        V[k + 1] = A @ V[k]            # any mat-vec: dense, forward-difference
        res = gmres_arnoldi(k, V, H, cs, sn, g)
        k += 1
        if res <= tol * beta or not math.isfinite(res):
            break
    gmres_finish(k, V, H, g, y, x)    # x += V[:k]^T y (NaN if res is NaN)

This keeps the Krylov method generic (tested against a dense solve) while
the controllers inline their own mat-vec into one compiled kernel; numba
cannot cache kernels that take functions as arguments.

Arnoldi with modified Gram-Schmidt, Givens rotations on the Hessenberg
matrix, and the least-squares residual ``|g[k]|`` available at every step
(Saad & Schultz 1986).
"""

from __future__ import annotations

import math

import numpy as np

from companion.core import fmath
from companion.core.jit import njit


@njit
def gmres_begin(r0, V, g):
    """Start from the residual r0 = b - A x0; returns beta = |r0|."""
    beta = 0.0
    for i in range(r0.shape[0]):
        beta += r0[i] * r0[i]
    beta = fmath.sqrt(beta)
    for i in range(g.shape[0]):
        g[i] = 0.0
    g[0] = beta
    if beta > 0.0:
        inv = 1.0 / beta
        for i in range(r0.shape[0]):
            V[0, i] = r0[i] * inv
    return beta


@njit
def gmres_arnoldi(k, V, H, cs, sn, g):
    """Orthonormalize V[k+1] (= A V[k]) and update the rotations; returns the
    residual norm of the least-squares problem after k + 1 iterations, NaN
    when the mat-vec was not finite (the caller must stop then)."""
    n = V.shape[1]
    w = V[k + 1]
    for j in range(k + 1):
        h = 0.0
        for i in range(n):
            h += w[i] * V[j, i]
        H[j, k] = h
        for i in range(n):
            w[i] -= h * V[j, i]
    hn = 0.0
    for i in range(n):
        hn += w[i] * w[i]
    hn = fmath.sqrt(hn)
    if not math.isfinite(hn):
        # A mat-vec that gave NaN or inf: the rotations below would turn the
        # NaN into sn = 0 and report a residual of 0, a false convergence.
        H[k + 1, k] = math.nan
        g[k] = math.nan
        g[k + 1] = math.nan
        return math.nan
    H[k + 1, k] = hn
    if hn > 0.0:
        inv = 1.0 / hn
        for i in range(n):
            w[i] *= inv
    for j in range(k):
        t = cs[j] * H[j, k] + sn[j] * H[j + 1, k]
        H[j + 1, k] = -sn[j] * H[j, k] + cs[j] * H[j + 1, k]
        H[j, k] = t
    den = fmath.sqrt(H[k, k] * H[k, k] + hn * hn)
    if den > 0.0:
        cs[k] = H[k, k] / den
        sn[k] = hn / den
    else:
        cs[k] = 1.0
        sn[k] = 0.0
    H[k, k] = den
    H[k + 1, k] = 0.0
    g[k + 1] = -sn[k] * g[k]
    g[k] = cs[k] * g[k]
    return abs(g[k + 1])


@njit
def gmres_finish(k, V, H, g, y, x):
    """x += V[:k]^T y with y solving the k x k triangular system."""
    for i in range(k - 1, -1, -1):
        acc = g[i]
        for j in range(i + 1, k):
            acc -= H[i, j] * y[j]
        y[i] = acc / H[i, i] if H[i, i] != 0.0 else 0.0
    n = x.shape[0]
    for j in range(k):
        for i in range(n):
            x[i] += y[j] * V[j, i]


@njit
def gmres_dense(A, b, x, k_max, tol):
    """Solve A x = b from the start value in ``x`` (updated in place);
    returns (iterations, final residual norm). For tests and tools."""
    n = b.shape[0]
    V = np.zeros((k_max + 1, n))
    H = np.zeros((k_max + 1, k_max))
    cs = np.zeros(k_max)
    sn = np.zeros(k_max)
    g = np.zeros(k_max + 1)
    y = np.zeros(k_max)
    r0 = b - A @ x
    beta = gmres_begin(r0, V, g)
    res = beta
    k = 0
    while k < k_max and beta > 0.0:
        V[k + 1] = A @ V[k]
        res = gmres_arnoldi(k, V, H, cs, sn, g)
        k += 1
        if res <= tol * beta or not math.isfinite(res):
            break
    gmres_finish(k, V, H, g, y, x)
    return k, res
