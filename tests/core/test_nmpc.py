"""The controllers' behaviour at their API: start, continuation, options, faults."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.core.design import ControllerConfig, make_controller
from companion.core.dynamics import hover_trim
from companion.core.formation import L_ALPHA
from companion.core.prediction import constant_velocity_forecast
from companion.core.target import FormationTarget
from sim_backend.plant import transition

DESIRED = np.array([3.0, np.pi, 0.0, 0.0])


def _setup(params, **changes):
    config = dataclasses.replace(ControllerConfig(), **changes)
    ctl = make_controller(params, config, L_ALPHA, DESIRED)
    lead = hover_trim(params).state
    nodes, rates = constant_velocity_forecast(lead[None], ctl.ocp.n_steps, ctl.ocp.dtau)
    x = lead.copy()
    x[0], x[1] = -2.5, 0.4
    return ctl, nodes, rates, x


def _fly(ctl, params, nodes, x, steps, dt=0.01):
    stats = []
    for k in range(steps):
        u, st = ctl.update(k * dt, x, nodes, dt)
        stats.append(st)
        x = transition(x, u, params, dt)
    return x, stats


def test_start_is_exact_and_constant_cost_afterwards(params):
    ctl, nodes, _, x = _setup(params)
    x, stats = _fly(ctl, params, nodes, x, 200)
    assert stats[0].initialized and stats[0].newton_iterations >= 1
    # Newton on the zero-length first horizon converges (Eq. 28's F(0) = 0).
    assert stats[0].f_norm < ctl.settings.newton_tol
    # Afterwards every update is 3 + k_max evaluations, never an iteration more.
    assert {s.f_evaluations for s in stats[1:]} == {3 + ctl.settings.k_max}
    assert all(not s.initialized for s in stats[1:])
    assert all(s.ok for s in stats)


def test_horizon_grows_to_its_final_length(params):
    ctl, nodes, _, x = _setup(params)
    _fly(ctl, params, nodes, x, 1)
    assert ctl.horizon_dt == pytest.approx(0.0, abs=1e-12)
    _fly(ctl, params, nodes, x, 500)
    # The second flight restarted nothing: T(t) = T_f (1 - exp(-rate t)) at
    # t = 4.99 s after the first update.
    assert ctl.horizon_dt == pytest.approx(ctl.ocp.dtau * -np.expm1(-4.99), rel=1e-9)


def test_outputs_respect_the_limits(params):
    ctl, nodes, _, x = _setup(params)
    x[0] = -8.0  # far off: the start asks for a lot
    lim = params.limits
    for k in range(100):
        u, _ = ctl.update(k * 0.01, x, nodes, 0.01)
        assert np.all(u >= lim.lower) and np.all(u <= lim.upper)
        x = transition(x, u, params, 0.01)


def test_non_finite_state_is_refused_without_touching_the_solution(params):
    ctl, nodes, _, x = _setup(params)
    _fly(ctl, params, nodes, x, 5)
    U = ctl.U.copy()
    bad = x.copy()
    bad[4] = np.nan
    u, st = ctl.update(0.05, bad, nodes, 0.01)
    assert not st.ok
    assert np.array_equal(ctl.U, U)
    assert np.all(np.isfinite(u))


def test_reset_restarts_with_newton(params):
    ctl, nodes, _, x = _setup(params)
    _fly(ctl, params, nodes, x, 5)
    ctl.reset()
    _, st = ctl.update(1.0, x, nodes, 0.01)
    assert st.initialized


def test_shift_moves_each_input_along_the_horizon():
    """The paper's shift (Section IV-B), u_i <- u(tau_i + s dtau) with the
    last step held, against numpy's linear interpolation of the same
    sequence (exact: the same two-point weights)."""
    from companion.core.cgmres.horizon import shift_core

    rng = np.random.default_rng(3)
    n_steps, nb = 12, 4
    for steps in (0.0, 0.25, 1.0, 2.6, 11.5, 40.0):
        U = rng.normal(size=n_steps * nb)
        want = np.empty_like(U)
        tau = np.minimum(np.arange(n_steps) + steps, n_steps - 1)
        for k in range(nb):
            want[k::nb] = np.interp(tau, np.arange(n_steps), U[k::nb])
        got = U.copy()
        shift_core(got, nb, steps)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14, err_msg=f"steps {steps}")


def test_paper_shift_option_moves_u_and_still_converges(params):
    """With the shift on, the controller flies a different solution (the
    option has an effect) and still brings the follower from 2.5 m off to
    its slot: every update ok, the distance to the slot under a tenth of
    the start's after 4 s (the unshifted one's is the reference)."""
    from companion.core.formation import formation_output

    def slot_error(x):
        y, _ = formation_output(L_ALPHA, x, hover_trim(params).state[None], params, True)
        return abs(y[0] - DESIRED[0]) + DESIRED[0] * abs(np.remainder(y[1] - DESIRED[1] + np.pi, 2 * np.pi) - np.pi)

    ends, inputs = {}, {}
    for shift in (True, False):
        ctl, nodes, _, x = _setup(params, shift=shift)
        start = slot_error(x)
        x, stats = _fly(ctl, params, nodes, x, 400)
        assert all(s.ok for s in stats), shift
        ends[shift] = slot_error(x)
        inputs[shift] = ctl.U.copy()
        assert ends[shift] < 0.1 * start, (shift, ends[shift], start)
    assert not np.allclose(inputs[True], inputs[False], rtol=0, atol=1e-9)


def test_target_transition_moves_desired_smoothly(params):
    tgt = FormationTarget(L_ALPHA, DESIRED)
    moved = tgt.transition_to(np.array([5.0, -np.pi + 0.2, 1.0, 0.5]), t_now=10.0, duration=4.0)
    assert np.allclose(moved.at(10.0), DESIRED)
    mid = moved.at(12.0)
    assert mid[0] == pytest.approx(4.0)
    # alpha goes the short way across +-pi: from pi towards -pi + 0.2 = pi + 0.2.
    assert mid[1] == pytest.approx(np.pi + 0.1)
    end = moved.at(14.0)
    assert end[0] == pytest.approx(5.0) and end[2] == pytest.approx(1.0)


def test_newton_baseline_solves_to_tolerance_every_step(params):
    config = ControllerConfig()
    ctl = make_controller(params, config, L_ALPHA, DESIRED, method="newton")
    lead = hover_trim(params).state
    nodes, _ = constant_velocity_forecast(lead[None], ctl.ocp.n_steps, ctl.ocp.dtau)
    x = lead.copy()
    x[0] = -2.5
    _, stats = _fly(ctl, params, nodes, x, 100)
    assert all(s.f_norm <= config.newton_tol for s in stats)


def test_leaders_of_wrong_shape_are_refused(params):
    ctl, nodes, _, x = _setup(params)
    with pytest.raises(ValueError, match="leaders must have shape"):
        ctl.update(0.0, x, nodes[0], 0.01)
