"""Desired formation parameters y_d(t), constant or in a smooth transition.

The paper notes (end of Section III) that the formation parameters may be
functions of time and that this is how a reconfiguration avoids
collisions; a transition here moves y_d from one value to another along a
quintic smoothstep (zero rate and acceleration at both ends), angles along
the shorter arc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.formation import ANGLE_MASK, N_LEADERS, wrap_angle
from companion.core.jit import njit_inline

# Packed layout: from (4), to (4), t_start, duration.
T_SIZE = 10


def quintic(s):
    """10 s^3 - 15 s^4 + 6 s^5 (unclamped): the quintic smoothstep, with zero
    rate and acceleration at s = 0 and 1. Plain arithmetic, so it runs on
    floats and numpy arrays alike; the path's speed ramp uses it on arrays,
    the kernels through ``smoothstep5``."""
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


_quintic = njit_inline(quintic)


@njit_inline
def smoothstep5(s):
    """``quintic`` clamped to [0, 1]."""
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return _quintic(s)


@njit_inline
def desired_into(tp, t, out):
    """y_d(t) of a packed target into ``out`` (4,)."""
    dur = tp[9]
    s = 1.0 if dur <= 0.0 else smoothstep5((t - tp[8]) / dur)
    for k in range(4):
        out[k] = tp[k] + s * (tp[4 + k] - tp[k])


@dataclass(frozen=True, eq=False)
class FormationTarget:
    """What a follower must hold: a scheme and its four desired outputs.

    ``desired`` is in SI units and radians, ordered as the scheme's outputs
    (``formation.OUTPUT_NAMES``). During a transition y_d moves from
    ``start`` (at ``t_start``) to ``desired`` (at ``t_start + duration``).
    """

    scheme: int
    desired: np.ndarray
    start: np.ndarray | None = None
    t_start: float = 0.0
    duration: float = 0.0

    def __post_init__(self) -> None:
        if self.scheme not in N_LEADERS:
            raise ValueError(f"unknown scheme id {self.scheme}")
        d = np.asarray(self.desired, dtype=float)
        if d.shape != (4,) or not np.all(np.isfinite(d)):
            raise ValueError("desired formation parameters must be 4 finite numbers")
        object.__setattr__(self, "desired", d)
        if self.start is not None:
            s = np.asarray(self.start, dtype=float)
            if s.shape != (4,) or not np.all(np.isfinite(s)):
                raise ValueError("transition start must be 4 finite numbers")
            object.__setattr__(self, "start", s)
        if not (math.isfinite(self.duration) and self.duration >= 0.0):
            raise ValueError(f"transition duration must be >= 0 (got {self.duration})")

    @property
    def packed(self) -> np.ndarray:
        start = self.desired if self.start is None else self.start
        end = self.desired.copy()
        # Angles move along the shorter arc.
        for k, is_angle in enumerate(ANGLE_MASK[self.scheme]):
            if is_angle:
                end[k] = start[k] + wrap_angle(end[k] - start[k])
        return np.concatenate([start, end, [self.t_start, self.duration]])

    def at(self, t: float) -> np.ndarray:
        out = np.empty(4)
        desired_into(self.packed, float(t), out)
        return out

    def transition_to(self, desired: np.ndarray, t_now: float, duration: float) -> FormationTarget:
        """A target that starts where this one is at ``t_now`` and reaches
        ``desired`` after ``duration`` seconds (0: a step)."""
        return FormationTarget(self.scheme, desired, start=self.at(t_now), t_start=t_now, duration=duration)

    def finished(self, t: float) -> bool:
        return self.duration <= 0.0 or t >= self.t_start + self.duration
