"""Truth -> what each autopilot reports: its clock, its EKF origin, its navigation errors.

The world's truth states are in one NED frame at the scenario's ``home``,
on one clock (simulated time ``t``). A real fleet has neither: each
autopilot has

* its own **board clock** (time since boot): booted ``boot_age_s`` before
  the flight's t = 0, running fast or slow by ``drift_ppm``; it restarts at
  0 when the autopilot reboots. SYSTEM_TIME pairs it with GPS Unix time,
  which is off by the vehicle's ``unix_error_ms``;
* its own **EKF origin**, where it got its first fix: LOCAL_POSITION_NED is
  relative to it, GPS_GLOBAL_ORIGIN says where it is, GLOBAL_POSITION_INT is
  the same position in latitude, longitude and altitude;
* **navigation errors**: a preset (``companion.config.fleet.NAV_PRESETS``)
  of white position noise, a Gauss-Markov position bias and white velocity
  noise, attitude and rate noise, and the estimator's latency (the state
  reported is the truth of ``estimator_latency_ms`` earlier, stamped now);
* a **link** that delays each sample by ``link_delay_ms`` plus up to
  ``link_jitter_ms``: what goes out at step t was sampled earlier, and is
  stamped with its sample time;
* scheduled **faults** (``Fault``): a GPS glitch, an EKF origin reset, a reboot.

``Sensors`` is socket-free and seeded (its own random stream of the world's
seed); it advances with the world (``sample`` after each step) and the
MAVLink adapter reads a ``Reading`` per vehicle. A world without it is the
ideal fleet: one clock, one origin, perfect sensors.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.config.fleet import FleetSpec, VehicleOverrides
from companion.core.geodesy import GeoPoint, LocalFrame
from companion.core.jit import njit

TWO_PI = 2.0 * math.pi


@njit
def _measure_into(a, b, w, rot, shift, bias, glitch, z, pos_sd, vel_sd, att_sd, rate_sd, out):
    """One autopilot's report ``out`` (12,) of the truth ``a + w (b - a)``
    (the angles the short way round): position and velocity in its EKF
    frame (``rot``, ``shift``) with its bias, glitch and white noise, the
    angles and rates with theirs; ``z`` its 15 standard normal draws
    (position 0:3, bias 3:6, velocity 6:9, angles 9:12, rates 12:15)."""
    truth = np.empty(12)
    for k in range(12):
        truth[k] = a[k] + w * (b[k] - a[k])
    for k in range(6, 9):
        d = (b[k] - a[k] + math.pi) % TWO_PI - math.pi
        truth[k] = a[k] + w * d
    for r in range(3):
        p = 0.0
        v = 0.0
        for c in range(3):
            p += rot[r, c] * truth[c]
            v += rot[r, c] * truth[3 + c]
        out[r] = p + shift[r] + bias[r] + glitch[r] + z[r] * pos_sd[r]
        out[3 + r] = v + z[6 + r] * vel_sd[r]
        out[6 + r] = truth[6 + r] + att_sd[r] * z[9 + r]
        out[9 + r] = truth[9 + r] + rate_sd * z[12 + r]
    out[8] = (out[8] + math.pi) % TWO_PI - math.pi


@dataclass
class Reading:
    """What vehicle i's autopilot reports now.

    ``boot_us``: the board clock at the sample instant (the stamp of the
    state); ``x``: the measured 12-state in the vehicle's EKF frame (NED
    position [m] from ``origin``, NED velocity [m/s], roll, pitch, yaw [rad],
    body rates [rad/s]); ``origin_version`` / ``boot_version`` count origin
    changes and reboots (the adapter announces each at once).
    """

    online: bool
    boot_us: int
    x: np.ndarray
    origin: GeoPoint
    origin_version: int
    boot_version: int


class _Vehicle:
    """One autopilot's clock, origin and error processes."""

    def __init__(self, home: LocalFrame, origin: GeoPoint, boot_age_s: float, drift_ppm: float, unix_err_us: float):
        self.home = home
        self.t_boot = -boot_age_s  # simulated time at which the board clock read 0
        self.rate = 1.0 + drift_ppm * 1e-6
        self.unix_err_us = unix_err_us
        self.set_origin(origin)
        self.origin_version = 0
        self.boot_version = 0
        self.bias = np.zeros(3)
        self.glitch = np.zeros(3)
        self.offline_until = -math.inf
        self.last_sample_t = -math.inf

    def set_origin(self, origin: GeoPoint) -> None:
        self.origin = origin
        frame = LocalFrame(origin)
        # home NED -> this EKF's NED: an affine map (exact for any distance).
        self.rot = frame._rot @ self.home._rot.T
        self.shift = frame._rot @ (self.home._r0 - frame._r0)

    def boot_us(self, t: float) -> int:
        return round((t - self.t_boot) * self.rate * 1e6)

    def unix_us_at_boot_ms(self, boot_ms: int, epoch_us: int) -> int:
        """Unix time [µs] at the instant the board clock read ``boot_ms``."""
        t = self.t_boot + boot_ms * 1e-3 / self.rate
        return epoch_us + round(t * 1e6 + self.unix_err_us)


class Sensors:
    """Every vehicle's clock, origin and errors, advanced with the world."""

    def __init__(
        self,
        spec: FleetSpec,
        sysids: Sequence[int],
        home: tuple[float, float, float],
        x0: np.ndarray,
        rng: np.random.Generator,
    ) -> None:
        self.spec = spec
        self.sysids = tuple(sysids)
        self.n = len(self.sysids)
        self.rng = rng
        self.epoch_us = round(spec.epoch_unix_s * 1e6)
        self.home = LocalFrame(GeoPoint(*home))
        self.nav = [spec.nav_for(s) for s in self.sysids]
        self.gps_time = [spec.vehicles.get(s, VehicleOverrides()).gps_time for s in self.sysids]
        self.vehicles: list[_Vehicle] = []
        for s in self.sysids:
            o = spec.vehicles.get(s)
            # Every draw is made whether or not it is used: turning one
            # effect off leaves the others' numbers of a seed as they were.
            age = rng.uniform(*spec.boot_age_s)
            drift = rng.normal(0.0, spec.drift_ppm)
            unix_err = rng.normal(0.0, spec.unix_error_ms) * 1e3
            bearing = rng.uniform(0.0, 2 * math.pi)
            dist = rng.uniform(*spec.origin_offset_m)
            dalt = rng.normal(0.0, spec.origin_alt_m)
            if o is not None and o.boot_age_s is not None:
                age = o.boot_age_s
            if o is not None and o.drift_ppm is not None:
                drift = o.drift_ppm
            if o is not None and o.unix_error_ms is not None:
                unix_err = o.unix_error_ms * 1e3
            offset = np.array([dist * math.cos(bearing), dist * math.sin(bearing), -dalt])
            if o is not None and o.origin_offset_m is not None:
                offset = np.array(o.origin_offset_m, dtype=float)
            if not spec.clocks:
                age, drift, unix_err = 0.0, 0.0, 0.0
            if not spec.origins and (o is None or o.origin_offset_m is None):
                offset = np.zeros(3)
            v = _Vehicle(self.home, _on_grid(self.home.to_geodetic(offset)), age, drift, unix_err)
            self.vehicles.append(v)
        for v, nav in zip(self.vehicles, self.nav, strict=True):
            # The bias starts in its stationary distribution.
            v.bias = rng.standard_normal(3) * np.array([nav.pos_bias_m[0], nav.pos_bias_m[0], nav.pos_bias_m[1]])
        # Per vehicle: the white noise's and the bias's standard deviations
        # as (north, east, down) vectors.
        self._pos_sd = [np.array([n.pos_white_m[0], n.pos_white_m[0], n.pos_white_m[1]]) for n in self.nav]
        self._vel_sd = [np.array([n.vel_white_mps[0], n.vel_white_mps[0], n.vel_white_mps[1]]) for n in self.nav]
        self._bias_sd = [np.array([n.pos_bias_m[0], n.pos_bias_m[0], n.pos_bias_m[1]]) for n in self.nav]
        deg = math.pi / 180.0
        self._att_sd = np.array([spec.attitude_noise_deg, spec.attitude_noise_deg, spec.yaw_noise_deg]) * deg
        self._rate_sd = spec.rate_noise_dps * deg
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self._horizon_s = (spec.estimator_latency_ms + spec.link_delay_ms + spec.link_jitter_ms) * 1e-3 + 0.05
        self._faults = sorted(spec.faults, key=lambda f: f.at_s)
        self._index = {s: i for i, s in enumerate(self.sysids)}
        self.readings: list[Reading] = [Reading(True, 0, np.zeros(12), v.origin, 0, 0) for v in self.vehicles]
        self.t = 0.0
        self.sample(0.0, x0, first=True)

    # ------------------------------------------------------------ clocks

    def boot_us(self, i: int, t: float) -> int:
        """Vehicle i's board clock at simulated time t [µs]."""
        return self.vehicles[i].boot_us(t)

    def system_time(self, i: int, t: float) -> tuple[int, int]:
        """SYSTEM_TIME's (Unix µs, time since boot ms) at simulated time t."""
        v = self.vehicles[i]
        boot_ms = v.boot_us(t) // 1000
        if not self.gps_time[i]:  # no GPS time on this board: MAVLink's 0, "unknown"
            return 0, boot_ms
        return v.unix_us_at_boot_ms(boot_ms, self.epoch_us), boot_ms

    def online(self, i: int) -> bool:
        return self.readings[i].online

    # ------------------------------------------------------------ stepping

    def sample(self, t: float, x: np.ndarray, first: bool = False) -> None:
        """The readings after the world reached time t with truth states x (n, 12)."""
        dt = 0.0 if first else t - self.t
        self.t = t
        self._history.append((t, np.array(x, dtype=float)))
        while len(self._history) > 2 and self._history[1][0] < t - self._horizon_s:
            self._history.popleft()
        spec = self.spec
        # One draw per step for every vehicle and every process, whatever is on.
        z = self.rng.standard_normal((self.n, 15))
        jitter = self.rng.uniform(0.0, 1.0, self.n)
        self._faults_at(t, dt)
        delay_s = spec.link_delay_ms * 1e-3
        jitter_s = spec.link_jitter_ms * 1e-3
        latency_s = spec.estimator_latency_ms * 1e-3
        for i, v in enumerate(self.vehicles):
            r = self.readings[i]
            if t < v.offline_until:
                r.online = False
                continue
            if not r.online:  # back from a reboot: a new first fix sets a new origin
                r.online = True
                self._reset_origin(i, x[i, 0:3])
                v.boot_version += 1
            nav = self.nav[i]
            h, vert = nav.pos_bias_m
            if dt > 0 and (h > 0 or vert > 0):
                # First-order Gauss-Markov: stationary sd kept for any dt.
                a = math.exp(-dt / nav.bias_tau_s)
                # In plain floats, each operation numpy's elementwise one (the
                # same bits): numpy's calls on 3-vectors cost more than their
                # arithmetic, every vehicle, every step.
                b, sd, zi, c = v.bias.tolist(), self._bias_sd[i].tolist(), z[i, 3:6].tolist(), math.sqrt(1.0 - a * a)
                v.bias = np.array(
                    [a * b[0] + sd[0] * (c * zi[0]), a * b[1] + sd[1] * (c * zi[1]), a * b[2] + sd[2] * (c * zi[2])]
                )
            s_link = t - (delay_s + jitter_s * jitter[i])
            s_link = max(s_link, v.last_sample_t + 1e-3) if v.last_sample_t > -math.inf else s_link
            s_link = min(s_link, t)
            v.last_sample_t = s_link
            x0, x1, w = self._bracket(s_link - latency_s)
            _measure_into(
                x0[i],
                x1[i],
                w,
                v.rot,
                v.shift,
                v.bias,
                v.glitch,
                z[i],
                self._pos_sd[i],
                self._vel_sd[i],
                self._att_sd,
                self._rate_sd,
                r.x,
            )
            r.boot_us = max(v.boot_us(s_link), 0)
            r.origin = v.origin
            r.origin_version = v.origin_version
            r.boot_version = v.boot_version

    def _bracket(self, s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The truth at simulated time s as (states before, states after,
        weight): linear between the two steps around s, the last (first)
        states beyond the history's ends."""
        hist = self._history
        if s >= hist[-1][0]:
            return hist[-1][1], hist[-1][1], 0.0
        if s <= hist[0][0]:
            return hist[0][1], hist[0][1], 0.0
        for k in range(len(hist) - 1, 0, -1):
            t0, x0 = hist[k - 1]
            if t0 <= s:
                t1, x1 = hist[k]
                return x0, x1, (s - t0) / (t1 - t0)
        return hist[0][1], hist[0][1], 0.0

    def _faults_at(self, t: float, dt: float) -> None:
        for f in self._faults:
            i = self._index[f.sysid]
            v = self.vehicles[i]
            if f.kind == "glitch":
                on = f.at_s <= t < f.at_s + f.duration_s
                target = np.array(f.jump_m) if on else np.zeros(3)
                k = 1.0 if f.tau_s <= 0 or dt <= 0 else 1.0 - math.exp(-dt / f.tau_s)
                if on or np.any(v.glitch != 0.0):
                    v.glitch = v.glitch + k * (target - v.glitch)
                    if not on and np.all(np.abs(v.glitch) < 1e-4):
                        v.glitch = np.zeros(3)
            elif f.kind == "origin_reset":
                if t - dt < f.at_s <= t:
                    self._reset_origin(i, self._history[-1][1][i, 0:3])
            elif f.kind == "reboot" and t - dt < f.at_s <= t:
                # The board clock restarts at 0 at the reboot; the autopilot
                # is silent until it has booted (duration_s).
                v.t_boot = f.at_s
                v.offline_until = f.at_s + f.duration_s
                v.last_sample_t = -math.inf

    def _reset_origin(self, i: int, p_home: np.ndarray) -> None:
        """Vehicle i's EKF origin moves to its position ``p_home`` (home NED)."""
        v = self.vehicles[i]
        v.set_origin(_on_grid(self.home.to_geodetic(np.asarray(p_home, dtype=float))))
        v.origin_version += 1


def _on_grid(p: GeoPoint) -> GeoPoint:
    """A position as autopilots keep their origin: 1e-7 degrees and whole
    millimetres (ArduPilot's ``Location``, PX4's reference), so that
    GPS_GLOBAL_ORIGIN tells it exactly."""
    return GeoPoint(round(p.lat_deg * 1e7) / 1e7, round(p.lon_deg * 1e7) / 1e7, round(p.alt_m * 1000) / 1000)


__all__ = ["Reading", "Sensors"]
