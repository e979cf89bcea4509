"""Desired formation parameters in a transition: endpoints, smoothness, angles the short way."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.formation import L_ALPHA, wrap_angle
from companion.core.target import FormationTarget, quintic, smoothstep5


def test_smoothstep_has_zero_rate_and_acceleration_at_both_ends():
    assert smoothstep5(-1.0) == 0.0 and smoothstep5(0.0) == 0.0
    assert smoothstep5(1.0) == 1.0 and smoothstep5(2.0) == 1.0
    assert smoothstep5(0.5) == pytest.approx(0.5, abs=1e-15)  # symmetric about the middle
    h = 1e-3
    for s in (0.0, 1.0):
        rate = (quintic(s + h) - quintic(s - h)) / (2 * h)
        accel = (quintic(s + h) - 2 * quintic(s) + quintic(s - h)) / (h * h)
        # Exactly 0 analytically; the central differences of the quintic
        # leave 10 h^2 = 1e-5 in the rate and 30 h^2 = 3e-5 in the
        # acceleration (a ramp that was only C^0 or C^1 would leave O(1)).
        assert abs(rate) < 2e-5 and abs(accel) < 1e-4
    grid = np.linspace(0.0, 1.0, 1001)
    assert np.all(np.diff(quintic(grid)) > 0.0)  # monotone between the ends


def test_transition_endpoints_and_short_way_for_angles():
    start = np.array([3.0, 3.0, 0.5, 3.0])  # l, alpha, z, yaw
    end = np.array([4.0, -3.0, 0.5, -3.0])
    target = FormationTarget(L_ALPHA, end, start=start, t_start=1.0, duration=2.0)
    assert np.array_equal(target.at(0.0), start) and np.array_equal(target.at(1.0), start)
    final = target.at(3.0)
    assert final[0] == 4.0 and final[2] == 0.5
    # alpha and yaw go 3.0 -> 2 pi - 3.0 (+0.283 rad), not the long way (-6 rad).
    for k in (1, 3):
        assert final[k] == pytest.approx(2 * math.pi - 3.0, abs=1e-12)
        assert wrap_angle(final[k]) == pytest.approx(-3.0, abs=1e-12)
        path = np.array([target.at(t)[k] for t in np.linspace(1.0, 3.0, 201)])
        assert np.all(np.diff(path) >= 0.0) and path.max() <= final[k] + 1e-12
    mid = target.at(2.0)
    assert mid[0] == pytest.approx(3.5, abs=1e-12)  # halfway in time is halfway in value
    assert not target.finished(2.9) and target.finished(3.0)


def test_step_target_and_transition_from_where_it_is():
    step = FormationTarget(L_ALPHA, np.array([2.0, 0.5, 0.0, 0.0]))
    assert np.array_equal(step.at(-5.0), step.desired) and step.finished(0.0)
    moving = step.transition_to(np.array([3.0, 0.5, 0.0, 0.0]), t_now=10.0, duration=4.0)
    assert np.array_equal(moving.at(10.0), step.desired)
    assert moving.at(14.0)[0] == 3.0
    with pytest.raises(ValueError, match="duration"):
        FormationTarget(L_ALPHA, step.desired, duration=-1.0)
