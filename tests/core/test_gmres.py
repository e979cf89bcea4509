"""The Krylov solver against numpy's dense solve."""

from __future__ import annotations

import numpy as np

from companion.core.cgmres.gmres import gmres_arnoldi, gmres_begin, gmres_dense


def test_full_gmres_equals_dense_solve(rng):
    n = 40
    a = rng.normal(size=(n, n)) + 8 * np.eye(n)
    b = rng.normal(size=n)
    x = np.zeros(n)
    _k, res = gmres_dense(a, b, x, n, 0.0)
    # n iterations solve exactly up to roundoff (cond(a) ~ 10).
    assert np.allclose(x, np.linalg.solve(a, b), rtol=0, atol=1e-12)
    assert res < 1e-10


def test_truncated_gmres_residual_estimate_is_the_true_residual(rng):
    n = 30
    a = rng.normal(size=(n, n)) + 5 * np.eye(n)
    b = rng.normal(size=n)
    x0 = rng.normal(size=n)
    x = x0.copy()
    k, res = gmres_dense(a, b, x, 3, 0.0)
    assert k == 3
    # The Givens least-squares residual equals |b - A x| to roundoff.
    assert abs(res - np.linalg.norm(b - a @ x)) < 1e-12
    # And it never exceeds the residual of the start value (GMRES minimizes it).
    assert res <= np.linalg.norm(b - a @ x0)


def test_gmres_stops_on_an_exact_solution(rng):
    a = np.diag([1.0, 2.0, 3.0])
    b = np.array([1.0, 0.0, 0.0])
    x = np.zeros(3)
    k, res = gmres_dense(a, b, x, 3, 1e-14)
    # b is an eigenvector: one iteration is exact (a "lucky breakdown").
    assert k == 1 and res < 1e-15
    assert np.allclose(x, [1.0, 0.0, 0.0])


def test_a_non_finite_mat_vec_is_reported_not_converged():
    # A NaN or inf in A makes A v non-finite at the first iteration; before,
    # the Givens rotation turned that into sn = 0 and a residual of exactly 0.
    for bad in (np.nan, np.inf):
        a = np.eye(4)
        a[2, 1] = bad
        x = np.zeros(4)
        with np.errstate(invalid="ignore"):
            k, res = gmres_dense(a, np.ones(4), x, 4, 1e-12)
        assert np.isnan(res), bad
        # NaN * 0 is NaN, so already r0 = b - A x0 is not finite: no iteration
        # (k = 0); an inf entry fails at the first mat-vec instead.
        assert k <= 1


def test_arnoldi_reports_nan_for_a_nan_mat_vec():
    n = 5
    V = np.zeros((3, n))
    H = np.zeros((3, 2))
    cs, sn, g = np.zeros(2), np.zeros(2), np.zeros(3)
    assert gmres_begin(np.ones(n), V, g) > 0.0
    V[1] = np.nan
    assert np.isnan(gmres_arnoldi(0, V, H, cs, sn, g))
