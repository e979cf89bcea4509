"""A closed loop without MAVLink: truth plants and controllers in one process.

Used by the core's tests and benchmarks (and handy for tuning): every
helicopter is a truth plant (RK4 at ``plant_dt``, its own parameters) and,
if it has a role, a controller fed with constant-velocity forecasts of its
leaders. A helicopter without a role holds its hover trim input; a role
whose leader is ``VIRTUAL`` tracks the scenario's path function.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.core.design import ControllerConfig, make_controller
from companion.core.formation import error_into, formation_output, scheme_id
from companion.core.params import HeliParams
from companion.core.prediction import constant_velocity_forecast
from companion.core.state import NX
from sim_backend.plant import integrate_into

VIRTUAL = -1  # leader index of the scenario's virtual leader


@dataclass(frozen=True)
class Role:
    """A follower's scheme, leaders (vehicle indices) and desired outputs."""

    scheme: str | int
    leaders: tuple[int, ...]
    desired: tuple[float, float, float, float]


@dataclass
class Vehicle:
    truth: HeliParams  # the plant's parameters
    model: HeliParams  # the controller's prediction model
    x0: np.ndarray
    role: Role | None = None


@dataclass
class FlightLog:
    t: np.ndarray  # (T,)
    x: np.ndarray  # (T, n, 12) states after each period
    u: np.ndarray  # (T, n, 4)
    error: np.ndarray  # (T, n, 4) formation error (wrapped), nan without a role
    solve_time_s: np.ndarray  # (T, n), nan without a role
    f_norm: np.ndarray  # (T, n)
    stats: list = field(default_factory=list)
    # Shadow controllers: name -> (solve_time_s (T, n), f_norm (T, n), stats)
    shadows: dict = field(default_factory=dict)


def _disturbance_none(t: float, i: int) -> np.ndarray:
    return np.zeros(6)


def fly(
    vehicles: list[Vehicle],
    duration_s: float,
    config: ControllerConfig | None = None,
    dt: float = 0.01,
    plant_dt: float = 0.002,
    method: str = "cgmres",
    disturbance: Callable[[float, int], np.ndarray] = _disturbance_none,
    virtual_leader: Callable[[float], np.ndarray] | None = None,
    shadows: dict[str, tuple[str, ControllerConfig]] | None = None,
) -> FlightLog:
    """Fly the group for ``duration_s`` and log it.

    ``disturbance(t, i)``: the force/torque [F_I, tau_B] on vehicle i (wind).
    ``virtual_leader(t)``: the 12-state of the path's virtual leader.
    ``shadows``: name -> (method, config) of controllers that solve every
    follower's problem at the same states right after the flying one,
    without being applied: a fair side-by-side timing on a noisy machine.
    """
    config = config or ControllerConfig()
    n = len(vehicles)
    x = np.array([np.asarray(v.x0, dtype=float) for v in vehicles])

    def build(cfg: ControllerConfig, how: str) -> list:
        out = []
        for v in vehicles:
            if v.role is None:
                out.append(None)
                continue
            sep = None
            if len(v.role.leaders) == 2:
                a, b = v.role.leaders
                sep = float(np.linalg.norm(x[a, :3] - x[b, :3]))
            out.append(make_controller(v.model, cfg, scheme_id(v.role.scheme), np.array(v.role.desired), sep, how))
        return out

    controllers = build(config, method)
    shadow_ctls = {name: build(cfg, how) for name, (how, cfg) in (shadows or {}).items()}
    steps = round(duration_s / dt)
    sub = max(1, int(np.ceil(dt / plant_dt - 1e-9)))
    log = FlightLog(
        t=np.arange(1, steps + 1) * dt,
        x=np.zeros((steps, n, NX)),
        u=np.zeros((steps, n, 4)),
        error=np.full((steps, n, 4), np.nan),
        solve_time_s=np.full((steps, n), np.nan),
        f_norm=np.full((steps, n), np.nan),
    )
    for name in shadow_ctls:
        log.shadows[name] = (np.full((steps, n), np.nan), np.full((steps, n), np.nan), [])
    k_work = np.empty((6, NX))
    e = np.empty(4)
    t = 0.0
    for step in range(steps):
        u_all = np.zeros((n, 4))
        for i, (v, ctl) in enumerate(zip(vehicles, controllers, strict=True)):
            if ctl is None:
                u_all[i] = v.model.hover_input
                continue
            states = _leader_states(v.role, x, t, virtual_leader)
            nodes, rates = constant_velocity_forecast(states, ctl.ocp.n_steps, ctl.ocp.dtau)
            u, st = ctl.update(t, x[i], nodes, dt, leader_rates=rates)
            u_all[i] = u
            for name, ctls in shadow_ctls.items():
                _, sst = ctls[i].update(t, x[i], nodes, dt, leader_rates=rates)
                times, norms, sstats = log.shadows[name]
                times[step, i] = sst.solve_time_s
                norms[step, i] = sst.f_norm
                sstats.append((step, i, sst))
            log.solve_time_s[step, i] = st.solve_time_s
            log.f_norm[step, i] = st.f_norm
            log.stats.append((step, i, st))
        for i, v in enumerate(vehicles):
            integrate_into(x[i], u_all[i], v.truth.packed, disturbance(t, i), dt / sub, sub, k_work)
        t += dt
        log.x[step] = x
        log.u[step] = u_all
        for i, v in enumerate(vehicles):
            if v.role is not None:
                sid = scheme_id(v.role.scheme)
                y, _ = formation_output(
                    sid, x[i], _leader_states(v.role, x, t, virtual_leader), v.model, config.yaw_relative
                )
                error_into(sid, y, np.asarray(v.role.desired, dtype=float), e)
                log.error[step, i] = e
    return log


def _leader_states(
    role: Role, x: np.ndarray, t: float, virtual_leader: Callable[[float], np.ndarray] | None
) -> np.ndarray:
    out = np.empty((len(role.leaders), NX))
    for j, idx in enumerate(role.leaders):
        if idx == VIRTUAL:
            if virtual_leader is None:
                raise ValueError("a role follows the virtual leader but no path was given")
            out[j] = virtual_leader(t)
        else:
            out[j] = x[idx]
    return out
