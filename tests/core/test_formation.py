"""Eqs. (7)-(17): Jacobians, invariances, angles and degenerate geometry."""

from __future__ import annotations

import numpy as np
import pytest
from support.numerics import random_state

from companion.core.formation import L_ALPHA, L_L, TRACK, formation_output, wrap_angle
from companion.core.params import ActuatorLimits, HeliParams


@pytest.fixture
def offset_point(params) -> HeliParams:
    """A control point off every axis, so the attitude enters every output."""
    return HeliParams(
        1.4,
        params.inertia_kgm2,
        0.03,
        0.5,
        0.03,
        (0.05, 0.08, 0.15),
        (0.15, -0.05, -0.2),
        ActuatorLimits((-1.5, 1.5), (-1.5, 1.5), (0.0, 25.0), (-4.0, 4.0)),
    )


@pytest.mark.parametrize("scheme", [TRACK, L_ALPHA, L_L])
def test_jacobian_matches_central_differences(offset_point, rng, scheme):
    h = 1e-6
    for _ in range(20):
        x = random_state(rng, 2.0)
        leaders = np.array([random_state(rng, 3.0), random_state(rng, 3.0)])
        _y, jac = formation_output(scheme, x, leaders, offset_point)
        fd = np.array(
            [
                (
                    formation_output(scheme, x + h * e, leaders, offset_point)[0]
                    - formation_output(scheme, x - h * e, leaders, offset_point)[0]
                )
                / (2 * h)
                for e in np.eye(12)
            ]
        ).T
        # O(h^2) truncation ~1e-11 plus roundoff ~1e-10 on O(1) outputs.
        assert np.abs(jac - fd).max() < 1e-7


def _move_group(states: np.ndarray, shift: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate the whole group about the vertical by ``yaw`` and translate it."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    out = states.copy()
    out[:, 0:3] = states[:, 0:3] @ rz.T + shift
    out[:, 3:6] = states[:, 3:6] @ rz.T
    out[:, 8] = states[:, 8] + yaw
    return out


@pytest.mark.parametrize("scheme", [TRACK, L_ALPHA, L_L])
def test_outputs_invariant_under_common_translation_and_yaw(offset_point, rng, scheme):
    for _ in range(10):
        group = np.array([random_state(rng, 3.0) for _ in range(3)])
        y0, _ = formation_output(scheme, group[2], group[:2], offset_point)
        yaw = rng.uniform(-3, 3)
        moved = _move_group(group, rng.normal(size=3) * 10, yaw)
        y1, _ = formation_output(scheme, moved[2], moved[:2], offset_point)
        # Geometry outputs do not change (frame f turns with the leader); the
        # follower's own yaw turns with the group. Roundoff on ~10 m positions.
        assert np.allclose(y1[:3], y0[:3], atol=1e-9)
        assert wrap_angle(y1[3] - y0[3] - yaw) == pytest.approx(0.0, abs=1e-12)
        # With the yaw relative to the leader's, all four are invariant.
        r0, _ = formation_output(scheme, group[2], group[:2], offset_point, yaw_relative=True)
        r1, _ = formation_output(scheme, moved[2], moved[:2], offset_point, yaw_relative=True)
        assert np.allclose(r1[:3], r0[:3], atol=1e-9)
        assert wrap_angle(r1[3] - r0[3]) == pytest.approx(0.0, abs=1e-12)


def _zero_offset(params: HeliParams) -> HeliParams:
    return HeliParams(1.4, params.inertia_kgm2, 0.03, 0.5, 0.03, (0.05, 0.08, 0.15), (0.0, 0.0, 0.0), params.limits)


def test_alpha_is_four_quadrant(params):
    p = _zero_offset(params)
    leader = np.zeros((1, 12))
    for angle in (0.3, 2.0, -2.0, -0.3, np.pi - 1e-3):
        x = np.zeros(12)
        x[0], x[1] = 3 * np.cos(angle), 3 * np.sin(angle)
        y, _ = formation_output(L_ALPHA, x, leader, p)
        assert y[0] == pytest.approx(3.0, abs=1e-12)
        assert y[1] == pytest.approx(angle, abs=1e-12)


def test_beta_tells_the_side_of_the_leaders_line(params):
    """Leaders on the east axis: a follower level with them south or north
    of the line has beta = +90 or -90 deg; straight below, 0 (Eq. 16 with a sign)."""
    p = _zero_offset(params)
    leaders = np.zeros((2, 12))
    leaders[1, 1] = 4.0
    for north, down, beta in ((-3.0, 0.0, np.pi / 2), (3.0, 0.0, -np.pi / 2), (0.0, 3.0, 0.0)):
        x = np.zeros(12)
        x[0], x[1], x[2] = north, 2.0, down
        y, _ = formation_output(L_L, x, leaders, p)
        assert y[2] == pytest.approx(beta, abs=1e-12)
        assert y[0] == pytest.approx(np.hypot(np.hypot(north, 2.0), down), abs=1e-12)


@pytest.mark.parametrize(
    ("scheme", "follower", "leaders"),
    [
        (L_L, [8.0, 0, 0], [[0, 0, 0], [4.0, 0, 0]]),  # collinear
        (L_L, [1.0, 2.0, 0], [[0, 0, 0], [0, 0, 3.0]]),  # leaders on one vertical
        (L_L, [1.0, 0, 0], [[0, 0, 0], [0, 0, 0]]),  # leaders coincide
        (L_L, [0, 0, 0], [[0, 0, 0], [1.0, 0, 0]]),  # follower on leader 1
        (L_ALPHA, [0, 0, 2.0], [[0, 0, 0]]),  # straight below: l = 0
        (L_ALPHA, [0, 0, 0], [[0, 0, 0]]),  # coincident
    ],
)
def test_degenerate_geometry_is_finite(params, scheme, follower, leaders):
    p = _zero_offset(params)
    x = np.zeros(12)
    x[:3] = follower
    lead = np.zeros((len(leaders), 12))
    lead[:, :3] = leaders
    y, jac = formation_output(scheme, x, lead, p)
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(jac))


def test_wrap_angle_range():
    for a in np.linspace(-20, 20, 401):
        w = wrap_angle(a)
        assert -np.pi <= w < np.pi
        assert np.sin(w) == pytest.approx(np.sin(a), abs=1e-12)
        assert np.cos(w) == pytest.approx(np.cos(a), abs=1e-12)
