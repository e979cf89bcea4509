"""The truth plant without sockets: integration, ground, wind, draws."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from companion.config.scenario import GustSpec, TurbulenceSpec
from companion.core.dynamics import f_c, hover_trim
from sim_backend.plant import Plant, transition
from sim_backend.wind import Wind, gust_profile
from sim_backend.world import draw_truth


def test_rk4_matches_scipy_reference(params):
    x0 = hover_trim(params).state.copy()
    x0[3:6] = [1.0, -0.5, 0.2]
    x0[9:12] = [0.3, -0.2, 0.1]
    u = params.hover_input + np.array([0.01, -0.02, 0.5, 0.05])
    x = transition(x0, u, params, 1.0)
    ref = solve_ivp(lambda t, z: f_c(z, u, params), (0, 1.0), x0, rtol=1e-12, atol=1e-12, method="DOP853").y[:, -1]
    # RK4 at 2 ms: global error ~ C h^4 with h^4 = 1.6e-11; the fast attitude
    # modes (omega ~ 10 rad/s) make C ~ 1e2..1e3.
    assert np.abs(x - ref).max() < 1e-6


def test_hover_trim_holds_still(params):
    x0 = hover_trim(params).state.copy()
    x0[2] = -10.0
    x = transition(x0, params.hover_input, params, 10.0)
    assert np.abs(x - x0).max() < 1e-9


def test_ground_stops_a_fall_and_holds_until_lift(params):
    x0 = np.zeros(12)
    x0[2] = -2.0
    plant = Plant(params, x0)
    t = 0.0
    while not plant.on_ground and t < 5:
        plant.step(np.zeros(4), 0.01, np.zeros(6))
        t += 0.01
    # A fall against linear drag c: z(t) = g m/c t - g m^2/c^2 (1 - exp(-c t/m));
    # it touches down inside the last 10 ms step.
    g, m, c = params.gravity_mps2, params.mass_kg, params.drag_nspm[2]
    t_contact = brentq(lambda s: g * m / c * s - g * m * m / (c * c) * (1 - np.exp(-c * s / m)) - 2.0, 0.1, 2.0)
    assert t_contact <= t + 1e-9 <= t_contact + 0.01 + 1e-9
    assert plant.x[2] == 0.0 and np.all(plant.x[3:6] == 0.0)
    for _ in range(100):  # idle thrust: stays on the ground, never below
        plant.step(np.array([0, 0, 5.0, 0]), 0.01, np.zeros(6))
        assert plant.x[2] <= 0.0 and plant.on_ground
    plant.step(
        np.array([0.0, params.hover_input[1], 1.5 * params.hover_input[2], params.hover_input[3]]), 0.01, np.zeros(6)
    )
    assert plant.x[2] < 0.0 and not plant.on_ground  # lift-off


def test_gust_profile_is_a_smooth_window():
    g = GustSpec(20.0, 30.0, (0.0, 1.0, 0.0), ramp_s=1.0)
    assert gust_profile(19.9, g) == 0.0 and gust_profile(30.1, g) == 0.0
    assert gust_profile(25.0, g) == 1.0
    assert gust_profile(20.5, g) == pytest.approx(0.5)
    assert gust_profile(29.5, g) == pytest.approx(0.5)


def test_wind_is_seeded_and_targets_only_the_chosen():
    gust = GustSpec(0.0, 10.0, (1.0, 0.0, 0.0), ramp_s=0.0)
    turb = TurbulenceSpec(std_n=0.2, time_constant_s=1.0)

    def run(seed):
        w = Wind(3, gust, [False, True, True], turb, [True, True, False], np.random.default_rng(seed))
        out = []
        for _ in range(2000):
            w.advance(0.01)
            out.append([w.force(i) for i in range(3)])
        return np.array(out)

    a, b = run(5), run(5)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, run(6))
    # No gust on 0; 2 feels the gust (until t = 10 s) and no turbulence.
    assert np.all(np.abs(a[:999, 0, 0]) < 0.99)
    assert np.allclose(a[:999, 2], [1.0, 0.0, 0.0]) and np.allclose(a[1001:, 2], 0.0)
    # Gauss-Markov: stationary standard deviation std_n (2000 correlated samples: 25%).
    assert np.std(a[:, 0, :]) == pytest.approx(0.2, rel=0.25)


def test_truth_draws_stay_within_the_uncertainty(params, rng):
    for _ in range(50):
        t = draw_truth(params, 20.0, rng)
        assert 0.8 <= t.mass_kg / params.mass_kg <= 1.2
        assert 0.8 <= t.inertia[0, 0] / params.inertia[0, 0] <= 1.2
    assert draw_truth(params, 0.0, rng) is params
