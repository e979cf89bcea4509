"""Controllers around the World in one process (sim_backend.inprocess), both schemes."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core.design import ControllerConfig
from companion.core.dynamics import hover_trim
from companion.core.formation import L_ALPHA, L_L
from companion.mav.protocol import Role
from sim_backend.inprocess import Vehicle, fly

ROOT = Path(__file__).resolve().parents[2]


def _group(params, scheme: str, truth_scale: float = 1.0):
    """Leaders hovering 10 m above the ground; the follower 1 m and 30 deg off its slot."""
    trim = hover_trim(params).state
    trim[2] = -10.0
    off = np.array([math.cos(math.radians(45)), math.sin(math.radians(45))])  # 1 m, diagonal
    truth = params.perturbed(truth_scale, truth_scale)
    if scheme == "l-alpha":
        slot = np.array([-3.0, 0.0])
        x = trim.copy()
        x[:2] = slot + off
        x[8] = math.radians(30)
        return [
            Vehicle(params, params, trim),
            Vehicle(truth, params, x, Role(L_ALPHA, (1,), (3.0, math.pi, 0.0, 0.0))),
        ]
    lead2 = trim.copy()
    lead2[1] = 3.0
    slot = np.array([-1.5 * math.sqrt(3), 1.5])  # equilateral, beta = +90 deg
    x = trim.copy()
    x[:2] = slot + off
    x[8] = math.radians(30)
    return [
        Vehicle(params, params, trim),
        Vehicle(params, params, lead2),
        Vehicle(truth, params, x, Role(L_L, (1, 2), (3.0, 3.0, math.pi / 2, 0.0))),
    ]


def _position_error(scheme: str, e: np.ndarray) -> np.ndarray:
    """Formation error as a displacement [m]: angles times their lever arm."""
    if scheme == "l-alpha":
        return np.sqrt(e[:, 0] ** 2 + (3.0 * e[:, 1]) ** 2 + e[:, 2] ** 2)
    rho = 1.5 * math.sqrt(3)
    return np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2 + (rho * e[:, 2]) ** 2)


@pytest.mark.parametrize("scheme", ["l-alpha", "l-l"])
def test_follower_converges_to_its_slot(params, scheme):
    log = fly(_group(params, scheme), 10.0)
    e = log.error[:, -1]
    pos = _position_error(scheme, e)
    assert pos[0] > 0.5  # it did start off its slot
    # The requirement: under 5 cm and 1 deg within 10 s -- and it stays there.
    after = log.t >= 9.0
    assert pos[after].max() < 0.05
    assert np.degrees(np.abs(e[after, 3])).max() < 1.0
    if scheme == "l-alpha":
        assert np.degrees(np.abs(e[after, 1])).max() < 1.0


@pytest.mark.parametrize("scale", [1.2, 0.8])
@pytest.mark.parametrize("scheme", ["l-alpha", "l-l"])
def test_follower_converges_with_20_percent_parameter_mismatch(params, scheme, scale):
    """Plant mass and inertia 20% off the model. The offset-free observer
    removes the steady offset; the bound is on the transient and the tail:
    measured max 0.30 m during the first seconds (the thrust deficit before
    the observer has it) and < 2 cm after 8 s; asserted with margin."""
    log = fly(_group(params, scheme, scale), 12.0)
    e = log.error[:, -1]
    pos = _position_error(scheme, e)
    assert np.all(np.isfinite(pos))
    assert pos.max() < 1.2  # no excursion beyond the initial 1 m offset plus 0.2 m
    tail = log.t >= 8.0
    assert pos[tail].max() < 0.05
    assert np.degrees(np.abs(e[tail, 3])).max() < 1.0


def test_collision_potential_keeps_distance(params):
    """The follower's slot is where a hovering neighbour sits: with the
    potential (r_s = 1.5 m) it stops short; without, it flies into it."""
    from companion.core.design import make_controller
    from companion.core.prediction import constant_velocity_forecast
    from sim_backend.plant import transition

    trim = hover_trim(params).state
    neighbour = trim.copy()
    neighbour[0] = -3.0  # on the slot
    results = {}
    for weight in (0.0, 200.0):
        config = ControllerConfig(collision_weight=weight, collision_radius_m=1.5)
        ctl = make_controller(params, config, 1, np.array([3.0, math.pi, 0.0, 0.0]))
        x = trim.copy()
        x[0], x[1] = -3.0, 3.0
        lead_nodes, _ = constant_velocity_forecast(trim[None], ctl.ocp.n_steps, ctl.ocp.dtau)
        obst, _ = constant_velocity_forecast(neighbour[None], ctl.ocp.n_steps, ctl.ocp.dtau)
        dmin = np.inf
        for k in range(800):
            u, _ = ctl.update(k * 0.01, x, lead_nodes, 0.01, obstacles=obst[:, :, :3])
            x = transition(x, u, params, 0.01)
            dmin = min(dmin, float(np.linalg.norm(x[:3] - neighbour[:3])))
        results[weight] = dmin
    assert results[0.0] < 0.2  # it would sit on the neighbour
    assert results[200.0] > 1.0  # the potential holds it off (soft: inside r_s)


def test_numpy_fallback_flies_without_numba(tmp_path):
    """HELIFORM_NO_NUMBA=1 runs the same kernels as plain Python."""
    code = (
        "import math, numpy as np\n"
        "from companion.core.jit import HAVE_NUMBA\n"
        "assert not HAVE_NUMBA\n"
        "from companion.config.loader import load_heli_params\n"
        "from companion.core.design import ControllerConfig\n"
        "from sim_backend.inprocess import fly, Vehicle\n"
        "from companion.mav.protocol import Role\n"
        "from companion.core.dynamics import hover_trim\n"
        "p = load_heli_params(); t = hover_trim(p).state; t[2] = -10.0; x = t.copy(); x[0] = -2.5\n"
        "log = fly([Vehicle(p, p, t), Vehicle(p, p, x, Role(1, (1,), (3.0, math.pi, 0.0, 0.0)))], 0.3,"
        " ControllerConfig(horizon_steps=10))\n"
        "assert np.all(np.isfinite(log.x))\n"
        "print('ok', np.nanmedian(log.solve_time_s))\n"
    )
    env = {**os.environ, "HELIFORM_NO_NUMBA": "1"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")
