"""Wind as a force on each helicopter: a gust window and turbulence.

The gust of Section V (between 20 s and 30 s on the followers) is a constant
force with raised-cosine ramps at both ends. Turbulence is a first-order
Gauss-Markov force per helicopter (``std_n``, correlation ``time_constant_s``),
drawn from the simulator's seeded generator in a fixed order, so a seed gives
the same wind every run.
"""

from __future__ import annotations

import math

import numpy as np

from companion.config.scenario import GustSpec, TurbulenceSpec


def gust_profile(t: float, gust: GustSpec) -> float:
    """0..1: how much of the gust blows at time t."""
    if t <= gust.start_s or t >= gust.end_s:
        return 0.0
    r = gust.ramp_s
    if r <= 0:
        return 1.0
    rise = min(1.0, (t - gust.start_s) / r)
    fall = min(1.0, (gust.end_s - t) / r)
    return 0.5 * (1 - math.cos(math.pi * min(rise, fall)))


class Wind:
    """Forces [F_I (3) N] per vehicle index; ``advance(dt)`` once per step."""

    def __init__(
        self,
        n: int,
        gust: GustSpec | None,
        gust_on: list[bool],
        turbulence: TurbulenceSpec,
        turbulence_on: list[bool],
        rng: np.random.Generator,
    ) -> None:
        self.gust = gust
        self.gust_on = np.array(gust_on, dtype=bool)
        self.turbulence = turbulence
        self.turbulence_on = np.array(turbulence_on, dtype=bool)
        self.rng = rng
        self.t = 0.0
        std = turbulence.std_n
        self.turb = np.where(self.turbulence_on[:, None], rng.normal(0.0, 1.0, (n, 3)) * std, 0.0)

    def advance(self, dt: float) -> None:
        tau, std = self.turbulence.time_constant_s, self.turbulence.std_n
        if std > 0:
            a = math.exp(-dt / tau)
            noise = self.rng.normal(0.0, 1.0, self.turb.shape)
            self.turb = np.where(self.turbulence_on[:, None], a * self.turb + std * math.sqrt(1 - a * a) * noise, 0.0)
        self.t += dt

    def forces(self) -> np.ndarray:
        """(n, 6) disturbances [F_I, 0] of every vehicle now."""
        out = np.zeros((self.turb.shape[0], 6))
        out[:, :3] = self.turb
        if self.gust is not None:
            g = gust_profile(self.t, self.gust)
            if g > 0.0:
                out[self.gust_on, :3] += g * np.asarray(self.gust.force_n)
        return out

    def force(self, i: int) -> np.ndarray:
        f = self.turb[i].copy()
        if self.gust is not None and self.gust_on[i]:
            g = gust_profile(self.t, self.gust)
            if g > 0.0:
                f += g * np.asarray(self.gust.force_n)
        return f
