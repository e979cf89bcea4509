"""The actuator mapping of SET_ACTUATOR_CONTROL_TARGET (docs/actuators.md).

Shared by the companion (which encodes its four rotor commands) and the
simulated vehicle (which decodes them): one definition of the wire's units.
"""

from __future__ import annotations

import numpy as np

from companion.core.params import HeliParams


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
    lo, hi = params.limits.lower, params.limits.upper
    out = np.zeros(8)
    n = (np.asarray(u, dtype=float) - 0.5 * (hi + lo)) / (0.5 * (hi - lo))
    out[0], out[1], out[2] = n[0], n[1], n[3]
    out[3] = (u[2] - lo[2]) / (hi[2] - lo[2])
    return out
