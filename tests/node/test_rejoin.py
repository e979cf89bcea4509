"""A follower that rejoins after a hold moves from where it is to its slot
along a transition (``ControlStep.rejoin``), not by a restart at the full error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.design import ControllerConfig
from companion.core.formation import L_ALPHA
from companion.core.state import NX
from companion.mav.protocol import Role
from companion.node.control_step import REJOIN_MAX_S, REJOIN_SPEED_MPS, ControlStep, LeaderData

BEHIND = Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0))  # 4 m straight behind the leader


def hovering(north_m: float) -> np.ndarray:
    x = np.zeros(NX)
    x[0], x[2] = north_m, -10.0
    return x


@pytest.mark.parametrize(("behind_m", "duration_s"), [(10.0, 6.0 / REJOIN_SPEED_MPS), (30.0, REJOIN_MAX_S)])
def test_the_way_back_starts_from_the_geometry_flown(params, behind_m, duration_s):
    """Reference: l-alpha's distance l is the horizontal distance of the
    control points (Eq. (9)); both hover level at the same heading, so l is
    the distance of the positions and alpha is pi (behind). 6 m of error at
    1 m/s is 6 s; 26 m is capped at REJOIN_MAX_S."""
    step = ControlStep(params, ControllerConfig(), 0.01, None)
    leader = {1: LeaderData(5_000_000, hovering(0.0))}
    step.set_role(BEHIND, 0.0, hovering(-4.0), leader)
    assert not step.avoiding(5.0)
    assert step.rejoin(5.0, hovering(-behind_m), leader) == pytest.approx(duration_s, abs=1e-6)
    target = step.controller.target
    start = target.at(5.0)
    assert start[0] == pytest.approx(behind_m, abs=1e-9)
    assert abs(abs(start[1]) - math.pi) < 1e-9
    np.testing.assert_allclose(target.at(5.0 + duration_s), BEHIND.desired, atol=1e-12)
    # The collision potential is on for the way back, off after it.
    assert step.avoiding(5.0 + duration_s - 0.01) and not step.avoiding(5.0 + duration_s)


def test_a_short_hold_needs_no_way_back(params):
    """0.2 m off its slot (less than REJOIN_MIN_S of way): a restart towards the slot, as before."""
    step = ControlStep(params, ControllerConfig(), 0.01, None)
    leader = {1: LeaderData(5_000_000, hovering(0.0))}
    step.set_role(BEHIND, 0.0, hovering(-4.0), leader)
    before = step.controller.target
    assert step.rejoin(5.0, hovering(-4.2), leader) == 0.0
    assert step.controller.target is before and not step.avoiding(5.0)
