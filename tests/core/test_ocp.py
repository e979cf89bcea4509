"""F(U) of Eq. (27) is the gradient of the discretized cost; its zero is the
minimizer that scipy finds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from support.numerics import random_state

from companion.core.design import ControllerConfig, make_problem
from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.core.ocp import reference
from companion.core.prediction import constant_velocity_forecast

DESIRED = {TRACK: [1.0, -0.5, 0.3, 0.2], L_ALPHA: [3.0, np.pi, 0.0, 0.0], L_L: [3.0, 3.0, np.pi / 2, 0.0]}


def _leaders(scheme: int, n_steps: int, dtau: float) -> np.ndarray:
    lead = np.zeros((2, 12))
    lead[1, 1] = 3.0
    lead[:, 3] = 0.5  # moving north at 0.5 m/s
    nodes, _ = constant_velocity_forecast(lead[: 2 if scheme == L_L else 1], n_steps, dtau)
    return nodes


@pytest.mark.parametrize("saturate", [False, True])
@pytest.mark.parametrize("scheme", [TRACK, L_ALPHA, L_L])
def test_residual_is_gradient_of_discrete_cost(params, rng, scheme, saturate):
    config = ControllerConfig(horizon_steps=8, saturate=saturate, collision_weight=5.0, collision_radius_m=2.0)
    ocp = make_problem(params, config, scheme, np.array(DESIRED[scheme]), 3.0)
    x0 = random_state(rng, 0.3)
    x0[0] -= 2.5
    leaders = _leaders(scheme, ocp.n_steps, ocp.dtau)
    obstacles = rng.normal(size=(2, ocp.n_steps + 1, 3))
    U = ocp.initial_guess(params.hover_input) + 0.05 * rng.normal(size=ocp.size)
    F, _ = ocp.residual(x0, U, leaders, DESIRED[scheme], obstacles=obstacles)
    h = 1e-6
    grad = np.array(
        [
            (
                ocp.residual(x0, U + h * e, leaders, DESIRED[scheme], obstacles=obstacles)[1]
                - ocp.residual(x0, U - h * e, leaders, DESIRED[scheme], obstacles=obstacles)[1]
            )
            / (2 * h)
            for e in np.eye(ocp.size)
        ]
    )
    # F is dJ/dU divided by dtau (docs/model.md). Central differences of J
    # (~1..100) carry O(h^2) truncation and ~1e-16 J / h roundoff: ~1e-8.
    assert np.abs(F * ocp.dtau - grad).max() < 1e-6 * max(1.0, np.abs(grad).max())
    # The collision potential was active somewhere, or this test proves less.
    assert np.any(np.linalg.norm(obstacles[..., :3] - x0[:3], axis=-1) < 2.0)


@pytest.mark.parametrize("scheme", [L_ALPHA, L_L])
def test_cgmres_solution_is_scipy_minimizer(params, scheme):
    """Without bounds the problem is an unconstrained minimization of J. Fly
    C/GMRES for 0.5 s (model = plant), then compare its U with scipy's BFGS
    minimizer of the same J at the state reached."""
    from companion.core.design import make_controller
    from sim_backend.plant import transition

    config = ControllerConfig(
        horizon_steps=10, saturate=False, horizon_growth_rate=0.0, newton_tol=1e-10, offset_free=False
    )
    desired = np.array(DESIRED[scheme])
    ctl = make_controller(params, config, scheme, desired, 3.0)
    x = np.zeros(12)
    x[0], x[1] = (-2.5, 0.3) if scheme == L_ALPHA else (-2.3, 1.8)
    static = _leaders(scheme, ctl.ocp.n_steps, ctl.ocp.dtau) * [1, 1, 1, 0, 0, 0, 1, 1, 1, 1, 1, 1]
    leaders = np.repeat(static[:, :1], ctl.ocp.n_steps + 1, axis=1)  # hovering leaders
    dt = 0.01
    for k in range(51):
        u, _stats = ctl.update(k * dt, x, leaders, dt)
        if k < 50:
            x = transition(x, u, params, dt)
    ocp = ctl.ocp
    ref = reference(params, float(x[8]))

    def cost(U):
        F, J = ocp.residual(x, U, leaders, desired, uref=ref[:4])
        return J, F * ocp.dtau

    res = minimize(
        cost, ocp.initial_guess(params.hover_input), jac=True, method="BFGS", options={"gtol": 1e-10, "maxiter": 5000}
    )
    assert np.linalg.norm(res.jac) < 1e-6
    # Distance between two near-stationary points of a convex-near-optimum J:
    # |dU| <= (|g_cg| + |g_scipy|) / lambda_min(Hessian), Hessian by differences.
    g_cg = cost(ctl.U)[1]
    h = 1e-6
    hess = np.array([(cost(res.x + h * e)[1] - cost(res.x - h * e)[1]) / (2 * h) for e in np.eye(ocp.size)])
    lam_min = np.linalg.eigvalsh(0.5 * (hess + hess.T))[0]
    assert lam_min > 0.0  # a strict local minimum
    bound = (np.linalg.norm(g_cg) + np.linalg.norm(res.jac)) / lam_min
    assert np.linalg.norm(ctl.U - res.x) <= 1.5 * bound + 1e-9
    # The eigenvalue bound is loose (the gradient error sits in stiff
    # directions): measured 5e-5 relative here; 1e-3 still fails a broken
    # continuation by orders of magnitude.
    assert np.linalg.norm(ctl.U - res.x) < 1e-3 * np.linalg.norm(res.x)
