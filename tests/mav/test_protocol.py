"""heliform's use of MAVLink messages: state <-> ODOMETRY, plans <-> BEZIER, roles <-> COMMAND_LONG.

References: the 12-state itself (a round trip through the wire's float32
fields), the ZYX Euler <-> quaternion identities, and pymavlink's own
encoder and parser (the frames are packed and parsed, not just built).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from support.numerics import random_state

from companion.core.dynamics import rotation
from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.core.plan import N_POINTS, Plan
from companion.mav.codec import Codec, mav
from companion.mav.protocol import (
    COMPANION_COMPID,
    ROLE_COMMAND,
    Role,
    RoleError,
    bezier_to_plan,
    euler_to_quaternion,
    odometry_to_state,
    plan_to_bezier,
    role_from_command,
    role_to_command,
    state_to_odometry,
)

# ODOMETRY carries float32: a relative error of 2^-24 per value, a few
# times that after the quaternion's and the body velocity's rotations.
F32 = 1e-6


def over_the_wire(msg):
    """Pack with one codec and parse with another, as between two processes."""
    (out,) = Codec(7, 1).decode(Codec(3, COMPANION_COMPID).encode(msg))
    return out


@pytest.mark.parametrize("seed", range(20))
def test_state_survives_odometry_round_trip(seed):
    rng = np.random.default_rng(seed)
    x = random_state(rng, scale=3.0)
    x[0:3] *= 30.0
    back = odometry_to_state(over_the_wire(state_to_odometry(x, 1234567)))
    assert back is not None
    scale = np.maximum(np.abs(x), 1.0)
    assert np.all(np.abs(back - x) <= 10 * F32 * scale), back - x


def test_odometry_carries_body_velocity_in_frd():
    """An aircraft yawed 90 deg flying north moves to its left (body -y)."""
    x = np.zeros(12)
    x[3] = 2.0  # north, m/s
    x[8] = math.pi / 2  # heading east
    m = state_to_odometry(x, 0)
    assert m.child_frame_id == mav.MAV_FRAME_BODY_FRD and m.frame_id == mav.MAV_FRAME_LOCAL_NED
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.0, -2.0, 0.0), abs=1e-12)


def test_quaternion_agrees_with_the_rotation_matrix():
    """The quaternion's rotation matrix is the model's R(phi, theta, psi)."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        phi, theta, psi = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi)
        w, a, b, c = euler_to_quaternion(phi, theta, psi)
        q_rot = np.array(
            [
                [1 - 2 * (b * b + c * c), 2 * (a * b - w * c), 2 * (a * c + w * b)],
                [2 * (a * b + w * c), 1 - 2 * (a * a + c * c), 2 * (b * c - w * a)],
                [2 * (a * c - w * b), 2 * (b * c + w * a), 1 - 2 * (a * a + b * b)],
            ]
        )
        assert np.allclose(q_rot, rotation(phi, theta, psi), atol=1e-12)


@pytest.mark.parametrize(
    "field",
    ["x", "vx", "rollspeed", "q"],
)
def test_implausible_odometry_is_refused(field):
    m = state_to_odometry(np.zeros(12), 0)
    if field == "q":
        m.q = [0.5, 0.5, 0.5, 0.0]  # not a unit quaternion
    else:
        setattr(m, field, {"x": 1e6, "vx": 500.0, "rollspeed": math.nan}[field])
    assert odometry_to_state(m) is None


def test_plan_survives_the_bezier_round_trip_on_the_group_clock():
    # Reference: the plan itself, through float32 fields (2^-24 relative),
    # its start read against a group epoch in integer microseconds.
    rng = np.random.default_rng(5)
    plan = Plan(12.34, 1.0, rng.normal(0.0, 50.0, (N_POINTS, 4)))
    epoch_us = 1_700_000_000_000_000
    got = bezier_to_plan(over_the_wire(plan_to_bezier(plan, 12_340_000 + epoch_us)), epoch_us)
    assert got.t_s == pytest.approx(12.34, abs=1e-9) and got.duration_s == pytest.approx(1.0, rel=F32)
    np.testing.assert_allclose(got.points, plan.points, rtol=F32, atol=1e-4)


@pytest.mark.parametrize("bad", ["points", "nan", "inf", "far", "yaw", "yaw_nan", "duration", "zero_duration"])
def test_implausible_plans_are_refused(bad):
    m = plan_to_bezier(Plan(0.0, 1.0, np.zeros((N_POINTS, 4))), 0)
    if bad == "points":
        m.valid_points = 4
    elif bad == "nan":
        m.pos_y = [0.0, math.nan, 0.0, 0.0, 0.0]
    elif bad == "inf":
        m.pos_x = [0.0, 0.0, 0.0, -math.inf, 0.0]
    elif bad == "yaw_nan":
        m.pos_yaw = [0.0, 0.0, 0.0, 0.0, math.nan]
    elif bad == "far":
        m.pos_z = [0.0, 0.0, 0.0, 0.0, 1e6]
    elif bad == "yaw":
        m.pos_yaw = [0.0, 0.0, 2e3, 0.0, 0.0]
    elif bad == "duration":
        m.delta = [0.0, 0.0, 0.0, 0.0, 120.0]
    else:
        m.delta = [0.0] * 5
    assert bezier_to_plan(m) is None


@pytest.mark.parametrize(
    "role",
    [
        Role(TRACK, (), (0.0, 0.0, 0.0, 0.0), 0.0),
        Role(L_ALPHA, (1,), (4.0, math.pi, 0.5, 0.1), 10.0),
        Role(L_L, (2, 3), (4.0, 5.0, math.pi / 3, -0.2), 2.5),
        Role(L_L, (255, 254), (1.0, 1.0, 0.0, 0.0), 0.0),
    ],
)
def test_role_survives_the_command_round_trip(role):
    msg = over_the_wire(role_to_command(role, 4))
    assert msg.command == ROLE_COMMAND and msg.target_system == 4 and msg.target_component == COMPANION_COMPID
    back = role_from_command(msg)
    assert back.scheme == role.scheme and back.leaders == role.leaders
    # float32 params: the same values to float32 precision.
    assert np.allclose(back.desired, role.desired, rtol=F32, atol=F32)
    assert back.transition_s == pytest.approx(role.transition_s, rel=F32)


@pytest.mark.parametrize(("param", "value"), [("param1", 1.5), ("param2", -1.0), ("param4", math.nan)])
def test_unreadable_role_commands_are_refused(param, value):
    msg = role_to_command(Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0), 0.0), 2)
    setattr(msg, param, value)
    with pytest.raises(RoleError):
        role_from_command(msg)
