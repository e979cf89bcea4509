"""Get every controller kernel ready before the first real update.

On a warm numba cache this loads the machine code (about a second); on a
cold one it compiles it (about a minute on a 2-core x86 machine, minutes on
a board). Programs call it once before they fly: ``heliform-companion
prepare``, the ground station before it starts a flight's companions, and
each companion before it answers as ready.
"""

from __future__ import annotations

import math
import time

import numpy as np

from companion.core.design import ControllerConfig, make_controller
from companion.core.dynamics import hover_trim, rotation
from companion.core.formation import L_ALPHA, L_L, TRACK, error_into, formation_output
from companion.core.params import HeliParams
from companion.core.path import PathSpec, VirtualLeader
from companion.core.plan import N_POINTS, Plan, plan_forecast, shared_plan
from companion.core.prediction import constant_velocity_forecast
from companion.core.state import NX
from companion.core.target import FormationTarget


def warm_up(params: HeliParams, config: ControllerConfig, period: float) -> float:
    """Every kernel of the core that a program calls, once: one update of
    each scheme on a throwaway controller, and the kernels called directly
    around it (the formation outputs and errors, the leaders' forecast, the
    target's transition, the rotation the shared states use, the hover
    trim, the rollout a leader shares, its fit and smoothing, the group
    leader's forecast of its path). numba caches
    each kernel on its own, and a kernel compiled only inlined into the
    update is still cold when called directly: left out, a companion
    compiled it at its first step, seconds in which it did not answer.
    Returns the seconds it took."""
    t0 = time.perf_counter()
    x = np.zeros(NX)
    x[2] = -10.0
    rotation(0.1, 0.2, 0.3)
    hover_trim(params)
    # The group leader's forecast of its path (a line, a corner, a line).
    VirtualLeader(PathSpec(((0.0, 0.0, -10.0), (20.0, 0.0, -10.0), (20.0, 20.0, -10.0)))).states(np.arange(3.0))
    for scheme, desired, n_leaders in (
        (TRACK, (0.0, 0.0, 0.0, 0.0), 1),
        (L_ALPHA, (4.0, math.pi, 0.0, 0.0), 1),
        (L_L, (4.0, 4.0, math.pi / 3, 0.0), 2),
    ):
        ctrl = make_controller(params, config, scheme, np.array(desired), 4.0)
        leaders = np.repeat(x[None, :], n_leaders, axis=0)
        leaders[:, 0] += 4.0 + 4.0 * np.arange(n_leaders)
        nodes, rates = constant_velocity_forecast(leaders, ctrl.ocp.n_steps, ctrl.ocp.dtau, np.zeros(n_leaders))
        ctrl.update(0.0, x, nodes, period, leader_rates=rates)
        ctrl.planned_states(x)
        # The plan a leader shares, fitted and then blended, on a horizon long
        # enough to be shared (at t = 0 it has no length yet).
        ocp, buffers = ctrl.ocp, (np.empty((ctrl.ocp.n_steps + 1, NX)), np.empty((ctrl.ocp.n_steps + 1, NX)))
        for prev in (None, Plan(0.0, 1.0, np.zeros((N_POINTS, 4)))):
            shared_plan(prev, period, x, ctrl.U, ocp.block, 0.05, ocp.model.packed, np.zeros(6), 0.01, 1.0, *buffers)
        plan_forecast(Plan(0.0, 1.0, np.zeros((N_POINTS, 4))), x, 0.0, 0.0, ctrl.ocp.n_steps, ctrl.ocp.dtau)
        target = FormationTarget(scheme, np.array(desired), start=np.array(desired), t_start=0.0, duration=1.0)
        if scheme != TRACK:
            y, _ = formation_output(scheme, x, nodes[:, 0], params, config.yaw_relative)
            error_into(scheme, y, target.at(0.5), np.empty(4))
    return time.perf_counter() - t0
