"""The formation protocol on top of MAVLink (docs/protocol.md).

Everything here is standard MAVLink 2 (common.xml); heliform only gives two
user command ids a meaning and names its status values:

* **Role** -- ``COMMAND_LONG`` with ``command = MAV_CMD_USER_1`` (31010) to
  the companion (its helicopter's system id, component 191):

  ====== ===================================================================
  param1 scheme: 0 track (the scenario's path), 1 l-alpha, 2 l-l
  param2 leaders: leader1 + 256 * leader2 (system ids; 0: none / the path)
  param3 transition time [s] from the current desired values (0: a step)
  param4 desired y1 [m]: l12 / l13 / x_f
  param5 desired y2: alpha12 [rad] / l23 [m] / y_f [m]
  param6 desired y3: z12 [m] / beta123 [rad] / z_f [m]
  param7 desired y4: yaw relative to the (first) leader's [rad]
  ====== ===================================================================

  Answered by ``COMMAND_ACK``: ACCEPTED, or DENIED with ``result_param2`` a
  reason code (``REASONS``) and a STATUSTEXT with the reason in words. A
  repeat of the role being flown is accepted and changes nothing
  (idempotent: the ground station retries until it has an ACK).
* **Status** -- about 5 Hz from every companion: ``NAMED_VALUE_FLOAT`` and
  ``NAMED_VALUE_INT`` (``STATUS_FLOATS``, ``STATUS_INTS``), which MAVProxy
  and QGroundControl list and plot as they are.
* **State sharing** -- each companion publishes its helicopter's state as
  ``ODOMETRY`` (NED position, attitude quaternion, body-frame velocity and
  rates, ``time_usec`` = the vehicle's clock) at the control rate.
* **Shared horizon** -- a companion whose controller plans also sends its
  planned trajectory as ``TRAJECTORY_REPRESENTATION_BEZIER`` (five control
  points of one Bézier curve over the horizon, ``delta`` = the time to reach
  each point if it were the last, ``time_usec`` = the plan's start on the
  vehicle's clock), in the same datagram as its ``ODOMETRY``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.dynamics import rotation
from companion.core.formation import L_ALPHA, L_L, N_LEADERS, TRACK
from companion.core.plan import DEGREE, N_POINTS, Plan
from companion.mav.codec import mav

ROLE_COMMAND = mav.MAV_CMD_USER_1  # 31010
COMPANION_COMPID = mav.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
GCS_SYSID = 255

# Default ports on one host: vehicle N (an autopilot's SITL) listens on
# VEHICLE_BASE_PORT + N, companion N's formation network on
# VEHICLE_BASE_PORT + COMPANION_PORT_OFFSET + N (14700 + N by default),
# and the user's ground station (QGroundControl, MAVProxy) on 14550.
# heliform's SITL vehicles' custom modes (HEARTBEAT.custom_mode,
# docs/sitl.md); real autopilots use their own (companion/mav/autopilots.py).
STANDBY, HOVER_HOLD, OFFBOARD, LAND = 0, 1, 2, 3

VEHICLE_BASE_PORT = 14560
COMPANION_PORT_OFFSET = 140
GCS_PORT = 14550


def vehicle_port(sysid: int, base: int = VEHICLE_BASE_PORT) -> int:
    return base + sysid


def companion_port(sysid: int, base: int = VEHICLE_BASE_PORT) -> int:
    return base + COMPANION_PORT_OFFSET + sysid


# Reason codes in COMMAND_ACK.result_param2 when a role is refused.
REASONS = {
    1: "unknown scheme",
    2: "non-finite value",
    3: "a helicopter cannot lead itself",
    4: "l-l needs two distinct leaders",
    5: "unknown leader",
    6: "the scheme takes one leader",
    7: "geometry no triangle can have",
    8: "transition time must be >= 0",
    9: "track follows the path: leader must be 0",
    10: "no path in the configuration",
    11: "value out of range",
}

# A role beyond these is no formation anyone flies (a corrupt or hostile
# command): refused with reason 11. Distances and offsets in m, angles in rad
# (wrapped by the controller, so a few turns is already absurd), time in s.
MAX_ROLE_DISTANCE_M = 1000.0
MAX_ROLE_ANGLE_RAD = 4 * math.pi
MAX_TRANSITION_S = 3600.0
REASON_CODES = {v: k for k, v in REASONS.items()}

# Companion states (NAMED_VALUE_INT "cstate").
WAITING, FLYING, HOLD_LEADER_LOST, HOLD_REINIT, VEHICLE_LOST = range(5)
STATE_NAMES = {
    WAITING: "waiting",
    FLYING: "flying",
    HOLD_LEADER_LOST: "hold: leader lost",
    HOLD_REINIT: "hold: re-init",
    VEHICLE_LOST: "vehicle link lost",
}

STATUS_FLOATS = (
    "ferr_m",
    "e1",
    "e2",
    "e3",
    "e4",
    "d1",
    "d2",
    "d3",
    "d4",
    "fnorm",
    "solve_us",
    "lat_us",
    "age1_ms",
    "age2_ms",
)
STATUS_INTS = ("cstate", "gm_iter", "role", "lead1", "lead2", "misses")


class RoleError(ValueError):
    """A role that cannot be flown; ``code`` is its ``REASONS`` key."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.code = REASON_CODES.get(reason, 0)


@dataclass(frozen=True)
class Role:
    """A follower's role in SI units and radians (degrees only at the CLI/files)."""

    scheme: int
    leaders: tuple[int, ...]  # () for track
    desired: tuple[float, float, float, float]
    transition_s: float = 0.0

    def same_as(self, other: Role | None) -> bool:
        """Equal up to float32 rounding of the wire (what makes a repeat idempotent)."""
        if other is None or self.scheme != other.scheme or self.leaders != other.leaders:
            return False
        return bool(np.allclose(self.desired, other.desired, rtol=1e-6, atol=1e-6))


def validate_role(role: Role, own_sysid: int, known: set[int] | None = None) -> Role:
    """The role if it can be flown, else RoleError with the reason."""
    if role.scheme not in N_LEADERS:
        raise RoleError("unknown scheme")
    if not all(math.isfinite(v) for v in (*role.desired, role.transition_s)):
        raise RoleError("non-finite value")
    if role.transition_s < 0:
        raise RoleError("transition time must be >= 0")
    if role.transition_s > MAX_TRANSITION_S or not _plausible(role):
        raise RoleError("value out of range")
    if role.scheme == TRACK:
        if role.leaders:
            raise RoleError("track follows the path: leader must be 0")
        return role
    if own_sysid in role.leaders:
        raise RoleError("a helicopter cannot lead itself")
    if role.scheme == L_L and (len(role.leaders) != 2 or role.leaders[0] == role.leaders[1]):
        raise RoleError("l-l needs two distinct leaders")
    if role.scheme == L_ALPHA and len(role.leaders) != 1:
        raise RoleError("the scheme takes one leader")
    if known is not None and any(s not in known for s in role.leaders):
        raise RoleError("unknown leader")
    if role.scheme == L_ALPHA and role.desired[0] <= 0:
        raise RoleError("geometry no triangle can have")
    if role.scheme == L_L and (role.desired[0] <= 0 or role.desired[1] <= 0):
        raise RoleError("geometry no triangle can have")
    return role


def _plausible(role: Role) -> bool:
    """Each desired value within its kind's bound (see MAX_ROLE_*)."""
    # track: x, y, z offsets and yaw; l-alpha: l, alpha, z, yaw; l-l: l1, l2, beta, yaw.
    kinds = {TRACK: "dddA", L_ALPHA: "dAdA", L_L: "ddAA"}[role.scheme]
    bound = {"d": MAX_ROLE_DISTANCE_M, "A": MAX_ROLE_ANGLE_RAD}
    return all(abs(v) <= bound[k] for v, k in zip(role.desired, kinds, strict=True))


# A peer's state beyond these is not a helicopter's (a corrupt or hostile
# frame): rejected, counted, never flown against.
MAX_POSITION_M = 1e5
MAX_SPEED_MPS = 200.0
MAX_RATE_RPS = 100.0


def odometry_to_state(m) -> np.ndarray | None:
    """ODOMETRY (NED pose, body twist) -> the 12-state; None if the values
    cannot be a helicopter's (non-finite, absurd, not a unit quaternion)."""
    return state_from_odometry(
        m.x, m.y, m.z, m.q, m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed, m.child_frame_id
    )


def state_from_odometry(px, py, pz, quat, vx, vy, vz, p, q, r, child_frame_id) -> np.ndarray | None:
    """``odometry_to_state`` of ODOMETRY's pose, twist and child frame (as
    ``codec.ODOMETRY_FIELDS`` lists them after the stamp). Plain
    comparisons, no generators: every leader's state, every step."""
    w, a, b, c = quat
    f = math.isfinite
    finite = f(px) and f(py) and f(pz) and f(vx) and f(vy) and f(vz) and f(p) and f(q) and f(r)
    if not (finite and f(w) and f(a) and f(b) and f(c)):
        return None
    if max(abs(px), abs(py), abs(pz)) > MAX_POSITION_M or max(abs(vx), abs(vy), abs(vz)) > MAX_SPEED_MPS:
        return None
    if max(abs(p), abs(q), abs(r)) > MAX_RATE_RPS:
        return None
    if abs(w * w + a * a + b * b + c * c - 1.0) > 1e-3:  # float32 quaternions are unit to ~1e-7
        return None
    roll = math.atan2(2 * (w * a + b * c), 1 - 2 * (a * a + b * b))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * b - c * a))))
    yaw = math.atan2(2 * (w * c + a * b), 1 - 2 * (b * b + c * c))
    if child_frame_id == mav.MAV_FRAME_BODY_FRD:
        vx, vy, vz = (rotation(roll, pitch, yaw) @ np.array([vx, vy, vz])).tolist()
    return np.array([px, py, pz, vx, vy, vz, roll, pitch, yaw, p, q, r], dtype=float)


def euler_to_quaternion(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles -> the unit quaternion (w, x, y, z) MAVLink carries."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def state_to_odometry(x: np.ndarray, t_us: int):
    """The 12-state -> ODOMETRY (NED pose; twist in the body frame, FRD), as
    companions share their state and the SITL streams it."""
    return mav.MAVLink_odometry_message(*odometry_values(x, t_us))


_NAN21 = (math.nan,) + (0.0,) * 20  # covariance unknown


def odometry_values(x: np.ndarray, t_us: int) -> tuple:
    """``state_to_odometry``'s message as its constructor's values (what
    ``Codec.encode_values`` takes: the hot path, no message object)."""
    vb = rotation(x[6], x[7], x[8]).T @ x[3:6]
    return (
        t_us,
        mav.MAV_FRAME_LOCAL_NED,
        mav.MAV_FRAME_BODY_FRD,
        x[0],
        x[1],
        x[2],
        euler_to_quaternion(x[6], x[7], x[8]),
        vb[0],
        vb[1],
        vb[2],
        x[9],
        x[10],
        x[11],
        _NAN21,
        _NAN21,
        0,
        mav.MAV_ESTIMATOR_TYPE_NAIVE,
        100,
    )


MAX_PLAN_S = 60.0  # a plan longer than this is no NMPC horizon: rejected


def plan_to_bezier(plan: Plan, t_us: int):
    """A ``Plan`` -> TRAJECTORY_REPRESENTATION_BEZIER (local NED, as ODOMETRY).

    ``t_us`` is the plan's start on the vehicle's clock [µs]. ``delta[i]`` is
    PX4's "time it should take to get to this waypoint, if this is the final
    waypoint": i T / 4 for the control point i of a curve of duration T (the
    receiver reads the duration from the last valid point). Yaw is continuous
    (not wrapped), so that the curve between the points is the plan's."""
    return mav.MAVLink_trajectory_representation_bezier_message(*bezier_values(plan, t_us))


def bezier_values(plan: Plan, t_us: int) -> tuple:
    """``plan_to_bezier``'s message as its constructor's values."""
    p = plan.points.T.tolist()
    delta = [plan.duration_s * i / DEGREE for i in range(N_POINTS)]
    return (t_us, N_POINTS, p[0], p[1], p[2], delta, p[3])


def bezier_to_plan(m, epoch_us: int = 0) -> Plan | None:
    """TRAJECTORY_REPRESENTATION_BEZIER -> a ``Plan`` starting at
    ``time_usec - epoch_us``; None if it is not one heliform can fly against
    (another number of points, non-finite or absurd values: then the
    follower forecasts at constant velocity)."""
    return plan_from_bezier(m.time_usec, m.valid_points, m.pos_x, m.pos_y, m.pos_z, m.delta, m.pos_yaw, epoch_us)


def plan_from_bezier(time_usec, valid_points, pos_x, pos_y, pos_z, delta, pos_yaw, epoch_us: int = 0) -> Plan | None:
    """``bezier_to_plan`` of TRAJECTORY_REPRESENTATION_BEZIER's values (in
    its constructor's order)."""
    if valid_points != N_POINTS:
        return None
    duration = delta[N_POINTS - 1]
    if not (math.isfinite(duration) and 0.0 < duration <= MAX_PLAN_S):
        return None
    xyz, yaw = (*pos_x, *pos_y, *pos_z), pos_yaw
    # Plain comparisons (numpy's reductions cost tens of microseconds a call
    # in a loop whose caches the other processes have emptied). A NaN fails
    # every one of them.
    if not (all(abs(v) <= MAX_POSITION_M for v in xyz) and all(abs(v) <= 1e3 for v in yaw)):
        return None
    points = np.array((pos_x, pos_y, pos_z, yaw), dtype=float).T
    return Plan.checked((int(time_usec) - epoch_us) * 1e-6, float(duration), np.ascontiguousarray(points))


def role_to_command(role: Role, target_sysid: int) -> object:
    """The COMMAND_LONG that asks ``target_sysid``'s companion to fly ``role``."""
    lead = ((*role.leaders, 0, 0))[:2]
    return mav.MAVLink_command_long_message(
        target_sysid,
        COMPANION_COMPID,
        ROLE_COMMAND,
        0,
        float(role.scheme),
        float(lead[0] + 256 * lead[1]),
        float(role.transition_s),
        *(float(v) for v in role.desired),
    )


def role_from_command(msg) -> Role:
    """Decode a role COMMAND_LONG (RoleError if it cannot even be read)."""
    params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    if not all(math.isfinite(p) for p in params):
        raise RoleError("non-finite value")
    scheme = round(msg.param1)
    packed = round(msg.param2)
    if scheme != msg.param1 or packed != msg.param2 or packed < 0:
        raise RoleError("unknown scheme" if scheme != msg.param1 else "unknown leader")
    l1, l2 = packed % 256, packed // 256
    leaders = tuple(s for s in (l1, l2) if s != 0)
    return Role(scheme, leaders, (msg.param4, msg.param5, msg.param6, msg.param7), msg.param3)


def ack(command: int, result: int, reason_code: int, target_system: int, target_component: int) -> object:
    return mav.MAVLink_command_ack_message(command, result, 0, reason_code, target_system, target_component)
