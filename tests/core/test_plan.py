"""Shared horizons: the rollout, its Bézier form, and the forecast from it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support.numerics import random_state

from companion.core.design import ControllerConfig, make_controller, make_problem
from companion.core.dynamics import f_c
from companion.core.formation import L_ALPHA, L_L
from companion.core.path import PathSpec, VirtualLeader
from companion.core.plan import N_POINTS, Plan, bernstein, blend_plan, fit_plan, plan_forecast, rollout_into
from companion.core.prediction import constant_velocity_forecast
from companion.core.state import NX


def test_rollout_is_the_euler_integration_of_the_model(params):
    # Reference: Eq. (18) integrated here with the Python f_c, step by step.
    rng = np.random.default_rng(3)
    x0 = np.zeros(NX)
    x0[2], x0[3], x0[8] = -10.0, 1.0, 0.3
    n, nb, dtau = 10, 12, 0.05
    U = np.zeros(n * nb)
    for i in range(n):
        U[i * nb : i * nb + 4] = params.hover_input + rng.normal(0.0, [0.01, 0.01, 0.3, 0.05])
    dist = np.array([0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
    X, XD = np.empty((n + 1, NX)), np.empty((n + 1, NX))
    rollout_into(x0, U, nb, dtau, params.packed, dist, X, XD)
    x = x0.copy()
    for i in range(n):
        d = f_c(x, U[i * nb : i * nb + 4], params, dist)
        # The same operations in another order (numba's fused multiply-adds): 1e-12.
        np.testing.assert_allclose(XD[i], d, rtol=1e-12, atol=1e-12)
        x = x + dtau * d
        np.testing.assert_allclose(X[i + 1], x, rtol=1e-12, atol=1e-12)


def test_bezier_reproduces_a_quartic_and_the_paths_braking():
    # A quartic is a Bézier of degree 4: the least-squares fit is exact (rounding, 1e-9 m).
    t = np.linspace(0.0, 1.0, 21)
    states = np.zeros((21, NX))
    states[:, 0] = 3.0 + 2.0 * t - 1.5 * t**2 + 0.7 * t**3 - 0.2 * t**4
    states[:, 1] = -(t**4)
    states[:, 8] = 3.0 + 0.5 * t  # crosses +pi: yaw is carried continuous
    plan = fit_plan(5.0, states, 0.05)
    val, rate, _ = plan.sample(t)
    np.testing.assert_allclose(val[:, 0], states[:, 0], atol=1e-9)
    np.testing.assert_allclose(val[:, 3], states[:, 8], atol=1e-9)
    np.testing.assert_allclose(rate[:, 0], 2.0 - 3.0 * t + 2.1 * t**2 - 0.8 * t**3, atol=1e-8)
    # The paper scenario's stop (1.5 m/s to rest in the quintic ramp of 5 s),
    # sampled at the horizon's 21 nodes: five control points hold it to 1 mm
    # (the claim of the module; the wire's float32 adds ~1e-5 m at 100 m).
    path = VirtualLeader(PathSpec(((0.0, 0.0, -10.0), (60.0, 0.0, -10.0)), speed_mps=1.5, ramp_s=5.0))
    worst = 0.0
    for t0 in np.arange(path.duration_s - 6.0, path.duration_s, 0.25):
        taus = 0.05 * np.arange(21)
        xs = path.states(t0 + taus)
        val, _, _ = fit_plan(t0, xs, 0.05).sample(taus)
        worst = max(worst, float(np.max(np.abs(val[:, :3] - xs[:, :3]))))
    assert worst < 1e-3


def test_bernstein_basis_is_a_partition_of_unity():
    s = np.linspace(0.0, 1.0, 7)
    np.testing.assert_allclose(bernstein(s).sum(axis=1), 1.0, atol=1e-15)


def test_a_straight_plan_forecasts_as_constant_velocity():
    # Reference: the constant-velocity forecast, for a plan that is a
    # straight line at the measured velocity (equal to rounding, 1e-12).
    x = np.zeros(NX)
    x[0:6] = (1.0, 2.0, -10.0, 1.5, -0.5, 0.1)
    x[6], x[7], x[8] = 0.05, -0.02, 0.4
    taus = 0.05 * np.arange(21)
    states = np.tile(x, (21, 1))
    states[:, 0:3] += taus[:, None] * x[3:6]
    plan = fit_plan(0.0, states, 0.05)
    nodes, rates = plan_forecast(plan, x, 0.0, 0.03, 20, 0.05)
    cv_nodes, cv_rates = constant_velocity_forecast(x, 20, 0.05, 0.03)
    np.testing.assert_allclose(nodes[:, 0:6], cv_nodes[0, :, 0:6], atol=1e-12)
    np.testing.assert_allclose(rates[:, 0:3], cv_rates[0, :, 0:3], atol=1e-12)
    np.testing.assert_allclose(nodes[:, 6:8], cv_nodes[0, :, 6:8], atol=0.0)  # attitude held


def test_forecast_is_anchored_on_the_measured_state_and_sees_the_stop():
    # A plan that brakes from 1.5 m/s at 1.5 m/s^2, a stale start and a
    # measured state 0.1 m off it: the forecast passes through the measured
    # state at its time and brakes as planned, not at constant velocity.
    taus = 0.05 * np.arange(21)
    states = np.zeros((21, NX))
    states[:, 0] = 1.5 * taus - 0.75 * taus**2
    states[:, 3] = 1.5 - 1.5 * taus
    plan = fit_plan(10.0, states, 0.05)
    x = np.zeros(NX)
    x[0], x[3] = 1.5 * 0.04 - 0.75 * 0.04**2 + 0.1, 1.5 - 1.5 * 0.04
    nodes, rates = plan_forecast(plan, x, 10.04, 10.04, 20, 0.05)
    assert nodes[0, 0] == pytest.approx(x[0], abs=1e-12) and nodes[0, 3] == pytest.approx(x[3], abs=1e-12)
    tau = 0.04 + taus
    # Beyond the plan's end (1 s) the forecast coasts at the plan's final velocity (0 here).
    want = np.where(tau <= 1.0, 1.5 * tau - 0.75 * tau**2, 0.75) + 0.1
    np.testing.assert_allclose(nodes[:, 0], want, atol=1e-9)
    np.testing.assert_allclose(rates[:, 3], np.where(tau <= 1.0, -1.5, 0.0), atol=1e-9)


def test_beyond_the_trusted_part_the_forecast_flies_on_as_a_steady_turn():
    # A plan turning right at 0.3 rad/s and 2 m/s (a 6.7 m radius), trusted
    # for 0.4 s. Up to there the forecast is the plan's (the same kernel
    # with full trust, 1e-12); beyond, the reference is the steady turn
    # from the plan's own state at 0.4 s, integrated here by RK4 of
    # v' = psi_dot e_z x v in 1 ms steps (1e-9 m: RK4's error at this step).
    taus = 0.05 * np.arange(21)
    w, v = 0.3, 2.0
    states = np.zeros((21, NX))
    states[:, 0] = v / w * np.sin(w * taus)
    states[:, 1] = v / w * (1.0 - np.cos(w * taus))
    states[:, 2] = -10.0 - 0.1 * taus
    states[:, 8] = w * taus
    plan = fit_plan(0.0, states, 0.05)
    x = states[0].copy()
    x[3:6] = (v, 0.0, -0.1)
    trusted, _ = plan_forecast(plan, x, 0.0, 0.0, 20, 0.05)
    nodes, rates = plan_forecast(plan, x, 0.0, 0.0, 20, 0.05, trust_s=0.4)
    early = taus <= 0.4 + 1e-12
    np.testing.assert_allclose(nodes[early], trusted[early], atol=1e-12)
    val, rate, _ = plan.sample(np.array([0.0, 0.4]))
    d_pos, d_vel = x[0:3] - val[0, 0:3], x[3:6] - rate[0, 0:3]  # the anchoring offsets, carried along
    p, vel, yaw_rate = val[1, 0:3].copy(), rate[1, 0:3].copy(), rate[1, 3]

    def deriv(y):
        return np.array([y[3], y[4], y[5], -yaw_rate * y[4], yaw_rate * y[3], 0.0])

    y, h, t = np.concatenate([p, vel]), 1e-3, 0.4
    for i in np.flatnonzero(~early):
        while t < taus[i] - 1e-12:
            k1 = deriv(y)
            k2 = deriv(y + 0.5 * h * k1)
            k3 = deriv(y + 0.5 * h * k2)
            k4 = deriv(y + h * k3)
            y, t = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), t + h
        np.testing.assert_allclose(nodes[i, 0:3], y[0:3] + d_pos + taus[i] * d_vel, atol=1e-9)
        np.testing.assert_allclose(nodes[i, 3:6], y[3:6] + d_vel, atol=1e-9)
        np.testing.assert_allclose(rates[i, 3:5], [-yaw_rate * y[4], yaw_rate * y[3]], atol=1e-9)
        assert nodes[i, 8] == pytest.approx(val[1, 3] + x[8] - val[0, 3] + yaw_rate * (taus[i] - 0.4), abs=1e-12)
    # The plan is a turn at 0.3 rad/s to its fit's accuracy, so the steady
    # turn stays on it: within 1 cm of the arc over the untrusted 0.6 s.
    assert np.max(np.abs(nodes[:, 0:2] - states[:, 0:2])) < 0.01


def test_plan_refuses_what_it_cannot_be():
    with pytest.raises(ValueError, match="control points"):
        Plan(0.0, 1.0, np.zeros((N_POINTS - 1, 4)))
    with pytest.raises(ValueError, match="duration"):
        Plan(0.0, 0.0, np.zeros((N_POINTS, 4)))
    assert fit_plan(0.0, np.zeros((21, NX)), 1e-4) is None  # a horizon just (re)started
    bad = np.zeros((21, NX))
    bad[3, 0] = math.nan
    assert fit_plan(0.0, bad, 0.05) is None


def _straight(t0: float, offset: float = 0.0, yaw_turns: int = 0) -> Plan:
    """A plan at 1.5 m/s north and 0.2 rad/s of yaw from t0 (a straight line
    in time, so sampling past its end loses nothing)."""
    taus = 0.05 * np.arange(21)
    states = np.zeros((21, NX))
    states[:, 0] = 1.5 * (t0 + taus) + offset
    states[:, 3] = 1.5
    states[:, 8] = 0.2 * (t0 + taus) + 2 * math.pi * yaw_turns
    return fit_plan(t0, states, 0.05)


def test_blending_the_same_trajectory_changes_nothing():
    # Reference: the new plan itself, when the previous one is the same
    # motion planned a step earlier (and on another branch of yaw): equal to
    # the least-squares fit's rounding, 1e-9.
    blended = blend_plan(_straight(10.0, yaw_turns=1), _straight(10.01), 0.01, 0.1)
    np.testing.assert_allclose(blended.points, _straight(10.01).points, atol=1e-9)


def test_blend_moves_the_shape_by_the_first_order_weight():
    # Reference, analytic: a previous plan 0.2 m ahead moves every control
    # point by (1 - w) 0.2 m with w = 1 - exp(-dt / T) (dt 0.01 s, T 0.03 s).
    prev, new = _straight(10.0, offset=0.2), _straight(10.01)
    w = 1.0 - math.exp(-0.01 / 0.03)
    blended = blend_plan(prev, new, 0.03, 0.1)
    np.testing.assert_allclose(blended.points[:, 0] - new.points[:, 0], (1.0 - w) * 0.2, atol=1e-9)
    np.testing.assert_allclose(blended.points[:, 1:], new.points[:, 1:], atol=1e-9)
    assert blended.t_s == new.t_s and blended.duration_s == new.duration_s


def test_blend_starts_afresh_after_a_gap_or_when_off():
    prev, new = _straight(10.0, offset=0.2), _straight(10.5)
    assert blend_plan(prev, new, 0.03, 0.1) is new  # 0.5 s apart: a hold, not a step
    off = _straight(10.01)
    assert blend_plan(prev, off, 0.0, 0.1) is off
    assert blend_plan(None, off, 0.03, 0.1) is off and blend_plan(prev, None, 0.03, 0.1) is None
    assert blend_plan(_straight(10.02), off, 0.03, 0.1) is off  # an older "new": nothing to blend


def test_fit_and_blend_kernels_match_their_numpy_formulation(rng):
    # Reference: the same least squares written with numpy (np.unwrap, the
    # pseudo-inverse of the Bernstein basis, Plan.sample for the old plan),
    # on a noisy rollout whose yaw is wrapped to (-pi, pi] as a state
    # filter gives it: only summation order differs, 1e-12.
    taus = 0.05 * np.arange(21)
    states = rng.normal(0.0, 1.0, (21, NX)).cumsum(axis=0)
    states[:, 8] = np.angle(np.exp(1j * (3.0 + 2.0 * taus + rng.normal(0.0, 0.05, 21))))
    basis_inv = np.linalg.pinv(bernstein(np.arange(21) / 20))
    data = np.column_stack([states[:, 0:3], np.unwrap(states[:, 8])])
    plan = fit_plan(2.0, states, 0.05)
    np.testing.assert_allclose(plan.points, basis_inv @ data, rtol=1e-12, atol=1e-12)
    prev = fit_plan(1.99, states[::-1], 0.05)
    n1 = 2 * N_POINTS + 1
    old, _, _ = prev.sample(0.01 + np.arange(n1) * (1.0 / (n1 - 1)))
    old[:, 3] += 2.0 * math.pi * round((plan.points[0, 3] - old[0, 3]) / (2.0 * math.pi))
    w = 1.0 - math.exp(-0.01 / 0.03)
    expected = w * plan.points + (1.0 - w) * (np.linalg.pinv(bernstein(np.arange(n1) / (n1 - 1))) @ old)
    np.testing.assert_allclose(blend_plan(prev, plan, 0.03, 0.1).points, expected, rtol=1e-12, atol=1e-12)


def test_the_plan_a_controller_shares_is_the_fit_of_its_rollout_blended(params):
    # Reference: the composition the fused kernel stands for, written with
    # the separate steps: blend_plan(prev, fit_plan(t, planned_states(x))),
    # on a flown horizon; only summation order differs, 1e-12.
    config = ControllerConfig()
    ctrl = make_controller(params, config, L_ALPHA, np.array([4.0, math.pi, 0.0, 0.0]), 4.0)
    x = np.zeros(NX)
    x[2], x[3] = -10.0, 1.0
    leader = x.copy()
    leader[0] += 4.0
    for k in range(150):  # 1.5 s: the horizon has grown past the length worth sharing
        nodes, rates = constant_velocity_forecast(leader[None], ctrl.ocp.n_steps, ctrl.ocp.dtau, np.zeros(1))
        ctrl.update(k * 0.01, x, nodes, 0.01, leader_rates=rates)
    dtau, states = ctrl.planned_states(x)
    prev = fit_plan(1.48, states[::-1], dtau)
    for before in (None, prev):
        want = blend_plan(before, fit_plan(1.49, states, dtau), 0.01, 0.1)
        got = ctrl.shared_plan(1.49, x, before, 0.01, 0.1)
        assert (got.t_s, got.duration_s) == (want.t_s, want.duration_s)
        np.testing.assert_allclose(got.points, want.points, rtol=1e-12, atol=1e-12)
    assert ctrl.shared_plan(1.49, np.full(NX, np.nan), None, 0.01, 0.1) is None  # a rollout that is not finite


@pytest.mark.parametrize("scheme", [L_ALPHA, L_L])
def test_slot_velocity_reference_keeps_f_the_gradient_of_j(params, rng, scheme):
    # Reference: central differences of J (as tests/core/test_ocp.py does for
    # the rest of F), with leaders turning at 0.3 rad/s so the slot term acts.
    desired = {L_ALPHA: [3.0, np.pi, 0.0, 0.0], L_L: [3.0, 3.0, np.pi / 2, 0.0]}[scheme]
    config = ControllerConfig(horizon_steps=6, saturate=False)
    assert config.leader_forecast == "horizon" and config.slot_velocity
    ocp = make_problem(params, config, scheme, np.array(desired), 3.0)
    assert ocp.slot_velocity
    lead = np.zeros((2, NX))
    lead[1, 1] = 3.0
    lead[:, 3], lead[:, 11] = 0.8, 0.3
    leaders, _ = constant_velocity_forecast(lead[: 2 if scheme == L_L else 1], ocp.n_steps, ocp.dtau)
    x0 = random_state(rng, 0.3)
    x0[0] -= 2.5
    x0[3:6] += (0.5, -0.4, 0.1)
    U = ocp.initial_guess(params.hover_input) + 0.05 * rng.normal(size=ocp.size)
    F, _ = ocp.residual(x0, U, leaders, desired)
    h = 1e-6
    grad = np.array(
        [
            (ocp.residual(x0, U + h * e, leaders, desired)[1] - ocp.residual(x0, U - h * e, leaders, desired)[1])
            / (2 * h)
            for e in np.eye(ocp.size)
        ]
    )
    # F is dJ/dU / dtau; central differences leave ~1e-8 (as in test_ocp).
    assert np.abs(F * ocp.dtau - grad).max() < 1e-6 * max(1.0, np.abs(grad).max())
    # The term matters: without it F differs.
    plain = make_problem(
        params, ControllerConfig(horizon_steps=6, saturate=False, slot_velocity=False), scheme, np.array(desired), 3.0
    )
    assert np.abs(plain.residual(x0, U, leaders, desired)[0] - F).max() > 1e-4
