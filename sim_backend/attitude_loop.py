"""The emulated autopilot's attitude and rate loop: what flies a
SET_ATTITUDE_TARGET.

The cascade both PX4 (``mc_att_control`` then ``mc_rate_control``) and
ArduPilot (``AC_AttitudeControl``) run, reduced to its kind:

1. attitude: the quaternion error between the set-point and the estimate,
   times a P gain per axis, is a body-rate set-point (plus the set-point's
   own body rates as feed-forward where the firmware uses them), limited;
2. rate: a PID on the body-rate error (derivative on the measurement, an
   integrator with a limit) is an angular acceleration, times the nominal
   inertia a body torque;
3. mixer: the torque becomes the rotor inputs through the inverse of Eq.
   (6)'s moment map, A_2: M_phi = tau_x, M_theta = tau_y + l_r T_M and the
   tail thrust T_T = (tau_z + k_m T_M) / l_t (yaw through the tail rotor);
   the collective T_M is the set-point's normalized thrust over the hover
   thrust parameter times the nominal hover thrust (PX4's
   ``MPC_THR_HOVER``, ArduPilot's ``MOT_THST_HOVER``).

The mixer knows the nominal airframe (as a tuned helicopter's trim does);
the integrators take up what the truth differs by. Plain floats and small
numpy arrays: it runs once per vehicle per control step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.dynamics import hover_trim
from companion.core.params import HeliParams
from companion.mav.protocol import euler_to_quaternion


@dataclass(frozen=True)
class LoopGains:
    """Gains per axis (roll, pitch, yaw). ``att_p`` [1/s]: attitude error
    [rad] to rate set-point [rad/s]; ``rate_p`` [1/s], ``rate_i`` [1/s^2],
    ``rate_d`` [-]: rate error to angular acceleration [rad/s^2]."""

    att_p: tuple[float, float, float]
    rate_p: tuple[float, float, float] = (20.0, 20.0, 10.0)
    rate_i: tuple[float, float, float] = (10.0, 10.0, 4.0)
    rate_d: tuple[float, float, float] = (0.05, 0.05, 0.0)
    rate_max_radps: tuple[float, float, float] = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
    integral_limit: float = 30.0  # rad/s^2 of integrator authority per axis
    rates_feed_forward: bool = True  # the set-point's body rates add to the attitude loop's


# PX4's defaults: MC_ROLL_P 6.5, MC_PITCH_P 6.5, MC_YAW_P 2.8. With an
# attitude in the set-point PX4 flies the attitude and takes no body rates
# from the message (they are used only when the attitude is ignored).
PX4_GAINS = LoopGains(att_p=(6.5, 6.5, 2.8), rates_feed_forward=False)
# ArduPilot's defaults: ATC_ANG_RLL_P, ATC_ANG_PIT_P, ATC_ANG_YAW_P 4.5;
# GUIDED passes the target's body rates on as feed-forward.
ARDUPILOT_GAINS = LoopGains(att_p=(4.5, 4.5, 4.5), rates_feed_forward=True)


@dataclass
class AttitudeSetpoint:
    """A decoded SET_ATTITUDE_TARGET: ``q`` (w, x, y, z) NED from body FRD or
    None (attitude ignored), body rates [rad/s] (None entries ignored),
    ``thrust`` normalized 0..1 or None (ignored: the last one holds)."""

    q: tuple[float, float, float, float] | None
    rates: tuple[float | None, float | None, float | None]
    thrust: float | None


def quat_mul(a, b) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def attitude_error(q: tuple, q_sp: tuple) -> np.ndarray:
    """The rotation from ``q`` to ``q_sp`` as a body-frame rotation vector
    (small-angle: 2 sign(w) vec(q^-1 q_sp)), as PX4's attitude control forms it."""
    w, x, y, z = q
    qe = quat_mul((w, -x, -y, -z), q_sp)
    s = 2.0 if qe[0] >= 0 else -2.0
    return np.array([s * qe[1], s * qe[2], s * qe[3]])


class AttitudeLoop:
    """``command(x, setpoint, dt)`` -> u [M_phi, M_theta, T_M, T_T]."""

    def __init__(self, params: HeliParams, gains: LoopGains, hover_thrust: float) -> None:
        self.params = params
        self.gains = gains
        self.hover_thrust = hover_thrust  # the normalized thrust that hovers (the firmware's parameter)
        self._inertia = params.inertia
        self._t_hover = float(params.hover_input[2])
        self._att_p = np.array(gains.att_p)
        self._kp, self._ki, self._kd = (np.array(g) for g in (gains.rate_p, gains.rate_i, gains.rate_d))
        self._rate_max = np.array(gains.rate_max_radps)
        self._integral = np.zeros(3)
        self._last_rates: np.ndarray | None = None
        self.thrust = hover_thrust  # the last normalized thrust asked for

    def reset(self) -> None:
        """Forget the integrators (a new takeover)."""
        self._integral[:] = 0.0
        self._last_rates = None
        self.thrust = self.hover_thrust

    def main_thrust(self, thrust: float) -> float:
        """Normalized thrust -> T_M [N]: hover_thrust hovers the nominal airframe."""
        lo, hi = self.params.limits.main_thrust_n
        return min(max(thrust / self.hover_thrust * self._t_hover, lo), hi)

    def command(self, x: np.ndarray, sp: AttitudeSetpoint, dt: float) -> np.ndarray:
        g = self.gains
        rates = x[9:12]
        # 1. attitude -> rate set-point
        rate_sp = np.zeros(3)
        if sp.q is not None:
            q = euler_to_quaternion(float(x[6]), float(x[7]), float(x[8]))
            rate_sp = self._att_p * attitude_error(q, sp.q)
        for j, r in enumerate(sp.rates):
            if r is not None and (sp.q is None or g.rates_feed_forward):
                rate_sp[j] += r
        rate_sp = np.clip(rate_sp, -self._rate_max, self._rate_max)
        # 2. rate PID (derivative on the measurement: no kick on a set-point step)
        err = rate_sp - rates
        self._integral = np.clip(self._integral + self._ki * err * dt, -g.integral_limit, g.integral_limit)
        d = np.zeros(3) if self._last_rates is None else (rates - self._last_rates) / dt
        self._last_rates = rates.copy()
        alpha = self._kp * err + self._integral - self._kd * d
        torque = self._inertia @ alpha
        # 3. collective and mixer: the inverse of Eq. (6)'s A_2
        if sp.thrust is not None:
            self.thrust = min(max(float(sp.thrust), 0.0), 1.0)
        p = self.params
        t_m = self.main_thrust(self.thrust)
        u = np.array(
            [
                torque[0],
                torque[1] + p.main_rotor_offset_m * t_m,
                t_m,
                (torque[2] + p.torque_coeff_m * t_m) / p.tail_arm_m,
            ]
        )
        return np.clip(u, p.limits.lower, p.limits.upper)


class LevelHold:
    """ArduCopter GUIDED after ``GUID_TIMEOUT`` without a target: level at
    the last heading, no rotation, climb rate zero (``ModeGuided::
    angle_control_run``). The vertical speed is held by a PI on the
    nominal hover thrust; the horizontal drift is not stopped, as there."""

    KV = 2.0  # [1/s]: vertical speed error to acceleration
    KI = 0.5  # [1/s^2]

    def __init__(self, loop: AttitudeLoop) -> None:
        self.loop = loop
        self._integral = 0.0
        self.yaw = 0.0
        # "Level" on a helicopter is the hover roll trim that carries the
        # tail rotor's side force (ArduPilot's ATC_HOVR_ROL_TRM).
        self.roll_trim = float(hover_trim(loop.params, 0.0).state[6])

    def start(self, yaw: float) -> None:
        self.yaw = yaw
        self._integral = 0.0

    def command(self, x: np.ndarray, dt: float) -> np.ndarray:
        loop, p = self.loop, self.loop.params
        g = p.gravity_mps2
        vz = float(x[5])  # NED: positive down
        # Climb rate -vz to zero: an upward acceleration against it.
        self._integral = min(max(self._integral + self.KI * vz * dt, -0.3 * g), 0.3 * g)
        acc_up = self.KV * vz + self._integral
        tilt = max(math.cos(float(x[6])) * math.cos(float(x[7])), 0.5)
        thrust = loop.hover_thrust * (1.0 + acc_up / g) / tilt
        sp = AttitudeSetpoint(euler_to_quaternion(self.roll_trim, 0.0, self.yaw), (0.0, 0.0, 0.0), thrust)
        return loop.command(x, sp, dt)
