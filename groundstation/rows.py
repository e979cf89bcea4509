"""Row-by-row errors of a mesh: is the formation string-stable?

A row is a depth in the leader graph: the group leader is row 0, a
helicopter whose leaders are all in rows below r is in row r + 1 (its
deepest leader's row plus one). Each follower's error is measured against
its *own* leaders, from the lockstep state log (every step, true states):
the formation outputs of its role (Eqs. (7)-(17)) minus the desired ones,
as one distance in metres (angle errors times the desired lever, as the
companions' ``ferr_m``). Per row: the peak and the RMS after convergence,
and the amplification, a row's peak over the row ahead's. A group is
string-stable in this measure when no amplification exceeds 1.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.formation import L_L, TRACK, error_into, formation_output
from companion.core.params import HeliParams
from companion.mav.protocol import Role


def depths(roles: dict[int, Role]) -> dict[int, int]:
    """System id -> row (0: a helicopter without leaders, the group leader)."""
    out: dict[int, int] = {}

    def depth(s: int, seen: tuple[int, ...] = ()) -> int:
        if s in out:
            return out[s]
        role = roles.get(s)
        if role is None or role.scheme == TRACK or not role.leaders or s in seen:
            d = 0
        else:
            d = 1 + max(depth(ld, (*seen, s)) for ld in role.leaders if ld in roles or ld == s)
        out[s] = d
        return d

    for s in roles:
        depth(s)
    return out


def error_distance_m(role: Role, e: np.ndarray) -> float:
    """An error vector as one distance [m] (the companions' ``ferr_m``)."""
    lever = float(role.desired[0])
    if role.scheme == L_L:
        return math.sqrt(e[0] ** 2 + e[1] ** 2 + (lever * e[2]) ** 2)
    return math.sqrt(e[0] ** 2 + (lever * e[1]) ** 2 + e[2] ** 2)


def follower_errors(
    states: np.ndarray,
    sysids: list[int],
    roles: dict[int, Role],
    params: HeliParams,
    yaw_relative: bool = True,
    stride: int = 1,
) -> dict[int, np.ndarray]:
    """Follower -> its error [m] against its own leaders at every ``stride``-th
    step of ``states`` (steps, n, 12), the true states of the log."""
    index = {s: k for k, s in enumerate(sysids)}
    out: dict[int, np.ndarray] = {}
    e = np.empty(4)
    for s, role in roles.items():
        if role.scheme == TRACK or s not in index or not all(ld in index for ld in role.leaders):
            continue
        k, lk = index[s], [index[ld] for ld in role.leaders]
        desired = np.array(role.desired, dtype=float)
        steps = range(0, states.shape[0], stride)
        series = np.full(len(steps), math.nan)
        for i, n in enumerate(steps):
            try:
                y, _ = formation_output(role.scheme, states[n, k], states[n, lk], params, yaw_relative)
            except (ValueError, ArithmeticError):
                continue
            error_into(role.scheme, y, desired, e)
            series[i] = error_distance_m(role, e)
        out[s] = series
    return out


def row_summary(t: np.ndarray, errors: dict[int, np.ndarray], rows: dict[int, int], after_s: float) -> list[dict]:
    """Per row (1, 2, ...): its helicopters, peak and RMS error after
    ``after_s`` [m], the amplification (peak over the previous row's peak;
    None for row 1 or a previous peak of 0) and the whole flight's peak."""
    out: list[dict] = []
    prev_peak = None
    for r in sorted({rows[s] for s in errors}):
        members = sorted(s for s in errors if rows[s] == r)
        after = np.concatenate([errors[s][t >= after_s] for s in members])
        allv = np.concatenate([errors[s] for s in members])
        after = after[np.isfinite(after)]
        allv = allv[np.isfinite(allv)]
        peak = float(np.max(after)) if after.size else None
        rms = float(np.sqrt(np.mean(after * after))) if after.size else None
        amp = peak / prev_peak if (peak is not None and prev_peak) else None
        out.append(
            {
                "row": r,
                "helicopters": members,
                "peak_m": peak,
                "rms_m": rms,
                "amplification": amp,
                "peak_whole_flight_m": float(np.max(allv)) if allv.size else None,
            }
        )
        prev_peak = peak
    return out


def rows_of_flight(
    header: dict, records: np.ndarray, roles: dict[int, Role], params: HeliParams, after_s: float, stride: int = 1
) -> list[dict]:
    """``row_summary`` of a state log (``read_state_log``'s header and records)."""
    sysids = list(header["sysids"])
    if records.shape[0] == 0:
        return []
    states = np.stack([records[:, 1 + 16 * k : 13 + 16 * k] for k in range(len(sysids))], axis=1)
    errors = follower_errors(states, sysids, roles, params, stride=stride)
    return row_summary(records[::stride, 0], errors, depths(roles), after_s)


__all__ = ["depths", "error_distance_m", "follower_errors", "row_summary", "rows_of_flight"]
