"""One control step: the state and the leaders' data in, a rotor command out.

No sockets and no clock: the simulated time ``t`` (the vehicle's) comes in
with the state, so a lockstep flight computes the same numbers whatever its
wall-clock timing. The leaders are forecast over the horizon from the plans
they share (``controller.leader_forecast: horizon``, anchored on their
latest states), at constant velocity and yaw rate where a plan is missing
or stale (or with ``constant_velocity``), shifted by the data's age; for the
group leader the path is sampled. After a solve the step's own plan
(``own_plan``) is what the companion shares with its followers.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from companion.core.design import ControllerConfig, make_controller
from companion.core.formation import ANGLE_MASK, L_ALPHA, L_L, TRACK, error_into, formation_output
from companion.core.params import HeliParams
from companion.core.path import VirtualLeader
from companion.core.plan import Plan, plan_forecast_into
from companion.core.prediction import constant_velocity_forecast, forecast_into
from companion.core.state import NX
from companion.core.target import FormationTarget
from companion.mav.protocol import Role
from companion.node.status import formation_error_m

# A transition takes the formation through geometry no formation file
# checked: for its duration the OCP's collision potential (W_c of Eq. (19),
# 1/2 w_c max(0, 1 - d^2/r_s^2)^2 per neighbour) is on against every peer,
# when the scenario's controller leaves it off. Off again once the
# transition ends, so a flight without changes flies the same numbers.
TRANSITION_COLLISION_WEIGHT = 50.0
TRANSITION_COLLISION_RADIUS_M = 3.0
# A follower rejoining after a hold moves from where it is to where it is due
# at this speed (m of formation error per s), in no more than REJOIN_MAX_S;
# less than REJOIN_MIN_S of way (a short hold) is no transition at all.
REJOIN_SPEED_MPS = 1.0
REJOIN_MAX_S = 10.0
REJOIN_MIN_S = 0.5


@dataclass
class LeaderData:
    """A peer's last state: its vehicle's time [µs] and the state."""

    t_us: int
    x: np.ndarray


@dataclass(frozen=True)
class LeaderInputs:
    """The leaders over the horizon: nodes and rates (n, N+1, 12), ages [s];
    ``planned``: per leader, whether its shared plan was used (else constant velocity)."""

    nodes: np.ndarray
    rates: np.ndarray
    ages: tuple[float, ...]
    planned: tuple[bool, ...] = ()


@dataclass(frozen=True)
class StepResult:
    """An update's input u [N m, N m, N, N] and statistics; ``error`` is the
    exception's text when the controller raised (then ``stats`` is None)."""

    u: np.ndarray
    stats: object | None
    error: str | None = None


class ControlStep:
    """The controller of the role flown, and what one update needs."""

    def __init__(
        self,
        params: HeliParams,
        config: ControllerConfig,
        period_s: float,
        path: VirtualLeader | None,
        leader_timeout_s: float = 0.5,
    ) -> None:
        self.params = params
        self.config = config
        self.period = period_s
        self.path = path
        self.leader_timeout_s = leader_timeout_s
        self.controller = None
        self.role: Role | None = None
        self.role_t0 = 0.0  # the path's time origin for TRACK
        self.last_update_t: float | None = None
        self.last_stats = None
        self._error: np.ndarray | None = np.full(4, math.nan)  # last_error, once computed
        self._tracked: tuple | None = None  # what it is computed from (track_error)
        self.ages: tuple[float, ...] = ()
        self.u_trim = params.hover_input.copy()
        self.avoid_until: float | None = None  # the collision potential is on until then (a transition)
        self._sep: float | None = None
        self._plan: Plan | None = None  # the last plan shared (smoothed: blend_plan)

    # ------------------------------------------------------------ roles

    def set_role(self, role: Role, t: float, x: np.ndarray | None, leaders: dict[int, LeaderData]) -> None:
        """Fly ``role`` from simulated time ``t``; a transition moves the
        desired values smoothly from those flown (same scheme and leaders)
        or from the geometry measured now (a new scheme or new leaders)."""
        desired = np.array(role.desired, dtype=float)
        sep = None
        if role.scheme == L_L:
            a, b = (leaders.get(s) for s in role.leaders)
            if a is not None and b is not None:
                sep = float(np.linalg.norm(a.x[:3] - b.x[:3]))
        old = self.role
        avoid = role.transition_s > 0 and self.config.collision_weight <= 0 and role.scheme != TRACK
        self.avoid_until = t + role.transition_s if avoid else None
        self._sep = sep
        config = self._config()
        if self.controller is not None and old is not None and (role.scheme, role.leaders) == (old.scheme, old.leaders):
            target = self.controller.target.transition_to(desired, t, role.transition_s)
            problem = make_controller(self.params, config, role.scheme, desired, sep).ocp
            self.controller.set_problem(problem, target)
        else:
            self.controller = make_controller(self.params, config, role.scheme, desired, sep)
            if role.scheme == TRACK:
                self.role_t0 = t if x is not None else 0.0
            start = self.measure(role, x, leaders) if role.transition_s > 0 else None
            if start is not None:
                # A new scheme or new leaders: from the geometry flown now,
                # measured in the new scheme, to the new desired values.
                target = FormationTarget(role.scheme, desired, start=start, t_start=t, duration=role.transition_s)
                self.controller.set_target(target)
        self.role = role

    def measure(self, role: Role, x: np.ndarray | None, leaders: dict[int, LeaderData]) -> np.ndarray | None:
        """The role's outputs at state ``x`` and the leaders' data, if known."""
        if x is None or role.scheme == TRACK:
            return None
        data = [leaders.get(s) for s in role.leaders]
        if any(d is None for d in data):
            return None
        y, _ = formation_output(role.scheme, x, np.array([d.x for d in data]), self.params, self.config.yaw_relative)
        return y

    # ------------------------------------------------------------ leaders

    def leader_inputs(
        self, t: float, leaders: dict[int, LeaderData], plans: dict[int, Plan] | None = None
    ) -> LeaderInputs | None:
        """The role's leaders over the horizon at time ``t``, or None if any
        is missing or older than the leader timeout (simulated seconds).
        ``plans``: the leaders' shared plans (by system id), used when the
        controller forecasts by horizon and the plan is fresh."""
        ocp = self.controller.ocp
        n_steps, dtau = ocp.n_steps, ocp.dtau
        if self.role.scheme == TRACK:
            tp = t - self.role_t0
            nodes = self.path.states(tp + dtau * np.arange(n_steps + 1))[None]
            rates = np.zeros_like(nodes)
            rates[0, :, 0:3] = nodes[0, :, 3:6]
            rates[0, :, 8] = nodes[0, :, 11]
            return LeaderInputs(nodes, rates, (0.0,))
        datas, ages = [], []
        for s in self.role.leaders:
            d = leaders.get(s)
            if d is None:
                return None
            age = t - d.t_us * 1e-6
            if age > self.leader_timeout_s:
                return None
            datas.append(d)
            ages.append(max(age, 0.0))
        nodes = np.empty((len(datas), n_steps + 1, NX))
        rates = np.empty_like(nodes)
        planned = [False] * len(datas)
        horizon = bool(plans) and self.config.leader_forecast == "horizon"
        for j, (s, d) in enumerate(zip(self.role.leaders, datas, strict=True)):
            # Each leader is forecast once: by its plan when that is fresh,
            # else at constant velocity.
            x = np.ascontiguousarray(d.x, dtype=float)
            plan = plans.get(s) if horizon else None
            t_state = d.t_us * 1e-6
            # Stale: older than the limit now, or made after the state it
            # would be anchored on (a state lost, the plan of a newer one).
            if plan is None or t - plan.t_s > self.config.horizon_max_age_s or plan.t_s > t_state + 1e-9:
                forecast_into(x, ages[j], float(dtau), nodes[j], rates[j])
                continue
            trust = self.config.horizon_trust_s
            plan_forecast_into(plan, x, t_state, t_state + ages[j], dtau, nodes[j], rates[j], trust)
            planned[j] = True
        return LeaderInputs(nodes, rates, tuple(ages), tuple(planned))

    def own_plan(self, t: float, x: np.ndarray) -> Plan | None:
        """The trajectory the last update planned from ``x`` at ``t``, as a
        Bézier to share (None: nothing to share -- no controller, a plan
        too short just after a start, or forecasts by constant velocity)."""
        if self.controller is None or self.config.leader_forecast != "horizon":
            return None
        c = self.config
        self._plan = self.controller.shared_plan(t, x, self._plan, c.horizon_smoothing_s, c.horizon_max_age_s)
        return self._plan

    def _config(self) -> ControllerConfig:
        if self.avoid_until is None:
            return self.config
        return dataclasses.replace(
            self.config,
            collision_weight=TRANSITION_COLLISION_WEIGHT,
            collision_radius_m=max(self.config.collision_radius_m, TRANSITION_COLLISION_RADIUS_M),
        )

    def avoiding(self, t: float) -> bool:
        """The collision potential is on now (the scenario's, or a transition's)."""
        return self.config.collision_weight > 0 or (self.avoid_until is not None and t < self.avoid_until)

    def end_transition(self, t: float) -> None:
        """After a transition: the scenario's own problem again (potential off)."""
        if self.avoid_until is not None and t >= self.avoid_until and self.controller is not None:
            self.avoid_until = None
            problem = make_controller(
                self.params, self.config, self.role.scheme, self.controller.target.desired, self._sep
            ).ocp
            self.controller.set_problem(problem, self.controller.target)

    def obstacles(self, t: float, own_sysid: int, peers: dict[int, LeaderData]) -> np.ndarray | None:
        """Every peer heard in the last second, forecast (collision avoidance)."""
        if not self.avoiding(t):
            return None
        others = [d for s, d in sorted(peers.items()) if s != own_sysid and t - d.t_us * 1e-6 <= 1.0]
        if not others:
            return None
        ocp = self.controller.ocp
        ages = np.array([max(t - d.t_us * 1e-6, 0.0) for d in others])
        nodes, _ = constant_velocity_forecast(np.array([d.x for d in others]), ocp.n_steps, ocp.dtau, ages)
        return np.ascontiguousarray(nodes[:, :, :3])

    # ------------------------------------------------------------ the update

    def dt_since_last(self, t: float) -> float:
        """The step of the continuation since the last update.

        After lost states or a stalled process the step since the last update
        is longer; the continuation U += dt dU contracts F by (1 - zeta dt)
        (Eq. (28) discretized), which overshoots beyond zeta dt = 1 and
        diverges beyond 2: a 0.2 s gap in a transient took |F| past 1e5. One
        step of 1/zeta removes the whole residual, so none needs more (nor
        more than the control period, where that is the longer). The
        disturbance observer, which takes the same dt, then reads one longer
        interval's velocity change as a larger acceleration, of which it
        takes dt / its time constant (5 %) into its estimate: small, clamped."""
        dt = self.period if self.last_update_t is None else max(t - self.last_update_t, 1e-4)
        return min(dt, max(self.period, 1.0 / self.config.zeta))

    def update(self, t: float, x: np.ndarray, inputs: LeaderInputs, obstacles: np.ndarray | None) -> StepResult:
        """One controller update at simulated time ``t``. Any exception of
        the controller (numba's or the plain-Python fallback's) comes back
        as ``error``, never raised: the companion holds and keeps running."""
        self.end_transition(t)
        try:
            u, stats = self.controller.update(
                t, x, inputs.nodes, self.dt_since_last(t), leader_rates=inputs.rates, obstacles=obstacles
            )
        except Exception as exc:
            return StepResult(self.u_trim, None, f"{type(exc).__name__}: {exc}")
        self.last_update_t = t
        self.last_stats = stats
        self.ages = inputs.ages
        return StepResult(u, stats)

    def track_error(self, t: float, x: np.ndarray, inputs: LeaderInputs) -> None:
        """Keep what the formation error at ``t`` is computed from; it is
        computed when read (``last_error``: the status report, 5 Hz), not
        at every step."""
        target = self.controller.target  # replaced, never changed, by a new role
        self._tracked = (t, x.copy(), inputs.nodes[:, 0].copy(), self.role.scheme, target)
        self._error = None

    @property
    def last_error(self) -> np.ndarray:
        """The formation error of the last solved step (NaN where the
        plain-Python fallback raises on values numba carries as NaN)."""
        if self._error is None:
            t, x, leaders, scheme, target = self._tracked
            e = np.full(4, math.nan)
            try:
                y, _ = formation_output(scheme, x, leaders, self.params, self.config.yaw_relative)
                error_into(scheme, y, target.at(t), e)
            except (ValueError, ArithmeticError):
                e[:] = math.nan
            self._error = e
        return self._error

    def reset(self) -> None:
        """Forget the solution (a re-init or a rejoin): the next update starts again."""
        if self.controller is not None:
            self.controller.reset()
        self.last_update_t = None

    def rejoin(self, t: float, x: np.ndarray, leaders: dict[int, LeaderData]) -> float:
        """After a hold: forget the solution and move the desired values from
        the geometry flown now to where they are due, at REJOIN_SPEED_MPS
        (at most REJOIN_MAX_S), with the collision potential on meanwhile as
        in any transition. Returns the transition's duration (0: none).

        A hold (a leader lost, a failed solve) leaves the vehicle in its own
        position hold while the formation flies on, and a leader that comes
        back (restarted) may itself be metres off its slot: restarted at the
        full error -- for an l-l follower towards a triangle that may not
        exist with its leaders as they are -- the residual grew past the
        re-init limit again and again (1.2e5, 1.4e7 after a leader's
        restart in the paper's six), and the follower came within 2.19 m
        of its neighbour."""
        self.reset()
        role, ctrl = self.role, self.controller
        if role is None or ctrl is None or role.scheme == TRACK:
            return 0.0
        start = self.measure(role, x, leaders)
        if start is None:
            return 0.0
        target = ctrl.target
        due = target.at(t)
        gap = start - due
        angles = np.array(ANGLE_MASK[role.scheme])
        gap[angles] = (gap[angles] + math.pi) % (2.0 * math.pi) - math.pi
        duration = min(REJOIN_MAX_S, formation_error_m(role, gap) / REJOIN_SPEED_MPS)
        if duration < REJOIN_MIN_S:
            return 0.0
        remaining = max(target.t_start + target.duration - t, 0.0)
        duration = max(duration, remaining)  # a transition under way ends no earlier
        new = FormationTarget(role.scheme, target.desired, start=start, t_start=t, duration=duration)
        if self.config.collision_weight <= 0 and (self.avoid_until is None or self.avoid_until < t + duration):
            self.avoid_until = t + duration
            problem = make_controller(self.params, self._config(), role.scheme, target.desired, self._sep).ocp
            ctrl.set_problem(problem, new)
        else:
            ctrl.set_target(new)
        return duration

    def desired(self, t: float) -> np.ndarray:
        return self.controller.target.at(t) if self.controller is not None else np.full(4, math.nan)


def sample_steps(
    params: HeliParams, config: ControllerConfig, period_s: float, path: VirtualLeader | None
) -> list[tuple[str, ControlStep, np.ndarray, LeaderInputs]]:
    """(scheme name, step, state, leader inputs) of every scheme, on a
    helicopter hovering 4 m from its leaders: what ``exercise`` runs
    once before a companion answers as ready, and what ``prepare`` times."""
    x = np.zeros(NX)
    x[2] = -10.0
    leaders = {101: LeaderData(0, x.copy()), 102: LeaderData(0, x.copy())}
    leaders[101].x[0] += 4.0
    leaders[102].x[0] += 2.0
    leaders[102].x[1] += 3.5
    roles = [
        ("l-alpha", Role(L_ALPHA, (101,), (4.0, math.pi, 0.0, 0.0))),
        ("l-l", Role(L_L, (101, 102), (4.0, 4.0, math.pi / 2, 0.0))),
    ]
    if path is not None:
        roles.insert(0, ("track", Role(TRACK, (), (0.0, 0.0, 0.0, 0.0))))
    out = []
    for name, role in roles:
        step = ControlStep(params, config, period_s, path)
        step.set_role(role, 0.0, x, leaders)
        inputs = step.leader_inputs(0.0, leaders)
        out.append((name, step, x, inputs))
    return out


def exercise(params: HeliParams, config: ControllerConfig, period_s: float, path: VirtualLeader | None) -> None:
    """One step of every scheme through everything the loop calls (the
    forecast, the update, the formation error), so that no kernel is first
    loaded (or compiled) in the middle of a flight."""
    for _name, step, x, inputs in sample_steps(params, config, period_s, path):
        step.update(0.0, x, inputs, None)
        step.track_error(0.0, x, inputs)
        if not np.all(np.isfinite(step.last_error)):  # computed when read: its kernels too
            raise RuntimeError(f"{_name}: the sample step has no formation error")
        step.leader_inputs(period_s, {101: LeaderData(0, x), 102: LeaderData(0, x)})
        plan = step.own_plan(0.0, x)
        if plan is not None:
            step.leader_inputs(period_s, {101: LeaderData(10000, x), 102: LeaderData(10000, x)}, {101: plan, 102: plan})


def time_updates(step: ControlStep, x: np.ndarray, inputs: LeaderInputs, n: int) -> np.ndarray:
    """Wall µs of ``n`` successive updates from ``x`` (what ``prepare`` shows)."""
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        step.update(i * step.period, x, inputs, None)
        out[i] = (time.perf_counter() - t0) * 1e6
    return out


__all__ = ["ControlStep", "LeaderData", "LeaderInputs", "StepResult", "exercise", "sample_steps", "time_updates"]
