"""The set-points' units on the wire: SET_ACTUATOR_CONTROL_TARGET's
actuator mapping (docs/actuators.md) and SET_ATTITUDE_TARGET's normalized
thrust (docs/autopilots.md).

Shared by the companion (which encodes its set-points) and the simulated
vehicle (which decodes them): one definition of the wire's units.
"""

from __future__ import annotations

import numpy as np

from companion.core.params import HeliParams
from companion.mav.protocol import euler_to_quaternion


def controls_to_input(controls, params: HeliParams) -> tuple[np.ndarray, bool]:
    """Normalized actuator controls -> u [M_phi, M_theta, T_M, T_T] and
    whether anything was saturated (docs/actuators.md).

    controls[0] roll, [1] pitch, [2] yaw (tail), in [-1, 1] over each input's
    limits (centre + c * half-width); controls[3] throttle in [0, 1] over the
    main-thrust limits. Plain floats: this runs per vehicle per step.
    """
    lim = params.limits
    saturated = False
    u = np.empty(4)
    for j, (c, (lo, hi)) in enumerate(
        (
            (controls[0], lim.roll_moment_nm),
            (controls[1], lim.pitch_moment_nm),
            (controls[3], lim.main_thrust_n),
            (controls[2], lim.tail_thrust_n),
        )
    ):
        c = float(c)
        floor = 0.0 if j == 2 else -1.0
        if c < floor or c > 1.0:
            saturated = True
            c = min(max(c, floor), 1.0)
        u[j] = lo + c * (hi - lo) if j == 2 else 0.5 * (hi + lo) + c * 0.5 * (hi - lo)
    return u, saturated


def input_to_controls(u: np.ndarray, params: HeliParams) -> np.ndarray:
    """The inverse of ``controls_to_input`` (8 floats, unused ones 0)."""
    return np.array(controls_of(u, params))


def controls_of(u, params: HeliParams) -> list[float]:
    """``input_to_controls`` as a list: plain floats, each operation as
    numpy's elementwise one (bit for bit), no array: every step."""
    lim = params.limits
    out = [0.0] * 8
    for j, k, (lo, hi) in (
        (0, 0, lim.roll_moment_nm),
        (1, 1, lim.pitch_moment_nm),
        (2, 3, lim.tail_thrust_n),
    ):
        out[j] = (float(u[k]) - 0.5 * (hi + lo)) / (0.5 * (hi - lo))
    lo, hi = lim.main_thrust_n
    out[3] = (float(u[2]) - lo) / (hi - lo)
    return out


def normalized_thrust(main_thrust_n: float, params: HeliParams, hover_thrust: float) -> float:
    """T_M [N] -> SET_ATTITUDE_TARGET's thrust in [0, 1]: ``hover_thrust``
    (PX4's MPC_THR_HOVER, ArduPilot's MOT_THST_HOVER) is the nominal hover
    thrust, and the scale is linear through zero, as both firmwares map it."""
    return min(max(float(main_thrust_n) / float(params.hover_input[2]) * hover_thrust, 0.0), 1.0)


def attitude_target(
    euler: np.ndarray, rates: np.ndarray, main_thrust_n: float, params: HeliParams, hover_thrust: float
) -> tuple[list[float], tuple[float, float, float], float]:
    """SET_ATTITUDE_TARGET's fields: the quaternion (w, x, y, z) of roll,
    pitch, yaw [rad], the body rates [rad/s] and the normalized thrust."""
    q = list(euler_to_quaternion(float(euler[0]), float(euler[1]), float(euler[2])))
    body = (float(rates[0]), float(rates[1]), float(rates[2]))
    return q, body, normalized_thrust(main_thrust_n, params, hover_thrust)
