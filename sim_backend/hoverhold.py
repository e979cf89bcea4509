"""The simulated autopilot's own hover-hold: what a vehicle flies when its
companion is silent (failsafe) or before one has taken over (air start).

A cascade of PD loops on the nominal model, the way a flight controller's
position-hold works: position error -> desired acceleration -> desired
thrust vector (roll, pitch, |T|) -> attitude PD -> moments, with the hover
trim as feed-forward. Bandwidths: position ~1 rad/s, attitude ~12 rad/s;
robust to the scenario's 20% parameter uncertainty (tested).
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.dynamics import hover_trim
from companion.core.formation import wrap_angle
from companion.core.params import HeliParams

# Gains: natural frequency and damping ratio of each loop.
POS_WN, POS_ZETA = 1.0, 0.9
ALT_WN, ALT_ZETA = 1.5, 0.9
ATT_WN, ATT_ZETA = 12.0, 0.8
YAW_WN, YAW_ZETA = 4.0, 0.9
MAX_TILT_RAD = math.radians(25.0)


KI = np.array([0.15, 0.15, 0.6])  # integral gains [1/s^3]: the model's weight is not the truth's
I_LIMIT = 3.0  # m/s^2 of integral authority


class HoverHold:
    """``command(x, hold, dt)`` -> u for the hold point [north, east, down, yaw]."""

    def __init__(self, params: HeliParams) -> None:
        self.params = params
        self._inertia = params.inertia
        self._integral = np.zeros(3)

    def reset(self) -> None:
        """Forget the integral (a new hold point, or taking over anew)."""
        self._integral[:] = 0.0

    def command(self, x: np.ndarray, hold: np.ndarray, dt: float) -> np.ndarray:
        p = self.params
        m, g = p.mass_kg, p.gravity_mps2
        # Position loop (NED): desired acceleration, tilt-limited, with an
        # integral that learns what the model's weight and drag miss.
        kp = np.array([POS_WN**2, POS_WN**2, ALT_WN**2])
        kd = np.array([2 * POS_ZETA * POS_WN, 2 * POS_ZETA * POS_WN, 2 * ALT_ZETA * ALT_WN])
        err = hold[:3] - x[:3]
        self._integral = np.clip(self._integral + KI * err * dt, -I_LIMIT, I_LIMIT)
        acc = kp * err - kd * x[3:6] + self._integral
        lim = g * math.tan(MAX_TILT_RAD)
        horiz = math.hypot(acc[0], acc[1])
        if horiz > lim:
            acc[:2] *= lim / horiz
        acc[2] = min(max(acc[2], -0.5 * g), 0.5 * g)
        # The thrust pair must produce m (acc - g e_z); the trim of that force
        # gives roll, pitch and the inputs, tail thrust side force included.
        yaw = hold[3]
        force = np.array([m * acc[0], m * acc[1], m * acc[2]])
        trim = hover_trim(p, yaw, np.concatenate([force, np.zeros(3)]) * -1.0)
        phi_d, theta_d = trim.state[6], trim.state[7]
        u = trim.input.copy()
        # Attitude PD about the trim attitude, yaw PD through the tail rotor.
        ka, kad = ATT_WN**2, 2 * ATT_ZETA * ATT_WN
        ky, kyd = YAW_WN**2, 2 * YAW_ZETA * YAW_WN
        e = np.array([phi_d - x[6], theta_d - x[7], wrap_angle(yaw - x[8])])
        alpha = np.array([ka * e[0] - kad * x[9], ka * e[1] - kad * x[10], ky * e[2] - kyd * x[11]])
        torque = self._inertia @ alpha
        u[0] += torque[0]
        u[1] += torque[1]
        u[3] += torque[2] / p.tail_arm_m
        return np.clip(u, p.limits.lower, p.limits.upper)
