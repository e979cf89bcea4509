"""Eqs. (1)-(6): derivatives against finite differences, trim against scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import fsolve
from support.numerics import random_state

from companion.core.dynamics import f_c, hover_trim, jacobians, rotation, sincos
from companion.core.params import ActuatorLimits, HeliParams


@pytest.fixture
def skewed(params) -> HeliParams:
    """Full inertia tensor and an offset control point: every term is live."""
    inertia = ((0.0095, 0.0008, -0.0004), (0.0008, 0.018, 0.0003), (-0.0004, 0.0003, 0.015))
    return HeliParams(
        1.4,
        inertia,
        0.03,
        0.5,
        0.03,
        (0.05, 0.08, 0.15),
        (0.1, 0.05, -0.2),
        ActuatorLimits((-1.5, 1.5), (-1.5, 1.5), (0.0, 25.0), (-4.0, 4.0)),
    )


def _central(fun, z, h=1e-6):
    cols = [(fun(z + h * e) - fun(z - h * e)) / (2 * h) for e in np.eye(z.size)]
    return np.array(cols).T


def test_jacobians_match_central_differences(skewed, rng):
    for _ in range(20):
        x = random_state(rng)
        u = rng.normal(size=4) + skewed.hover_input
        a, b = jacobians(x, u, skewed)
        a_fd = _central(lambda z, u=u: f_c(z, u, skewed), x)
        b_fd = _central(lambda v, x=x: f_c(x, v, skewed), u)
        # Central differences with h = 1e-6 are exact to O(h^2 f''') ~ 1e-9
        # for these O(1..100) derivatives; 1e-6 leaves room for roundoff.
        assert np.abs(a - a_fd).max() < 1e-6 * max(1.0, np.abs(a).max())
        assert np.abs(b - b_fd).max() < 1e-6 * max(1.0, np.abs(b).max())


def test_hover_trim_gives_zero_acceleration(params):
    for yaw in (0.0, 0.7, -2.5):
        trim = hover_trim(params, yaw)
        # Machine precision times the O(10) terms that cancel.
        assert np.abs(f_c(trim.state, trim.input, params)).max() < 1e-12


def test_trim_under_disturbance_agrees_with_scipy(params):
    d = np.array([0.4, -0.3, 0.6, 0.01, 0.02, -0.03])
    trim = hover_trim(params, 0.3, d)
    assert np.abs(f_c(trim.state, trim.input, params, d)).max() < 1e-12

    def residual(z):  # unknowns: roll, pitch, u; equations: accelerations
        x = np.zeros(12)
        x[6], x[7], x[8] = z[0], z[1], 0.3
        return f_c(x, z[2:], params, d)[[3, 4, 5, 9, 10, 11]]

    z0 = np.concatenate([[0.0, 0.0], params.hover_input])
    z = fsolve(residual, z0, xtol=1e-13)
    # The equilibrium is unique near hover; both solvers converge to ~1e-12.
    assert np.allclose(z, np.concatenate([trim.state[6:8], trim.input]), atol=1e-9)


def test_hover_trim_closed_form(params):
    """T_T = k_m T_M / l_t, |(T_M, T_T)| = m g and roll = atan(T_T / T_M)."""
    t = hover_trim(params)
    tm, tt = t.input[2], t.input[3]
    assert tt == pytest.approx(params.torque_coeff_m * tm / params.tail_arm_m, rel=1e-14)
    assert np.hypot(tm, tt) == pytest.approx(params.mass_kg * params.gravity_mps2, rel=1e-14)
    assert t.state[6] == pytest.approx(np.arctan2(tt, tm), abs=1e-14)
    assert t.state[7] == pytest.approx(0.0, abs=1e-14)


def test_free_fall_and_roll_acceleration(params):
    x = np.zeros(12)
    # No thrust: falls at g (NED, +z).
    assert f_c(x, np.zeros(4), params)[5] == pytest.approx(params.gravity_mps2, rel=1e-14)
    # A roll moment alone: p_dot = M_phi / I_xx for a diagonal inertia.
    u = np.array([0.3, 0.0, 0.0, 0.0])
    assert f_c(x, u, params)[9] == pytest.approx(0.3 / params.inertia[0, 0], rel=1e-12)


def test_rotation_is_zyx_and_orthonormal(rng):
    for _ in range(5):
        phi, theta, psi = rng.uniform(-1, 1, 3)
        r = rotation(phi, theta, psi)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-14)
        cz, sz = np.cos(psi), np.sin(psi)
        cy, sy = np.cos(theta), np.sin(theta)
        cx, sx = np.cos(phi), np.sin(phi)
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        assert np.allclose(r, rz @ ry @ rx, atol=1e-14)


def test_fast_sincos_matches_libm_to_one_ulp(rng):
    for a in np.concatenate([rng.uniform(-60, 60, 20000), rng.uniform(-1e-3, 1e-3, 1000), [0.0, np.pi, -np.pi / 2]]):
        s, c = sincos(a)
        # fdlibm's kernels: within 1 ulp of 1 (2.2e-16) of the correctly rounded value.
        assert abs(s - np.sin(a)) <= 2.3e-16 and abs(c - np.cos(a)) <= 2.3e-16
    assert sincos(1e6) == (np.sin(1e6), np.cos(1e6))  # libm beyond the reduction's range
