"""The disturbance observer on its own: a constant force and torque are learnt
as a first-order filter with the set time constants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.dynamics import f_c, hover_trim
from companion.core.observer import DisturbanceObserver

DT = 0.01


def _rk4(x, u, params, d, dt):
    k1 = f_c(x, u, params, d)
    k2 = f_c(x + 0.5 * dt * k1, u, params, d)
    k3 = f_c(x + 0.5 * dt * k2, u, params, d)
    k4 = f_c(x + dt * k3, u, params, d)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _fly(params, obs, d_true, steps):
    trim = hover_trim(params)
    x, u = trim.state.copy(), trim.input.copy()
    history = []
    for _ in range(steps):
        history.append(obs.update(x, u, DT))
        x = _rk4(x, u, params, d_true, DT)
    history.append(obs.update(x, u, DT))
    return np.array(history)


def test_constant_force_is_learnt_within_the_time_constant(params):
    tc = 0.2
    obs = DisturbanceObserver(params, time_constant_s=tc, torque_time_constant_s=0.0)
    d_true = np.array([0.6, -0.4, 1.0, 0.0, 0.0, 0.0])  # N, well inside the bound of half the weight
    steps = round(tc / DT)
    est = _fly(params, obs, d_true, 5 * steps)
    # The first update only records the state (est[k]: k filter steps); the error shrinks by
    # (1 - dt/tc) a step: after one time constant to (1 - 0.05)^20 = 0.358
    # (about e^-1). Plant (RK4) and observer (midpoint rates) differ by
    # O(dt^2) in the predicted velocity change: 1e-3 of the force is ample.
    ideal = (1.0 - DT / tc) ** steps
    err = np.linalg.norm(est[steps, :3] - d_true[:3]) / np.linalg.norm(d_true[:3])
    assert err == pytest.approx(ideal, abs=1e-3)
    err5 = np.linalg.norm(est[-1, :3] - d_true[:3]) / np.linalg.norm(d_true[:3])
    assert err5 == pytest.approx((1.0 - DT / tc) ** (5 * steps), abs=1e-3)
    assert np.allclose(est[:, 3:], 0.0)  # torque estimate off


def test_constant_torque_uses_its_own_time_constant(params):
    tc_t = 0.5
    obs = DisturbanceObserver(params, time_constant_s=0.2, torque_time_constant_s=tc_t)
    d_true = np.array([0.0, 0.0, 0.0, 0.02, -0.03, 0.01])  # N m
    steps = round(tc_t / DT)
    est = _fly(params, obs, d_true, steps)
    err = np.linalg.norm(est[-1, 3:] - d_true[3:]) / np.linalg.norm(d_true[3:])
    # Same first-order law with tc = 0.5 s; the coupling of the torque into
    # the attitude (and so the force) over 0.5 s stays below 2 % of it.
    assert err == pytest.approx((1.0 - DT / tc_t) ** steps, abs=0.02)
    assert math.isclose(np.linalg.norm(est[-1, :3]), 0.0, abs_tol=0.05 * params.mass_kg)


def test_disabled_observer_and_reset(params):
    off = DisturbanceObserver(params, enabled=False)
    est = _fly(params, off, np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 10)
    assert np.all(est == 0.0)
    on = DisturbanceObserver(params)
    _fly(params, on, np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 10)
    assert on.disturbance[0] > 0.0
    on.reset()
    assert np.all(on.disturbance == 0.0)
    with pytest.raises(ValueError, match="time constant"):
        DisturbanceObserver(params, time_constant_s=0.0)
