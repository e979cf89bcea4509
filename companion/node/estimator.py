"""A small state filter between noisy navigation and the controller.

The NMPC feeds position and velocity errors straight into the rotor
commands; the autopilot's navigation output carries white noise on both
(centimetres and centimetres per second with RTK, more with standalone
GNSS). Per axis, in the group frame, a constant-gain filter (the steady
state of a Kalman filter for a constant-velocity model):

* position: predicted with the measured velocity, then corrected by a
  fraction ``position_gain`` of the innovation. Predicting with the
  velocity makes it unbiased for any constant velocity (no lag in
  cruise); white position noise of standard deviation s comes out as
  s * sqrt(g / (2 - g)) (g = 0.2: a third of it);
* velocity: a first-order low-pass of gain ``velocity_gain`` per sample,
  time constant dt (1 - g) / g (g = 0.3 at 100 Hz: 23 ms), which is the lag
  it costs; white velocity noise comes out as s * sqrt(g / (2 - g)) (0.42).

Attitude and body rates pass through: their lag would be paid in the
attitude loop's stability margin, and their noise is small against the
position terms (docs/fleet.md measures both).

A position that departs from the prediction by more than the gate -- six
times the recent RMS of the innovations, at least ``gate_m`` (a
GPS glitch, which the autopilot's EKF fuses within its glitch radius while
the velocity says nothing moved; a reboot's new origin not yet announced)
is held off for up to ``gate_s``: the filter coasts on the measured
velocity (RTK's 3 cm/s of white noise walks 1 cm in 10 s) and takes the
positions again as soon as they agree with it; a departure that persists
is then accepted at once. Without this a follower flies its glitch's metres
off its slot, and its followers, flying on its published position, do not
(the paper's scenario: a 5 m glitch on helicopter 2 put it 2 cm from
helicopter 4; docs/fleet.md). A glitch fused over half a second moves the
position ~0.1 m a step: with RTK (innovations of ~1 cm) that is far beyond
the gate; with standalone GNSS (~0.15 m) a glitch of a few metres is inside
its own noise and bias anyway.
"""

from __future__ import annotations

import math

import numpy as np


class StateFilter:
    """Constant-gain filter of the 12-state's position and velocity (NED, group frame)."""

    def __init__(self, position_gain: float, velocity_gain: float, gate_m: float = 0.05, gate_s: float = 10.0) -> None:
        if not (0 < position_gain <= 1 and 0 < velocity_gain <= 1):
            raise ValueError("filter gains must be in (0, 1]")
        self.kp = position_gain
        self.kv = velocity_gain
        self.gate_m = gate_m
        self.gate_s = gate_s
        self.x: np.ndarray | None = None
        self.t = 0.0
        self.gated_since: float | None = None
        self.gated = 0  # samples held off
        # Mean square of the accepted innovations [m^2]: starts wide (a 1 m
        # gate) and learns the navigation's noise in seconds.
        self.wide_ms = (max(1.0, gate_m) / 6.0) ** 2
        self.innov_ms = self.wide_ms

    def reset(self) -> None:
        self.x = None
        self.gated_since = None
        self.innov_ms = self.wide_ms

    def update(self, t: float, z: np.ndarray) -> np.ndarray:
        """The filtered state at time t [s] from measurement z (12,).

        In plain floats: it runs for every state at the control rate, and
        numpy's per-call overhead on three-vectors was most of its cost.
        Each operation is numpy's elementwise one, so the result is the same
        to the bit (the norm as numpy's: the square root of the sum of
        squares in order)."""
        if self.x is None or t <= self.t or t - self.t > 1.0:
            self.x = np.array(z, dtype=float)
            self.t = t
            return self.x.copy()
        dt = t - self.t
        x = self.x.tolist()
        out = np.asarray(z, dtype=float).tolist()
        pred = [x[0] + out[3] * dt, x[1] + out[4] * dt, x[2] + out[5] * dt]
        innov = [out[0] - pred[0], out[1] - pred[1], out[2] - pred[2]]
        size = math.sqrt(innov[0] * innov[0] + innov[1] * innov[1] + innov[2] * innov[2])
        kp, kv = self.kp, self.kv
        if size > max(self.gate_m, 6.0 * math.sqrt(self.innov_ms)):
            if self.gated_since is None:
                self.gated_since = t
            if t - self.gated_since < self.gate_s:
                self.gated += 1
                out[0:3] = pred
                out[3:6] = [x[k] + kv * (out[k] - x[k]) for k in (3, 4, 5)]
                self.x, self.t = np.array(out), t
                return self.x.copy()
            pred = out[0:3]  # it persisted: the new position is the position
            innov = [0.0, 0.0, 0.0]
            x[3:6] = out[3:6]
            self.innov_ms = self.wide_ms
        else:
            # About two seconds of memory at 100 Hz.
            self.innov_ms += 0.005 * (size * size - self.innov_ms)
        self.gated_since = None
        vel = [x[k] + kv * (out[k] - x[k]) for k in (3, 4, 5)]
        out[0:3] = [pred[k] + kp * innov[k] for k in (0, 1, 2)]
        out[3:6] = vel
        self.x, self.t = np.array(out), t
        return self.x.copy()

    @staticmethod
    def noise_factor(gain: float) -> float:
        """Output/input standard deviation for white input noise (first-order filter)."""
        return math.sqrt(gain / (2.0 - gain))


__all__ = ["StateFilter"]
