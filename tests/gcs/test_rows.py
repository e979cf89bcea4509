"""Row-by-row errors of a mesh: rows by depth, errors against a helicopter's own leaders."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.core.state import NX
from companion.mav.protocol import Role
from groundstation.rows import depths, follower_errors, row_summary

TRIANGLE = {
    1: Role(TRACK, (), (0.0, 0.0, 0.0, 0.0)),
    2: Role(L_ALPHA, (1,), (4.0, math.radians(-150), 0.0, 0.0)),
    3: Role(L_ALPHA, (1,), (4.0, math.radians(150), 0.0, 0.0)),
    4: Role(L_ALPHA, (2,), (4.0, math.radians(-150), 0.0, 0.0)),
    5: Role(L_L, (2, 3), (4.0, 4.0, math.pi / 2, 0.0)),
    6: Role(L_ALPHA, (3,), (4.0, math.radians(150), 0.0, 0.0)),
}


def test_a_row_is_the_depth_in_the_leader_graph():
    assert depths(TRIANGLE) == {1: 0, 2: 1, 3: 1, 4: 2, 5: 2, 6: 2}
    # A follower of a row-1 and a row-2 helicopter is in row 3 (its deepest leader's plus one).
    roles = {**TRIANGLE, 7: Role(L_L, (3, 5), (4.0, 4.0, math.pi / 2, 0.0))}
    assert depths(roles)[7] == 3


def test_errors_are_against_the_helicopters_own_leaders(params):
    # Leader 1 at the origin heading north, 2 exactly in its slot (4 m at
    # -150 deg), then 2 moved 0.1 m further out along the line to 1: the
    # error is 0.1 m in l (reference: the geometry), whatever 1 does next.
    x1 = np.zeros(NX)
    x1[2] = -10.0
    a = math.radians(-150)
    x2 = x1.copy()
    x2[0], x2[1] = 4.0 * math.cos(a), 4.0 * math.sin(a)
    # formation outputs use control points: offset both by the same
    # body-frame offset at equal attitude, so the slot is exact.
    far = x2.copy()
    far[0:2] += 0.1 * np.array([math.cos(a), math.sin(a)])
    states = np.stack([np.stack([x1, x2]), np.stack([x1, far])])
    roles = {1: TRIANGLE[1], 2: TRIANGLE[2]}
    err = follower_errors(states, [1, 2], roles, params)
    assert set(err) == {2}
    # Exact to rounding (1e-12 m); 0.1 m of l at the same alpha.
    assert err[2][0] == pytest.approx(0.0, abs=1e-9)
    assert err[2][1] == pytest.approx(0.1, abs=1e-9)


def test_row_summary_gives_peak_rms_and_amplification():
    t = np.linspace(0.0, 10.0, 11)
    errors = {
        2: np.where(t < 3.0, 5.0, 0.1),  # a start transient, then 0.1 m
        3: np.full(11, 0.05),
        4: np.where(t < 3.0, 9.0, 0.15),
    }
    rows = row_summary(t, errors, {2: 1, 3: 1, 4: 2}, after_s=3.0)
    assert [r["row"] for r in rows] == [1, 2] and rows[0]["helicopters"] == [2, 3]
    assert rows[0]["peak_m"] == pytest.approx(0.1) and rows[0]["amplification"] is None
    assert rows[0]["rms_m"] == pytest.approx(math.sqrt((0.1**2 + 0.05**2) / 2))
    assert rows[1]["amplification"] == pytest.approx(1.5)  # 0.15 / 0.1
    assert rows[1]["peak_whole_flight_m"] == pytest.approx(9.0)
