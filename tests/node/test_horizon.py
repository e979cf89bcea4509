"""Shared horizons in the companion: the plan travels with the state, and a
follower forecasts from it while it is fresh, at constant velocity when not."""

from __future__ import annotations

import math
import select
import socket
from dataclasses import replace

import numpy as np
import pytest

from companion.core.design import ControllerConfig
from companion.core.formation import L_ALPHA
from companion.core.plan import Plan, fit_plan, plan_forecast
from companion.core.prediction import constant_velocity_forecast
from companion.core.state import NX
from companion.mav.codec import Codec
from companion.mav.protocol import COMPANION_COMPID, Role, plan_to_bezier
from companion.node.control_step import ControlStep, LeaderData
from companion.node.network import FormationNetwork


def _sock() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _braking_plan(t0: float) -> tuple[np.ndarray, Plan]:
    taus = 0.05 * np.arange(21)
    states = np.zeros((21, NX))
    states[:, 0] = 1.5 * taus - 0.75 * taus**2
    states[:, 2] = -10.0
    states[:, 3] = 1.5 - 1.5 * taus
    return states[0], fit_plan(t0, states, 0.05)


def _drain_until(net: FormationNetwork, done, tries: int = 200) -> None:
    sel_sock = net.sock
    for _ in range(tries):
        select.select([sel_sock], [], [], 0.05)
        net.drain(0.0)
        if done():
            return
    raise AssertionError("nothing arrived")


def test_the_plan_goes_in_the_states_datagram_and_is_kept_per_peer():
    a, b = _sock(), _sock()
    try:
        leader = FormationNetwork(a, Codec(1, COMPANION_COMPID), 1, [], 0.01)
        follower = FormationNetwork(b, Codec(2, COMPANION_COMPID), 2, [], 0.01)
        leader.subscribers[b.getsockname()] = math.inf
        x, plan = _braking_plan(4.99)
        leader.plan = plan
        leader.publish(x, 5_000_000, 0.0)
        # One datagram carries both frames: one recvfrom sees the state and the plan.
        _drain_until(follower, lambda: 1 in follower.peers)
        assert follower.peers[1].t_us == 5_000_000 and 1 in follower.plans
        got = follower.plans[1]
        assert got.t_s == pytest.approx(4.99, abs=1e-6) and got.duration_s == pytest.approx(1.0, rel=1e-6)
        np.testing.assert_allclose(got.points, plan.points, atol=1e-5)  # float32 on the wire
        # An older plan never replaces a newer one; a malformed one is counted and dropped.
        old = Codec(1, COMPANION_COMPID)
        stale = plan_to_bezier(Plan(1.0, 1.0, plan.points), 1_000_000)
        bad = plan_to_bezier(plan, 5_010_000)
        bad.valid_points = 3
        a.sendto(old.encode(stale) + old.encode(bad), b.getsockname())
        _drain_until(follower, lambda: follower.counters["rejected_peer_plan"] == 1)
        assert follower.plans[1].t_s == pytest.approx(4.99, abs=1e-6)
        # Without a plan the datagram is the state alone, as before.
        leader.plan = None
        leader.publish(x, 5_010_000, 0.0)
        data, _ = _recv(b)
        assert [m.get_type() for m in Codec(3, COMPANION_COMPID).decode(data)] == ["ODOMETRY"]
    finally:
        a.close()
        b.close()


def _recv(sock: socket.socket):
    select.select([sock], [], [], 2.0)
    return sock.recvfrom(65535)


def _step(params, **changes) -> ControlStep:
    config = replace(ControllerConfig(), **changes)
    step = ControlStep(params, config, 0.01, None)
    x = np.zeros(NX)
    x[2] = -10.0
    step.set_role(Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0)), 0.0, x, {})
    return step


def test_a_fresh_plan_is_used_a_stale_one_is_not(params):
    x, plan = _braking_plan(5.0)
    leaders = {1: LeaderData(5_010_000, x)}
    step = _step(params)
    n, dtau = step.controller.ocp.n_steps, step.controller.ocp.dtau
    inputs = step.leader_inputs(5.01, leaders, {1: plan})
    assert inputs.planned == (True,)
    want, _ = plan_forecast(plan, x, 5.01, 5.01, n, dtau, step.config.horizon_trust_s)
    np.testing.assert_array_equal(inputs.nodes[0], want)
    # The plan brakes: 1 s ahead the forecast is 0.75 m short of constant velocity.
    cv, _ = constant_velocity_forecast(x, n, dtau, 0.0)
    assert cv[0, -1, 0] - inputs.nodes[0, -1, 0] > 0.7
    # Stale (older than horizon_max_age_s = 0.1 s), or newer than the state it
    # would be anchored on: constant velocity.
    for t_plan in (4.85, 5.02):
        stale = Plan(t_plan, plan.duration_s, plan.points)
        inputs = step.leader_inputs(5.01, leaders, {1: stale})
        assert inputs.planned == (False,)
        np.testing.assert_array_equal(inputs.nodes, constant_velocity_forecast(x, n, dtau, 0.0)[0])
    # Selected off: constant velocity whatever is shared, and nothing to share.
    cv_step = _step(params, leader_forecast="constant_velocity")
    assert cv_step.leader_inputs(5.01, leaders, {1: plan}).planned == (False,)
    assert cv_step.own_plan(5.01, x) is None


def test_own_plan_is_the_controllers_rollout(params):
    step = _step(params)
    x = np.zeros(NX)
    x[0], x[2] = -4.0, -10.0
    leader = np.zeros(NX)
    leader[2] = -10.0
    for k in range(200):  # 2 s: the horizon grows to 1 - exp(-2) of its length
        inputs = step.leader_inputs(k * 0.01, {1: LeaderData(k * 10_000, leader)})
        step.update(k * 0.01, x, inputs, None)
    plan = step.own_plan(1.99, x)
    dtau, states = step.controller.planned_states(x)
    assert plan.duration_s == pytest.approx(20 * dtau, rel=1e-12)
    assert 20 * dtau == pytest.approx(1.0 - math.exp(-1.99), rel=1e-3)  # T(t) = T_f (1 - exp(-a t))
    val, _, _ = plan.sample(dtau * np.arange(21))
    # The fit of a hover's rollout: within 1 mm (tests/core/test_plan.py's bound).
    assert np.max(np.abs(val[:, :3] - states[:, :3])) < 1e-3


def test_bad_forecast_key_is_one_clear_error():
    with pytest.raises(ValueError, match="leader_forecast must be one of horizon, constant_velocity"):
        ControllerConfig(leader_forecast="bezier")
