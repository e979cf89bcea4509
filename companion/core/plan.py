"""Shared horizons: a controller's planned trajectory, its Bézier form, and
a follower's forecast of its leader from it.

The NMPC already predicts its own trajectory over the horizon (the rollout
of Eq. (18) under the inputs U it is about to apply). A leader that shares
it lets its followers see a turn or a stop coming instead of guessing
constant velocity over the whole horizon. On the wire the plan is one
Bézier curve of degree ``DEGREE`` in position and (continuous) yaw over the
horizon's length: five control points carry a 1 s horizon to millimetres
(tests/core/test_plan.py), in 109 bytes of payload.

The forecast from a plan is anchored on the leader's latest measured state:
the plan's offset from that state (position, velocity, yaw) at the state's
time is carried along the horizon, so a plan a few steps old, or a slight
misfit, never jumps the leader away from where it is measured to be.
Roll, pitch and the body rates are held at their measured values (they
enter a follower's problem only through the control point's small offset
from the centre of gravity).

No I/O: the numbers in, the numbers out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from companion.core.dynamics import fc_into
from companion.core.jit import njit
from companion.core.state import I_YAW, NX

DEGREE = 4  # five control points: what TRAJECTORY_REPRESENTATION_BEZIER carries
N_POINTS = DEGREE + 1
MIN_DURATION_S = 0.05  # a horizon shorter than this (just after a start) is not shared


@njit
def rollout_into(x0, U, nb, dtau, hp, dist, X, XD):
    """The explicit Euler rollout of Eq. (18) under U (``nb`` unknowns per
    step, the first four the inputs) with the disturbance estimate ``dist``:
    X[i] the states at t + i dtau, XD[i] = f(X[i], u_i) (XD[N] holds the
    last step's input)."""
    n_steps = X.shape[0] - 1
    for k in range(NX):
        X[0, k] = x0[k]
    for i in range(n_steps + 1):
        j = min(i, n_steps - 1)
        fc_into(X[i], U[j * nb : j * nb + 4], hp, dist, XD[i])
        if i < n_steps:
            for k in range(NX):
                X[i + 1, k] = X[i, k] + dtau * XD[i, k]


def bernstein(s: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """The Bernstein basis B[i, k] = C(n, k) s_i^k (1 - s_i)^(n - k), s in [0, 1]."""
    s = np.asarray(s, dtype=float)[:, None]
    k = np.arange(degree + 1)[None, :]
    binom = np.array([math.comb(degree, j) for j in range(degree + 1)], dtype=float)[None, :]
    return binom * s**k * (1.0 - s) ** (degree - k)


def _power_from_bezier(points: np.ndarray) -> np.ndarray:
    """Power-basis coefficients c[k] (of s^k) of the Bézier curve with control
    points ``points`` (n+1, d): p(s) = sum_k c[k] s^k."""
    n = points.shape[0] - 1
    c = np.zeros_like(points, dtype=float)
    for k in range(n + 1):
        acc = np.zeros(points.shape[1])
        for i in range(k + 1):
            acc += (-1.0) ** (k - i) * math.comb(k, i) * points[i]
        c[k] = math.comb(n, k) * acc
    return c


# c = _TO_POWER @ points: the map is linear in the control points.
_TO_POWER = _power_from_bezier(np.eye(N_POINTS))


@lru_cache(maxsize=8)
def _fit_matrix(n1: int) -> np.ndarray:
    """(N_POINTS, n1): the least-squares control points of n1 samples
    equally spaced over the curve (the Bernstein basis's pseudo-inverse)."""
    return np.linalg.pinv(bernstein(np.arange(n1) / (n1 - 1)))


@dataclass(frozen=True, eq=False)
class Plan:
    """A helicopter's own planned trajectory: a Bézier curve over
    [t_s, t_s + duration_s] (its vehicle's clock, s) with control points
    ``points`` (N_POINTS, 4) of [north, east, down (NED, m), yaw (rad,
    continuous)]."""

    t_s: float
    duration_s: float
    points: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=float)
        if p.shape != (N_POINTS, 4) or not np.all(np.isfinite(p)):
            raise ValueError(f"a plan needs {N_POINTS} finite control points of 4 values")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0 and math.isfinite(self.t_s)):
            raise ValueError("a plan needs a finite start and a duration > 0")
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "coeffs", _TO_POWER @ p)

    @classmethod
    def checked(cls, t_s: float, duration_s: float, points: np.ndarray) -> Plan:
        """A plan of values known to be valid (a kernel's fit of a finite
        rollout, a decoded plan ``bezier_to_plan`` has checked): built
        without checking them again, as it is every step."""
        plan = object.__new__(cls)
        object.__setattr__(plan, "t_s", t_s)
        object.__setattr__(plan, "duration_s", duration_s)
        object.__setattr__(plan, "points", points)
        object.__setattr__(plan, "coeffs", _TO_POWER @ points)
        return plan

    def sample(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(value, rate, second rate), each (len(tau), 4), of [p (3), yaw] at
        ``tau`` seconds after the plan's start. Beyond its end the plan goes
        on at its final velocity and yaw rate (before its start: at its
        first), as the constant-velocity forecast would."""
        T = self.duration_s
        tau = np.asarray(tau, dtype=float)
        s = np.clip(tau / T, 0.0, 1.0)
        c = self.coeffs
        n = c.shape[0] - 1
        powers = s[:, None] ** np.arange(n + 1)[None, :]
        val = powers @ c
        d1 = np.zeros_like(val)
        d2 = np.zeros_like(val)
        for k in range(1, n + 1):
            d1 += k * (s ** (k - 1))[:, None] * c[k]
        for k in range(2, n + 1):
            d2 += k * (k - 1) * (s ** (k - 2))[:, None] * c[k]
        rate = d1 / T
        acc = d2 / (T * T)
        outside = (tau < 0.0) | (tau > T)
        if np.any(outside):
            dt = (tau - np.clip(tau, 0.0, T))[outside]
            val[outside] += dt[:, None] * rate[outside]
            acc[outside] = 0.0
        return val, rate, acc


@njit
def _fit_into(states, M, out):
    """out (N_POINTS, 4) = M @ [north, east, down, unwrapped yaw] of the
    rollout ``states`` (numpy.unwrap's rule: a step of more than pi between
    neighbours is taken the short way round)."""
    n1 = states.shape[0]
    for r in range(out.shape[0]):
        for c in range(4):
            out[r, c] = 0.0
    two_pi = 2.0 * math.pi
    correction = 0.0
    prev = states[0, I_YAW]
    for i in range(n1):
        yaw = states[i, I_YAW]
        if i > 0:
            d = yaw - prev
            if abs(d) >= math.pi:
                dm = (d + math.pi) % two_pi - math.pi
                if dm == -math.pi and d > 0.0:
                    dm = math.pi
                correction += dm - d
            prev = yaw
        for r in range(out.shape[0]):
            m = M[r, i]
            out[r, 0] += m * states[i, 0]
            out[r, 1] += m * states[i, 1]
            out[r, 2] += m * states[i, 2]
            out[r, 3] += m * (yaw + correction)


def fit_plan(t_s: float, states: np.ndarray, dtau: float) -> Plan | None:
    """The least-squares Bézier of a rollout ``states`` (N+1, 12) at
    t_s + i dtau; None when the horizon is too short to be worth sharing."""
    states = np.asarray(states, dtype=float)
    n1 = states.shape[0]
    duration = (n1 - 1) * dtau
    if not (duration >= MIN_DURATION_S and np.isfinite(states).all()):
        return None
    points = np.empty((N_POINTS, 4))
    _fit_into(states, _fit_matrix(n1), points)
    return Plan.checked(float(t_s), float(duration), points)


def blend_plan(prev: Plan | None, new: Plan | None, time_constant_s: float, max_gap_s: float) -> Plan | None:
    """``new`` low-passed against ``prev``: the plan shared, smoothed in
    time with time constant ``time_constant_s`` (0: ``new`` as it is).

    A noisy state makes every solve's plan jump a little; a follower that
    forecasts from the plan adds those jumps to the ones of its own state,
    and down a chain of followers the plans' jumps add up (in a six-long
    line on RTK navigation, enough to make the last controller's residual
    diverge). The blend moves the shape of the plan, not where it starts: a
    follower anchors each forecast on the leader's measured state. ``prev``
    is re-expressed on ``new``'s span (sampled and refitted; past its end it
    goes on at its final rate), then the control points are averaged with
    weight ``1 - exp(-dt / time_constant_s)`` on the new one, dt the time
    between the two plans. A ``prev`` more than ``max_gap_s`` older (a
    hold, a lost step) or none: ``new``."""
    if new is None or prev is None or time_constant_s <= 0.0:
        return new
    dt = new.t_s - prev.t_s
    w = _blend_weight(dt, time_constant_s, max_gap_s)
    if w is None:
        return new
    points = np.empty((N_POINTS, 4))
    _blend_into(prev.coeffs, prev.duration_s, dt, new.points, new.duration_s, _fit_matrix(BLEND_SAMPLES), w, points)
    return Plan.checked(new.t_s, new.duration_s, points)


def _blend_weight(dt: float, time_constant_s: float, max_gap_s: float) -> float | None:
    """The new plan's weight in a blend with one ``dt`` older (first order,
    ``time_constant_s``); None when there is nothing to blend: smoothing
    off, or the older plan not older, or more than ``max_gap_s`` older."""
    if time_constant_s <= 0.0 or not 0.0 < dt <= max_gap_s:
        return None
    return 1.0 - math.exp(-dt / time_constant_s)


# blend_plan samples the older plan at this many points over the new span
# before refitting it: twice the control points and one, an exact refit of a
# degree-4 curve and a least-squares one of its straight continuation.
BLEND_SAMPLES = 2 * N_POINTS + 1


@njit
def _blend_into(prev_c, prev_T, dt, new_points, new_T, M, w, out):
    """The kernel of ``blend_plan``: the old curve (power basis ``prev_c``)
    sampled at dt + tau over the new span, its yaw put on the new plan's
    branch, refitted by ``M`` and averaged with weight ``w`` on the new."""
    n1 = M.shape[1]
    old = np.empty((n1, 4))
    rate = np.empty(4)
    acc = np.empty(4)
    for i in range(n1):
        _curve_at(prev_c, prev_T, dt + i * (new_T / (n1 - 1)), old[i], rate, acc)
    two_pi = 2.0 * math.pi
    # Yaw is continuous within a plan, not between two: the same branch as new's.
    turns = round((new_points[0, 3] - old[0, 3]) / two_pi)
    for r in range(out.shape[0]):
        for c in range(4):
            refit = 0.0
            for i in range(n1):
                refit += M[r, i] * old[i, c]
            if c == 3:
                refit += two_pi * turns
            out[r, c] = w * new_points[r, c] + (1.0 - w) * refit


def shared_plan(
    prev: Plan | None,
    t_s: float,
    x0: np.ndarray,
    U: np.ndarray,
    nb: int,
    dtau: float,
    hp: np.ndarray,
    dist: np.ndarray,
    time_constant_s: float,
    max_gap_s: float,
    X: np.ndarray,
    XD: np.ndarray,
) -> Plan | None:
    """What a controller shares after an update, in one kernel call:
    ``blend_plan(prev, fit_plan(t_s, rollout, dtau), time_constant_s,
    max_gap_s)`` of its rollout (``rollout_into`` into the buffers X, XD)."""
    n1 = X.shape[0]
    duration = (n1 - 1) * dtau
    if not duration >= MIN_DURATION_S:
        return None
    dt = t_s - prev.t_s if prev is not None else 0.0
    weight = _blend_weight(dt, time_constant_s, max_gap_s) if prev is not None else None
    blend, w = weight is not None, weight if weight is not None else 1.0
    prev_c = prev.coeffs if blend else _TO_POWER
    prev_T = prev.duration_s if blend else 1.0
    points = np.empty((N_POINTS, 4))
    fit, refit = _fit_matrix(n1), _fit_matrix(BLEND_SAMPLES)
    if not _share_into(x0, U, nb, dtau, hp, dist, X, XD, fit, blend, prev_c, prev_T, dt, w, refit, points):
        return None
    return Plan.checked(float(t_s), float(duration), points)


@njit
def _share_into(x0, U, nb, dtau, hp, dist, X, XD, fit, blend, prev_c, prev_T, dt, w, refit, out):
    """The kernel of ``shared_plan``; False if the rollout is not finite."""
    rollout_into(x0, U, nb, dtau, hp, dist, X, XD)
    for i in range(X.shape[0]):
        for k in range(X.shape[1]):
            if not math.isfinite(X[i, k]):
                return False
    if not blend:
        _fit_into(X, fit, out)
        return True
    new = np.empty_like(out)
    _fit_into(X, fit, new)
    _blend_into(prev_c, prev_T, dt, new, (X.shape[0] - 1) * dtau, refit, w, out)
    return True


@njit
def _curve_at(c, T, tau, val, rate, acc):
    """[p (3), yaw] of the power-basis curve ``c`` (n+1, 4) of duration T at
    ``tau`` s, with its rate and second rate; outside [0, T] the curve goes
    on at its end's rate (no acceleration)."""
    s = min(max(tau / T, 0.0), 1.0)
    n = c.shape[0] - 1
    for j in range(4):
        v, d1, d2, sp = 0.0, 0.0, 0.0, 1.0
        for k in range(n + 1):  # sum c_k s^k and its two derivatives in s
            v += c[k, j] * sp
            if k + 1 <= n:
                d1 += (k + 1) * c[k + 1, j] * sp
            if k + 2 <= n:
                d2 += (k + 2) * (k + 1) * c[k + 2, j] * sp
            sp *= s
        val[j] = v
        rate[j] = d1 / T
        acc[j] = d2 / (T * T)
    if tau < 0.0 or tau > T:
        dt = tau - min(max(tau, 0.0), T)
        for j in range(4):
            val[j] += dt * rate[j]
            acc[j] = 0.0


@njit
def _turn_on(val_t, rate_t, dt, val, rate, acc):
    """[p (3), yaw] ``dt`` s after the plan's state (``val_t``, ``rate_t``)
    at its trusted end, flown on as a steady turn: the horizontal velocity
    turning at the plan's yaw rate there, the vertical one and the speed held."""
    w = rate_t[3]
    th = w * dt
    if abs(th) < 1e-6:  # the limits of sin(th)/w and (1 - cos(th))/w
        s_w, c_w = dt, 0.5 * w * dt * dt
    else:
        s_w, c_w = math.sin(th) / w, (1.0 - math.cos(th)) / w
    vn, ve = rate_t[0], rate_t[1]
    val[0] = val_t[0] + s_w * vn - c_w * ve
    val[1] = val_t[1] + c_w * vn + s_w * ve
    val[2] = val_t[2] + dt * rate_t[2]
    val[3] = val_t[3] + th
    ct, st = math.cos(th), math.sin(th)
    rate[0], rate[1], rate[2], rate[3] = ct * vn - st * ve, st * vn + ct * ve, rate_t[2], w
    acc[0], acc[1], acc[2], acc[3] = -w * rate[1], w * rate[0], 0.0, 0.0


@njit
def plan_nodes_into(c, T, tau_state, tau0, dtau, state, nodes, rates, trust):
    """The kernel of ``plan_forecast_into``: times relative to the plan's start."""
    val = np.empty(4)
    rate = np.empty(4)
    acc = np.empty(4)
    trust = min(trust, T)
    val_t = np.empty(4)  # the plan at its trusted end, where the steady turn starts
    rate_t = np.empty(4)
    _curve_at(c, T, trust, val_t, rate_t, acc)
    _curve_at(c, T, tau_state, val, rate, acc)
    d_pos = np.empty(3)
    d_vel = np.empty(3)
    for k in range(3):
        d_pos[k] = state[k] - val[k]
        d_vel[k] = state[3 + k] - rate[k]
    d_yaw = state[I_YAW] - val[3]
    d_yaw -= 2.0 * math.pi * math.floor((d_yaw + math.pi) / (2.0 * math.pi))
    for i in range(nodes.shape[0]):
        tau = tau0 + i * dtau
        lead = tau - tau_state  # time after the measured state
        if tau > trust:
            _turn_on(val_t, rate_t, tau - trust, val, rate, acc)
        else:
            _curve_at(c, T, tau, val, rate, acc)
        for k in range(NX):
            nodes[i, k] = state[k]
            rates[i, k] = 0.0
        for k in range(3):
            nodes[i, 3 + k] = rate[k] + d_vel[k]
            nodes[i, k] = val[k] + d_pos[k] + lead * d_vel[k]
            rates[i, k] = nodes[i, 3 + k]
            rates[i, 3 + k] = acc[k]
        nodes[i, I_YAW] = val[3] + d_yaw
        rates[i, I_YAW] = rate[3]


def plan_forecast_into(
    plan: Plan,
    state: np.ndarray,
    t_state_s: float,
    t_s: float,
    dtau: float,
    nodes: np.ndarray,
    rates: np.ndarray,
    trust_s: float = math.inf,
) -> None:
    """A leader's states (``nodes``) and their rates (``rates``), each
    (N+1, 12), at t_s + i dtau from its ``plan`` and its latest measured
    ``state`` (of time ``t_state_s``): the plan, moved to pass through the
    measured position, velocity and yaw at ``t_state_s``, the rest held.
    Beyond ``trust_s`` after the plan's start the plan is not followed but
    flown on from there as a steady turn (``_turn_on``)."""
    plan_nodes_into(
        plan.coeffs, plan.duration_s, t_state_s - plan.t_s, t_s - plan.t_s, dtau, state, nodes, rates, trust_s
    )


def plan_forecast(
    plan: Plan,
    state: np.ndarray,
    t_state_s: float,
    t_s: float,
    n_steps: int,
    dtau: float,
    trust_s: float = math.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """(nodes, rates), each (N+1, 12): ``plan_forecast_into`` into new arrays."""
    nodes = np.empty((n_steps + 1, NX))
    rates = np.empty_like(nodes)
    plan_forecast_into(plan, np.asarray(state, dtype=float), t_state_s, t_s, dtau, nodes, rates, trust_s)
    return nodes, rates


__all__ = [
    "DEGREE",
    "MIN_DURATION_S",
    "N_POINTS",
    "Plan",
    "bernstein",
    "blend_plan",
    "fit_plan",
    "plan_forecast",
    "rollout_into",
    "shared_plan",
]
