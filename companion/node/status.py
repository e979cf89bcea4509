"""The status report the ground station reads: NAMED_VALUE_FLOAT / _INT frames.

About 5 Hz of the vehicle's clock (simulated time in lockstep); the names are
``companion.mav.protocol.STATUS_FLOATS`` and ``STATUS_INTS``, which MAVProxy
and QGroundControl list and plot as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.formation import L_L, TRACK
from companion.mav.codec import Codec, mav
from companion.mav.protocol import Role

FLOAT32_MAX = 3.4028234663852886e38


def float32(v: float) -> float:
    """A value a float32 field can carry: beyond its range, +-inf (a
    diverging residual of 1e76 made pack() raise and the companion exit)."""
    v = float(v)
    return math.copysign(math.inf, v) if math.isfinite(v) and abs(v) > FLOAT32_MAX else v


@dataclass(frozen=True)
class Status:
    """One report: the companion's state, role and last update."""

    t: float  # the vehicle's time [s]
    state: int  # cstate
    role: Role | None
    error: np.ndarray  # e1..e4 of the last update (NaN before one)
    desired: np.ndarray  # d1..d4 now (NaN without a controller)
    stats: object | None  # the last update's SolveStats
    ages_s: tuple[float, ...] = ()
    latency_us: float = math.nan
    deadline_misses: int = 0


class ReportClock:
    """When to send a report: at ``rate_hz`` of the vehicle's clock
    (simulated time in lockstep), each sample once its step has been solved
    (``settled``). A sample at t = 0 sent before the first role or the first
    leader data came would hold no error, and a flight's statistics would
    depend on which came first. Until then (no role yet; a step waiting for
    leader data) a sample goes out at ``rate_hz`` of wall time ``now``
    without taking the step's slot, so the ground station hears the
    companion while the clock stands still."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.next_t = 0.0
        self.next_wall = -math.inf

    def due(self, t: float, now: float, has_role: bool, settled: bool) -> bool:
        slot = t >= self.next_t - 1e-9
        if slot and has_role and settled:
            self.next_t = t + self.period
            return True
        if (slot or not has_role) and now >= self.next_wall:
            self.next_wall = now + self.period
            return True
        return False


def formation_error_m(role: Role | None, e: np.ndarray) -> float:
    """The error as one distance [m]: angle errors times the desired lever."""
    if role is None or not np.all(np.isfinite(e)):
        return math.nan
    if role.scheme == TRACK:
        return float(np.linalg.norm(e[:3]))
    lever = float(role.desired[0])
    if role.scheme == L_L:
        return float(math.sqrt(e[0] ** 2 + e[1] ** 2 + (lever * e[2]) ** 2))
    return float(math.sqrt(e[0] ** 2 + (lever * e[1]) ** 2 + e[2] ** 2))


def status_frames(codec: Codec, s: Status) -> bytes:
    """The report as one datagram of MAVLink frames."""
    # time_boot_ms is unsigned: in a real fleet the first states, sampled
    # before the group clock's t = 0 by the link's and estimator's delay, are
    # stamped a few ms below it, and wrapped they would sort after the flight.
    ms = max(round(s.t * 1000), 0) & 0xFFFFFFFF
    st, e, d, ages = s.stats, s.error, s.desired, s.ages_s
    floats = {
        "ferr_m": formation_error_m(s.role, e),
        "e1": e[0],
        "e2": e[1],
        "e3": e[2],
        "e4": e[3],
        "d1": d[0],
        "d2": d[1],
        "d3": d[2],
        "d4": d[3],
        "fnorm": st.f_norm if st else math.nan,
        "solve_us": st.solve_time_s * 1e6 if st else math.nan,
        "lat_us": s.latency_us,
        "age1_ms": ages[0] * 1e3 if len(ages) > 0 else math.nan,
        "age2_ms": ages[1] * 1e3 if len(ages) > 1 else math.nan,
    }
    lead = (*s.role.leaders, 0, 0)[:2] if s.role else (0, 0)
    ints = {
        "cstate": s.state,
        "gm_iter": st.gmres_iterations if st else 0,
        "role": s.role.scheme if s.role else -1,
        "lead1": lead[0],
        "lead2": lead[1],
        "misses": s.deadline_misses,
    }
    nvf, nvi = mav.MAVLink_named_value_float_message, mav.MAVLink_named_value_int_message
    frames = [codec.encode_values(nvf, ms, k.encode(), float32(v)) for k, v in floats.items()]
    frames += [codec.encode_values(nvi, ms, k.encode(), int(v)) for k, v in ints.items()]
    return b"".join(frames)


__all__ = ["FLOAT32_MAX", "ReportClock", "Status", "float32", "formation_error_m", "status_frames"]
