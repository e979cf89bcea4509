"""The virtual leader: a point moving along the scenario's path.

The group leader flies the ``TRACK`` scheme against this point with the same
controller as everyone else. The path is a polyline of waypoints (NED, m)
whose corners are rounded by circular arcs, flown at a cruise speed that
ramps up from rest and down to rest with a quintic smoothstep, so the
virtual leader's acceleration is continuous. Its state is a full 12-state
(level attitude, heading along the path or fixed, yaw rate on the arcs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.jit import njit_ieee
from companion.core.state import I_R, I_YAW, NX, POS, VEL
from companion.core.target import quintic

_LINE, _ARC = 0.0, 1.0


@dataclass(frozen=True)
class PathSpec:
    """What a scenario says about the path."""

    waypoints_m: tuple[tuple[float, float, float], ...]  # NED
    speed_mps: float = 2.0
    corner_radius_m: float = 10.0
    ramp_s: float = 5.0  # time to reach cruise speed from rest (and to stop)
    yaw_deg: float | None = None  # None: heading along the path

    def __post_init__(self) -> None:
        if len(self.waypoints_m) < 1:
            raise ValueError("a path needs at least one waypoint")
        for w in self.waypoints_m:
            if len(w) != 3 or not all(math.isfinite(c) for c in w):
                raise ValueError(f"waypoint {w} must be three finite numbers (north, east, down in m)")
        if not (self.speed_mps > 0 and math.isfinite(self.speed_mps)):
            raise ValueError(f"speed_mps must be > 0 (got {self.speed_mps})")
        if not (self.corner_radius_m >= 0 and self.ramp_s >= 0):
            raise ValueError("corner_radius_m and ramp_s must be >= 0")
        if self.yaw_deg is not None and not math.isfinite(self.yaw_deg):
            raise ValueError(f"yaw_deg must be a finite number of degrees, or left out (got {self.yaw_deg})")


def _smoothstep(s: np.ndarray) -> np.ndarray:
    return quintic(np.clip(s, 0.0, 1.0))


class VirtualLeader:
    """``state(t)``: the virtual leader's 12-state at time t [s] (t = 0: the start)."""

    def __init__(self, spec: PathSpec) -> None:
        self.spec = spec
        self._build_geometry()
        self._build_timing()

    def _build_geometry(self) -> None:
        """Pieces (kind, length, data): lines and horizontal corner arcs."""
        w = [np.array(p, dtype=float) for p in self.spec.waypoints_m]
        pieces: list[tuple[str, float, tuple]] = []
        if len(w) == 1:
            self._pieces, self._length, self._start = [], 0.0, w[0]
            return
        # Trim each interior corner by the arc's tangent length.
        starts = [w[0]]
        ends = []
        arcs = []
        for i in range(1, len(w) - 1):
            a, b, c = w[i - 1], w[i], w[i + 1]
            d1 = (b - a)[:2]
            d2 = (c - b)[:2]
            n1, n2 = np.linalg.norm(d1), np.linalg.norm(d2)
            r = self.spec.corner_radius_m
            turn = math.atan2(d1[0] * d2[1] - d1[1] * d2[0], float(d1 @ d2)) if n1 > 0 and n2 > 0 else 0.0
            tangent = r * math.tan(abs(turn) / 2) if r > 0 else 0.0
            tangent = min(tangent, 0.49 * n1, 0.49 * n2)
            if abs(turn) < 1e-9 or tangent <= 0:
                ends.append(b)
                starts.append(b)
                arcs.append(None)
                continue
            u1, u2 = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
            p_in = b - u1 * tangent / max(np.linalg.norm(u1[:2]), 1e-12)
            p_out = b + u2 * tangent / max(np.linalg.norm(u2[:2]), 1e-12)
            radius = tangent / math.tan(abs(turn) / 2)
            h1 = d1 / n1
            starboard = np.array([-h1[1], h1[0]])  # the heading turned +90 deg in yaw (north -> east)
            sign = 1.0 if turn > 0 else -1.0  # turn > 0: to starboard, yaw increasing
            center = p_in[:2] + sign * starboard * radius
            ends.append(p_in)
            starts.append(p_out)
            arcs.append((center, radius, p_in, p_out, turn))
        ends.append(w[-1])
        for i, (s0, e0) in enumerate(zip(starts, ends, strict=True)):
            length = float(np.linalg.norm(e0 - s0))
            if length > 0:
                pieces.append(("line", length, (s0, (e0 - s0) / length)))
            if i < len(arcs) and arcs[i] is not None:
                center, radius, p_in, p_out, turn = arcs[i]
                a0 = math.atan2(p_in[1] - center[1], p_in[0] - center[0])
                arc_len = radius * abs(turn)
                pieces.append(("arc", arc_len, (center, radius, a0, turn, p_in[2], p_out[2])))
        self._pieces = pieces
        # The pieces as rows for the forecast's kernel: a line's (kind,
        # length, start, direction), an arc's (kind, length, centre, radius,
        # start angle, sense, heights).
        table = np.zeros((max(len(pieces), 1), 9))
        for j, (kind, length, data) in enumerate(pieces):
            if kind == "line":
                p0, d = data
                table[j] = (_LINE, length, *p0, *d, 0.0)
            else:
                center, radius, a0, turn, z0, z1 = data
                table[j] = (_ARC, length, center[0], center[1], radius, a0, 1.0 if turn > 0 else -1.0, z0, z1)
        self._table = table
        self._length = sum(p[1] for p in pieces)
        self._start = w[0]
        self._lengths = np.array([p[1] for p in pieces])
        self._ends = np.cumsum(self._lengths)
        self._begins = self._ends - self._lengths

    def _build_timing(self) -> None:
        """Distance along the path against time, from the smooth speed profile."""
        v, ramp = self.spec.speed_mps, self.spec.ramp_s
        length = self._length
        if length <= 0.0:
            self._t, self._s, self.duration_s = np.array([0.0, 1.0]), np.zeros(2), 0.0
            self._speed = np.zeros(1)
            return
        cruise = max(length / v - ramp, 0.0)  # time at full speed after the two half-ramps
        total = cruise + 2 * ramp if ramp > 0 else length / v
        t = np.linspace(0.0, total, max(int(total / 0.01) + 2, 3))
        speed = v * np.ones_like(t)
        if ramp > 0:
            speed *= _smoothstep(t / ramp) * _smoothstep((total - t) / ramp)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
        s *= length / s[-1]  # the trapezoid rule's small deficit, so the path ends where it should
        self._t, self._s, self.duration_s = t, s, float(total)
        self._speed = np.diff(s) / np.diff(t)

    @property
    def length_m(self) -> float:
        return self._length

    def _at_distance(self, s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(position, unit tangent, curvature signed about +z) at arc length s."""
        last = len(self._pieces) - 1
        for k, (kind, length, data) in enumerate(self._pieces):
            if s <= length or k == last:
                s = min(max(s, 0.0), length)
                if kind == "line":
                    p0, d = data
                    return p0 + d * s, d, 0.0
                center, radius, a0, turn, z0, z1 = data
                sign = 1.0 if turn > 0 else -1.0
                ang = a0 + sign * s / radius
                f = s / length if length > 0 else 0.0
                pos = np.array(
                    [center[0] + radius * math.cos(ang), center[1] + radius * math.sin(ang), z0 + f * (z1 - z0)]
                )
                tangent = sign * np.array([-math.sin(ang), math.cos(ang), 0.0])
                tangent[2] = (z1 - z0) / length if length > 0 else 0.0
                tangent /= np.linalg.norm(tangent)
                return pos, tangent, sign / radius
            s -= length
        return self._start.copy(), np.array([1.0, 0.0, 0.0]), 0.0

    def states(self, times: np.ndarray) -> np.ndarray:
        """``state`` at each time (n, 12): the group leader's forecast of its
        virtual leader over the horizon, every control step. One compiled
        call (``_states_into``) for finite times, with ``states_numpy``'s
        results to the bit where numpy's transcendental functions are libm's
        (its SIMD ones, on some CPUs, may differ in the last bit); numpy's
        for anything else."""
        times = np.asarray(times, dtype=float)
        if self._length <= 0.0:
            return self.states_numpy(times)
        out = np.zeros((times.size, NX))
        along = self.spec.yaw_deg is None
        yaw = 0.0 if along else math.radians(self.spec.yaw_deg)
        args = (self._t, self._s, self._speed, self._ends, self._begins, self._table, along, yaw, out)
        if not _states_into(times.ravel(), *args):
            return self.states_numpy(times)
        return out

    def states_numpy(self, times: np.ndarray) -> np.ndarray:
        """``states`` in numpy's array operations (the reference its kernel
        is tested against; what a path without length uses)."""
        times = np.asarray(times, dtype=float)
        out = np.zeros((times.size, NX))
        if self._length <= 0.0:
            out[:, POS] = self._start
            if self.spec.yaw_deg is not None:
                out[:, I_YAW] = math.radians(self.spec.yaw_deg)
            return out
        s = np.interp(times, self._t, self._s)
        speed = np.interp(times, self._t[1:], self._speed)
        k = np.clip(np.searchsorted(self._ends, s, side="left"), 0, len(self._pieces) - 1)
        local = np.clip(s - self._begins[k], 0.0, self._lengths[k])
        pos = np.empty((times.size, 3))
        tan = np.empty((times.size, 3))
        curv = np.zeros(times.size)
        for j, (kind, length, data) in enumerate(self._pieces):
            m = k == j
            if not m.any():
                continue
            sj = local[m]
            if kind == "line":
                p0, d = data
                pos[m] = p0 + sj[:, None] * d
                tan[m] = d
                continue
            center, radius, a0, turn, z0, z1 = data
            sign = 1.0 if turn > 0 else -1.0
            ang = a0 + sign * sj / radius
            f = sj / length if length > 0 else 0.0
            pos[m] = np.column_stack(
                [center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang), z0 + f * (z1 - z0)]
            )
            t3 = np.column_stack(
                [-sign * np.sin(ang), sign * np.cos(ang), np.full(sj.size, (z1 - z0) / length if length > 0 else 0.0)]
            )
            tan[m] = t3 / np.linalg.norm(t3, axis=1)[:, None]
            curv[m] = sign / radius
        out[:, POS] = pos
        out[:, VEL] = tan * speed[:, None]
        if self.spec.yaw_deg is None:
            out[:, I_YAW] = np.arctan2(tan[:, 1], tan[:, 0])
            out[:, I_R] = curv * speed * np.hypot(tan[:, 0], tan[:, 1])
        else:
            out[:, I_YAW] = math.radians(self.spec.yaw_deg)
        return out

    def state(self, t: float) -> np.ndarray:
        """The 12-state [p, v, 0, 0, yaw, 0, 0, yaw rate] at time t."""
        x = np.zeros(NX)
        s = float(np.interp(t, self._t, self._s))
        speed = float(np.interp(t, self._t[1:], self._speed)) if self._length > 0 else 0.0
        pos, tangent, curvature = self._at_distance(s)
        x[POS] = pos
        x[VEL] = tangent * speed
        if self.spec.yaw_deg is None:
            x[I_YAW] = math.atan2(tangent[1], tangent[0])
            x[I_R] = curvature * speed * math.hypot(tangent[0], tangent[1])
        else:
            x[I_YAW] = math.radians(self.spec.yaw_deg)
        return x


@njit_ieee
def _interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one x, step for step as numpy computes
    it: NaN for NaN, the end values outside the grid and on its nodes, else
    the interval's slope times the distance from its start plus the start's
    value (from its end if that is not a number)."""
    n = xp.shape[0]
    if x != x:
        return x
    if x < xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo, hi = 0, n - 1  # xp[lo] <= x < xp[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    if xp[lo] == x:
        return fp[lo]
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    v = slope * (x - xp[lo]) + fp[lo]
    if v != v:
        v = slope * (x - xp[lo + 1]) + fp[lo + 1]
        if v != v and fp[lo] == fp[lo + 1]:
            v = fp[lo]
    return v


@njit_ieee
def _states_into(times, t_grid, s_grid, speeds, ends, begins, table, along, yaw, out):
    """``VirtualLeader.states_numpy`` at each time into ``out`` (zeroed),
    heading ``along`` the path or at ``yaw``; False (``out`` unfinished) at
    a time that is not finite, which numpy's functions take their own way."""
    n_pieces = table.shape[0]
    for i in range(times.shape[0]):
        tau = times[i]
        if not math.isfinite(tau):
            return False
        s = _interp(tau, t_grid, s_grid)
        speed = _interp(tau, t_grid[1:], speeds)
        k = 0  # searchsorted(ends, s, side="left"), clipped to the pieces
        while k < n_pieces and ends[k] < s:
            k += 1
        k = min(k, n_pieces - 1)
        row = table[k]
        sj = min(max(s - begins[k], 0.0), row[1])
        if row[0] == _LINE:
            px, py, pz = row[2] + sj * row[5], row[3] + sj * row[6], row[4] + sj * row[7]
            tx, ty, tz = row[5], row[6], row[7]
            curv = 0.0
        else:
            length, cx, cy, radius, a0, sign, z0, z1 = row[1], row[2], row[3], row[4], row[5], row[6], row[7], row[8]
            ang = a0 + sign * sj / radius
            f = sj / length if length > 0 else 0.0
            px, py, pz = cx + radius * math.cos(ang), cy + radius * math.sin(ang), z0 + f * (z1 - z0)
            tx, ty = -sign * math.sin(ang), sign * math.cos(ang)
            tz = (z1 - z0) / length if length > 0 else 0.0
            norm = math.sqrt(tx * tx + ty * ty + tz * tz)
            tx, ty, tz = tx / norm, ty / norm, tz / norm
            curv = sign / radius
        out[i, 0], out[i, 1], out[i, 2] = px, py, pz
        out[i, 3], out[i, 4], out[i, 5] = tx * speed, ty * speed, tz * speed
        if along:
            out[i, I_YAW] = math.atan2(ty, tx)
            out[i, I_R] = curv * speed * np.hypot(tx, ty)  # libm's, as numpy's (math.hypot rounds otherwise)
        else:
            out[i, I_YAW] = yaw
    return True
