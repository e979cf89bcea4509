"""The helicopters' positions from a tlog, in the group frame on the flight's clock.

Each autopilot reports ``LOCAL_POSITION_NED`` in its own EKF frame and
stamps it with its own time since boot. A real fleet's boards booted
minutes apart and set their EKF origins metres apart (docs/fleet.md), so
neither a stamp nor a position of one vehicle means anything beside
another's until it is mapped the way the companions map them
(docs/protocol.md):

* **time**: ``SYSTEM_TIME`` pairs a board's ``time_boot_ms`` with its GPS
  Unix time; their difference turns every later stamp of that board into
  Unix time, and the flight's epoch (the Unix time of its t = 0) turns that
  into the flight's time. Boards that share one clock (the ideal fleet:
  every offset the same) are on the flight's time already.
* **frame**: ``GPS_GLOBAL_ORIGIN`` says where a vehicle's local frame is;
  each position is moved from that frame into the group frame, the NED
  frame at the group's home (the scenario's ``home``). A vehicle that never
  says where its origin is reports in the group frame (the ideal fleet).

The vehicles report at their own instants, so the tracks are resampled on
one time grid (linear interpolation, nothing across a gap in the reports)
before positions of different vehicles are compared.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.geodesy import GeoPoint, LocalFrame

VEHICLE_COMPID = 1
SHARED_CLOCK_US = 50_000  # boards whose Unix-minus-boot offsets agree this well share one clock
REBOOT_BACK_MS = 1000  # a stamp this far behind the last one: the board rebooted (as the companion judges)
GAP_S = 1.0  # no interpolation across a pause of the reports this long


@dataclass(frozen=True)
class Tracks:
    """Each vehicle's reported positions in the group frame [m, NED] on the
    flight's clock [s]: ``t[s]``, ``pos[s]`` (k, 3), by system id; how the
    clock was found (``clock``: ``vehicle`` -- the boards share one --,
    ``gps`` with the flight's epoch, or ``gps, first report`` when the epoch
    is not known and t = 0 is the earliest report), and the group's home."""

    t: dict[int, np.ndarray]
    pos: dict[int, np.ndarray]
    clock: str
    home: GeoPoint | None

    @property
    def ids(self) -> list[int]:
        return sorted(self.t)

    def on_grid(self, rate_hz: float = 10.0) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Times (T,) [s] of a common grid over the span every vehicle
        reported in, and the positions (T, n, 3) there, vehicles in system
        id order; a vehicle between two reports further apart than GAP_S is
        NaN there."""
        ids = [s for s in self.ids if self.t[s].size]
        if not ids:
            return np.zeros(0), np.zeros((0, 0, 3)), []
        t0 = max(self.t[s][0] for s in ids)
        t1 = min(self.t[s][-1] for s in ids)
        if t1 < t0:
            return np.zeros(0), np.zeros((0, len(ids), 3)), ids
        step = 1.0 / rate_hz
        # On multiples of the step, so that two logs of one flight share grid points.
        grid = np.arange(math.ceil(t0 / step - 1e-9), math.floor(t1 / step + 1e-9) + 1) * step
        out = np.empty((grid.size, len(ids), 3))
        for k, s in enumerate(ids):
            t, p = self.t[s], self.pos[s]
            for j in range(3):
                out[:, k, j] = np.interp(grid, t, p[:, j])
            after = np.clip(np.searchsorted(t, grid), 1, t.size - 1)
            gap = (t[after] - t[after - 1]) > GAP_S
            exact = t[np.clip(np.searchsorted(t, grid), 0, t.size - 1)] == grid
            out[gap & ~exact, k, :] = np.nan
        return grid, out, ids


def tracks(messages, context: dict | None = None) -> Tracks:
    """The vehicles' tracks from a tlog's (time, message) pairs. ``context``
    (a run folder's flight.json or summary.json) may give the group's
    ``home`` [lat deg, lon deg, alt m] and the flight's ``epoch_unix_s``;
    without a home, the group frame is at the first EKF origin any vehicle
    reported (the formation's shape is the same, its place is not)."""
    context = context or {}
    raw: dict[int, list] = {}
    for _, m in messages:
        if m.get_srcComponent() != VEHICLE_COMPID:
            continue
        kind = m.get_type()
        if kind in ("LOCAL_POSITION_NED", "SYSTEM_TIME", "GPS_GLOBAL_ORIGIN"):
            raw.setdefault(m.get_srcSystem(), []).append(m)
    home = _home(context, raw)
    group = LocalFrame(home) if home is not None else None
    epoch = context.get("epoch_unix_s")
    per = {s: _mapped(ms, group) for s, ms in raw.items()}
    per = {s: v for s, v in per.items() if v[0].size}
    offsets = [v[3] for v in per.values() if v[3] is not None]
    shared = len(offsets) == len(per) and (not offsets or max(offsets) - min(offsets) <= SHARED_CLOCK_US)
    if context.get("clock") == "vehicle" or shared or len(offsets) < len(per):
        clock = "vehicle"
        times = {s: v[0] * 1e-3 for s, v in per.items()}
    else:
        if isinstance(epoch, int | float) and math.isfinite(epoch):
            clock, epoch_us = "gps", float(epoch) * 1e6
        else:
            clock, epoch_us = "gps, first report", min(float(v[1][0]) for v in per.values())
        times = {s: (v[1] - epoch_us) * 1e-6 for s, v in per.items()}
    pos = {s: v[2] for s, v in per.items()}
    for s in list(times):
        order = np.argsort(times[s], kind="stable")
        t, p = times[s][order], pos[s][order]
        keep = np.concatenate(([True], np.diff(t) > 0)) if t.size else np.zeros(0, bool)  # one report per instant
        times[s], pos[s] = t[keep], p[keep]
    return Tracks(times, pos, clock, home)


def _home(context: dict, raw: dict[int, list]) -> GeoPoint | None:
    h = context.get("home")
    if isinstance(h, list | tuple) and len(h) == 3:
        try:
            return GeoPoint(float(h[0]), float(h[1]), float(h[2]))
        except (TypeError, ValueError):
            pass
    for s in sorted(raw):
        for m in raw[s]:
            if m.get_type() == "GPS_GLOBAL_ORIGIN":
                return _origin(m)
    return None


def _origin(m) -> GeoPoint | None:
    try:
        return GeoPoint(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
    except ValueError:  # a latitude or longitude out of range: not an origin
        return None


def _mapped(ms: list, group: LocalFrame | None):
    """One vehicle's positions in the group frame, with their boot stamps
    [ms] and Unix times [µs] (NaN before its first SYSTEM_TIME with GPS time
    and after a reboot until the next), and its last Unix-minus-boot offset
    (None if it never had one). A position before the vehicle's first
    origin is in that first origin's frame: an origin stays until a reset,
    and a reset is sent at once (docs/sitl.md)."""
    first_origin = next((o for m in ms if m.get_type() == "GPS_GLOBAL_ORIGIN" and (o := _origin(m))), None)
    gps = [m for m in ms if m.get_type() == "SYSTEM_TIME" and m.time_unix_usec > 0]
    synced = [int(m.time_unix_usec) - int(m.time_boot_ms) * 1000 for m in gps]
    # The reports before the first SYSTEM_TIME are on that board's first offset.
    offset: int | None = synced[0] if synced else None
    boot, unix, pos = [], [], []
    last_ms = -1
    frame = _affine(first_origin, group)
    for m in ms:
        kind = m.get_type()
        if kind == "SYSTEM_TIME":
            if m.time_unix_usec > 0:
                offset = int(m.time_unix_usec) - int(m.time_boot_ms) * 1000
            continue
        if kind == "GPS_GLOBAL_ORIGIN":
            o = _origin(m)
            if o is not None:
                frame = _affine(o, group)
            continue
        now_ms = int(m.time_boot_ms)
        if last_ms >= 0 and now_ms + REBOOT_BACK_MS < last_ms:
            offset = None  # a new boot: the old mapping holds no more, until the next SYSTEM_TIME
        last_ms = now_ms
        p = np.array([m.x, m.y, m.z], dtype=float)
        if (synced and offset is None) or not np.all(np.isfinite(p)):
            continue
        rot, shift = frame
        boot.append(now_ms)
        unix.append(now_ms * 1000 + offset if offset is not None else math.nan)
        pos.append(rot @ p + shift)
    return (
        np.array(boot, dtype=float),
        np.array(unix, dtype=float),
        np.array(pos, dtype=float).reshape(-1, 3),
        offset if offset is not None else (synced[-1] if synced else None),
    )


def _affine(origin: GeoPoint | None, group: LocalFrame | None) -> tuple[np.ndarray, np.ndarray]:
    """A vehicle frame at ``origin`` to the group frame as p -> R p + b
    (LocalFrame.transform_to, which is affine in p)."""
    if origin is None or group is None:
        return np.eye(3), np.zeros(3)
    local = LocalFrame(origin)
    b = local.transform_to(group, np.zeros(3))
    rot = np.column_stack([local.transform_to(group, e) - b for e in np.eye(3)])
    return rot, b


__all__ = ["Tracks", "tracks"]
