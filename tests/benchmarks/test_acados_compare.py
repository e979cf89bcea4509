"""The acados comparison solves heliform's OCP, and its closed loop converges like C/GMRES.

acados is an optional extra (``comma-deps-acados``): without it these tests
skip. The first run compiles two solvers (about 10 s each) into the
benchmark's git-ignored build folder; later runs load them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("acados")
casadi = pytest.importorskip("casadi")

from benchmarks.acados import compare  # noqa: E402
from benchmarks.acados.formation_ocp import (  # noqa: E402
    NP,
    NP_LL,
    P_GEO,
    P_GEO2,
    P_YD,
    AcadosFollower,
    SolverConfig,
    casadi_fc,
    casadi_l_alpha_error,
    casadi_l_l_error,
    wrap,
)
from companion.config.loader import load_heli_params  # noqa: E402
from companion.core.design import ControllerConfig, make_controller  # noqa: E402
from companion.core.dynamics import f_c, hover_trim  # noqa: E402
from companion.core.formation import GEO, L_ALPHA, L_L, formation_output, leader_geometry  # noqa: E402
from companion.core.prediction import constant_velocity_forecast  # noqa: E402

CONFIGS = [
    SolverConfig("FULL_CONDENSING_HPIPM", None, 1),
    SolverConfig("PARTIAL_CONDENSING_HPIPM", 5, 1),
]


@pytest.fixture(scope="module")
def params():
    return load_heli_params()


def test_casadi_model_is_heliforms_f_c(params):
    # Reference: heliform's compiled f_c (Eqs. 1-6). Same arithmetic in another
    # order (and heliform's own sincos, 1 ulp): 1e-13 relative is rounding.
    x, u, d = casadi.SX.sym("x", 12), casadi.SX.sym("u", 4), casadi.SX.sym("d", 6)
    fun = casadi.Function("f", [x, u, d], [casadi_fc(casadi, x, u, d, params)])
    rng = np.random.default_rng(7)
    for _ in range(100):
        xs = rng.normal(size=12)
        xs[6:8] *= 0.5
        us = 3.0 * rng.normal(size=4)
        ds = rng.normal(size=6)
        expected = f_c(xs, us, params, ds)
        got = np.asarray(fun(xs, us, ds)).ravel()
        assert np.max(np.abs(got - expected)) <= 1e-13 * (1.0 + np.max(np.abs(expected)))


def test_casadi_outputs_are_heliforms_l_alpha_errors(params):
    # Reference: formation_output (Eqs. 7-11, yaw relative) minus y_d, angles
    # wrapped; 1e-12 rad/m is rounding of the atan2 of a rotated pair.
    x, p = casadi.SX.sym("x", 12), casadi.SX.sym("p", NP)
    fun = casadi.Function("e", [x, p], [casadi_l_alpha_error(casadi, x, p, params)])
    rng = np.random.default_rng(8)
    for _ in range(100):
        xs = rng.normal(size=12)
        xs[:3] *= 3.0
        xs[6:8] *= 0.5
        xs[8] = rng.uniform(-4.0, 4.0)
        lead = rng.normal(size=12)
        lead[6:8] *= 0.3
        lead[8] = rng.uniform(-4.0, 4.0)
        yd = np.array([3.0, rng.uniform(-4.0, 4.0), 0.5, rng.uniform(-1.0, 1.0)])
        pv = np.zeros(NP)
        pv[P_GEO : P_GEO + GEO] = leader_geometry(lead[None], params)[0]
        pv[P_YD : P_YD + 4] = yd
        y, _ = formation_output(L_ALPHA, xs, lead[None], params, True)
        e = y - yd
        e[1], e[3] = wrap(e[1]), wrap(e[3])
        assert np.max(np.abs(np.asarray(fun(xs, pv)).ravel() - e)) <= 1e-12


def test_casadi_outputs_are_heliforms_l_l_errors(params):
    # Reference: formation_output (Eqs. 12-17, signed beta, yaw relative to
    # leader 1) minus y_d, angles wrapped; 1e-12 is rounding.
    x, p = casadi.SX.sym("x", 12), casadi.SX.sym("p", NP_LL)
    fun = casadi.Function("e", [x, p], [casadi_l_l_error(casadi, x, p, params)])
    rng = np.random.default_rng(9)
    for _ in range(100):
        xs = rng.normal(size=12)
        xs[:3] *= 3.0
        xs[6:8] *= 0.5
        xs[8] = rng.uniform(-4.0, 4.0)
        leads = rng.normal(size=(2, 12))
        leads[:, :3] *= 3.0
        leads[:, 6:8] *= 0.3
        yd = np.array([3.0, 3.0, rng.uniform(-4.0, 4.0), rng.uniform(-1.0, 1.0)])
        geo = leader_geometry(leads, params)
        pv = np.zeros(NP_LL)
        pv[P_GEO : P_GEO + GEO] = geo[0]
        pv[P_GEO2 : P_GEO2 + GEO] = geo[1]
        pv[P_YD : P_YD + 4] = yd
        y, _ = formation_output(L_L, xs, leads, params, True)
        e = y - yd
        e[2], e[3] = wrap(e[2]), wrap(e[3])
        assert np.max(np.abs(np.asarray(fun(xs, pv)).ravel() - e)) <= 1e-12


def test_both_solvers_find_the_same_optimum(params):
    # The same OCP solved to convergence by both: heliform's Newton baseline
    # on the full horizon (|F| < 1e-10) and acados's Gauss-Newton SQP-RTI
    # iterated at one state. They differ only in how the bounds enter (hard
    # bounds against dummy inputs with r_v = 0.01, inactive here), which moves
    # the optimum by ~1e-5 N: 1e-3 N / N m is far below any input's effect and
    # far above that gap.
    cfg = ControllerConfig()
    trim = hover_trim(params).state
    x0 = compare.follower_start(trim)
    nodes, rates = constant_velocity_forecast(trim, cfg.horizon_steps, cfg.horizon_dt_s)
    newton_cfg = replace(cfg, horizon_growth_rate=0.0, offset_free=False, newton_tol=1e-10, newton_max_iter=100)
    newton = make_controller(params, newton_cfg, L_ALPHA, compare.DESIRED, method="newton")
    u_newton, st = newton.update(0.0, x0, nodes, 0.01, leader_rates=rates)
    assert st.f_norm < 1e-9
    follower = AcadosFollower(params, cfg, compare.DESIRED, CONFIGS[0])
    for _ in range(30):
        u_acados, ast = follower.update(0.0, x0, nodes, 0.0, rates)
        assert ast.status == 0
    np.testing.assert_allclose(u_acados, u_newton, rtol=0.0, atol=1e-3)
    horizon = np.array([follower.solver.get(i, "u") for i in range(cfg.horizon_steps)])
    np.testing.assert_allclose(horizon, newton.U.reshape(cfg.horizon_steps, -1)[:, :4], rtol=0.0, atol=1e-3)


def test_both_solvers_find_the_same_l_l_optimum(params):
    # As above for l-l between two hovering leaders 3 m apart (same reference, tolerance and reason).
    cfg = ControllerConfig()
    trim = hover_trim(params).state
    x0 = compare.follower_start(trim, L_L)
    leaders = compare.leader_states(L_L, "hover", trim, 0.0)
    nodes, rates = constant_velocity_forecast(leaders, cfg.horizon_steps, cfg.horizon_dt_s)
    newton_cfg = replace(cfg, horizon_growth_rate=0.0, offset_free=False, newton_tol=1e-10, newton_max_iter=100)
    sep = compare.LEADER_SEPARATION_M
    newton = make_controller(params, newton_cfg, L_L, compare.DESIRED_LL, sep, method="newton")
    u_newton, st = newton.update(0.0, x0, nodes, 0.01, leader_rates=rates)
    assert st.f_norm < 1e-9
    follower = AcadosFollower(params, cfg, compare.DESIRED_LL, CONFIGS[0], scheme=L_L, leader_separation_m=sep)
    for _ in range(30):
        u_acados, ast = follower.update(0.0, x0, nodes, 0.0, rates)
        assert ast.status == 0
    np.testing.assert_allclose(u_acados, u_newton, rtol=0.0, atol=1e-3)


def test_short_closed_loop_comparison_converges_and_lists_every_configuration():
    k = ControllerConfig().k_max
    result = compare.run("hover", duration_s=6.0, settle_s=5.0, block=10, configs=CONFIGS, heliform_k_max=(k,))
    rows = {r["name"]: r for r in result["rows"]}
    # Every configuration, plus the first one once more through acados's Python API.
    expected = {f"heliform C/GMRES k_max={k} (default)", f"acados {CONFIGS[0].label} [Python API]"}
    expected |= {f"acados {c.label}" for c in CONFIGS}
    assert set(rows) == expected
    table = compare.format_table(result)
    for name in expected:
        assert name in table
    hf = rows[f"heliform C/GMRES k_max={k} (default)"]
    # Both start 1 m off the slot. After 6 s both are within 2 cm of it (the
    # slot distance falls below 5 cm at about 1.6 s for acados and 2.8 s for
    # C/GMRES, whose horizon grows from zero), and within 2 cm of each other.
    for name, r in rows.items():
        assert r["failures"] == 0, name
        assert r["final_error_m"] < 0.02, name
        assert abs(r["final_error_m"] - hf["final_error_m"]) < 0.02, name
        assert math.isfinite(r["settle_time_s"]) and r["settle_time_s"] < 5.0, name
        assert 0.0 < r["solver_median_us"] <= r["solver_p99_us"]
        assert r["whole_median_us"] >= r["solver_median_us"] * 0.9, name
    assert result["verdict"]["acados_fastest_whole"] in rows


def test_the_grid_covers_every_qp_solver_condensing_and_integrator_of_the_build():
    from benchmarks.acados.formation_ocp import available_qp_solvers

    available = available_qp_solvers()
    assert {"FULL_CONDENSING_HPIPM", "PARTIAL_CONDENSING_HPIPM"} <= set(available)
    grid = compare.solver_grid(available, 20)
    labels = [c.label for c in grid]
    assert len(labels) == len(set(labels)), "two configurations share a label"
    assert {c.qp_solver for c in grid} == set(available)
    assert {c.cond_n for c in grid if c.qp_solver == "PARTIAL_CONDENSING_HPIPM"} >= {2, 5, 10, 20}
    assert {c.integrator_stages for c in grid if c.integrator == "ERK"} == {1, 2, 4}
    assert any(c.integrator == "DISCRETE" for c in grid)
    assert {c.hpipm_mode for c in grid} >= {"BALANCE", "SPEED", "SPEED_ABS"}
