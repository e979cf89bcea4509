"""A closed loop without MAVLink: controllers around the ``World``, in one process.

For the tests, the benchmarks and tuning. The helicopters are the World's
airframes -- the same truth plant, ground, wind and autopilot that the
SITL flies -- and only the link differs: a helicopter with a role is flown
by its controller from t = 0 (an ``offboard`` start), fed with
constant-velocity forecasts of its leaders' truth states, its command
reaching the world in the same period; one without a role hovers on its
autopilot's hover-hold. A controller that produces no finite input sends
nothing that period, and the autopilot's failsafe takes over as in a
flight.

A role is the formation protocol's ``Role`` (scheme, leaders by system id,
desired outputs): helicopter k of the list has system id k + 1, and a
``TRACK`` role follows the path's virtual leader (``virtual_leader(t)``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.config.scenario import GustSpec, TurbulenceSpec
from companion.core.design import ControllerConfig, make_controller
from companion.core.formation import TRACK, error_into, formation_output
from companion.core.params import HeliParams
from companion.core.prediction import constant_velocity_forecast
from companion.core.state import NX
from companion.mav.protocol import Role, validate_role
from sim_backend.world import NU, Airframe, World


@dataclass
class Vehicle:
    """One helicopter of an in-process flight; ``role`` None: it hovers on its autopilot."""

    truth: HeliParams  # the plant's parameters
    model: HeliParams  # the controller's prediction model (and the autopilot's)
    x0: np.ndarray
    role: Role | None = None
    gust: bool = False  # the flight's gust acts on it
    turbulence: bool = False  # ... and its turbulence


@dataclass
class FlightLog:
    t: np.ndarray  # (T,)
    x: np.ndarray  # (T, n, 12) states after each period
    u: np.ndarray  # (T, n, 4) the inputs the rotors had during it
    error: np.ndarray  # (T, n, 4) formation error (wrapped), nan without a role
    solve_time_s: np.ndarray  # (T, n), nan without a role
    f_norm: np.ndarray  # (T, n)
    mode: np.ndarray  # (T, n) the autopilot's mode during the period (world.py)
    stats: list = field(default_factory=list)
    # Shadow controllers: name -> (solve_time_s (T, n), f_norm (T, n), stats)
    shadows: dict = field(default_factory=dict)


def fly(
    vehicles: Sequence[Vehicle],
    duration_s: float,
    config: ControllerConfig | None = None,
    dt: float = 0.01,
    plant_dt: float = 0.002,
    method: str = "cgmres",
    virtual_leader: Callable[[float], np.ndarray] | None = None,
    shadows: dict[str, tuple[str, ControllerConfig]] | None = None,
    gust: GustSpec | None = None,
    turbulence: TurbulenceSpec | None = None,
    ground_down_m: float = 0.0,
    seed: int = 0,
) -> FlightLog:
    """Fly the group for ``duration_s`` and log it.

    ``virtual_leader(t)``: the 12-state of the path's virtual leader (for
    TRACK roles). ``shadows``: name -> (method, config) of controllers that
    solve every follower's problem at the same states right after the
    flying one, without being applied: a fair side-by-side timing on a
    noisy machine. ``gust``, ``turbulence``, ``ground_down_m`` and ``seed``
    are the world's (``World``).
    """
    config = config or ControllerConfig()
    n = len(vehicles)
    sysids = set(range(1, n + 1))
    for k, v in enumerate(vehicles):
        if v.role is not None:
            validate_role(v.role, k + 1, sysids)  # a RoleError (ValueError) names what is wrong
            if v.role.transition_s != 0:
                raise ValueError(f"vehicle {k + 1}: an in-process role takes effect at once (transition_s = 0)")
            if v.role.scheme == TRACK and virtual_leader is None:
                raise ValueError(f"vehicle {k + 1} tracks the path, but no virtual_leader was given")
    airframes = [
        Airframe(
            v.model, v.x0, "air" if v.role is None else "offboard", truth=v.truth, gust=v.gust, turbulence=v.turbulence
        )
        for v in vehicles
    ]
    world = World(
        airframes,
        gust=gust,
        turbulence=turbulence,
        ground_down_m=ground_down_m,
        max_plant_step_s=plant_dt,
        seed=seed,
    )
    x = world.reset(seed)

    def build(cfg: ControllerConfig, how: str) -> list:
        out = []
        for v in vehicles:
            if v.role is None:
                out.append(None)
                continue
            sep = None
            if len(v.role.leaders) == 2:
                a, b = (s - 1 for s in v.role.leaders)
                sep = float(np.linalg.norm(x[a, :3] - x[b, :3]))
            out.append(make_controller(v.model, cfg, v.role.scheme, np.array(v.role.desired), sep, how))
        return out

    controllers = build(config, method)
    shadow_ctls = {name: build(cfg, how) for name, (how, cfg) in (shadows or {}).items()}
    steps = round(duration_s / dt)
    log = FlightLog(
        t=np.arange(1, steps + 1) * dt,
        x=np.zeros((steps, n, NX)),
        u=np.zeros((steps, n, NU)),
        error=np.full((steps, n, 4), np.nan),
        solve_time_s=np.full((steps, n), np.nan),
        f_norm=np.full((steps, n), np.nan),
        mode=np.zeros((steps, n), dtype=np.int8),
    )
    for name in shadow_ctls:
        log.shadows[name] = (np.full((steps, n), np.nan), np.full((steps, n), np.nan), [])
    commands = np.empty((n, NU))
    e = np.empty(4)
    for step in range(steps):
        t = world.t
        commands[:] = np.nan  # no command from a helicopter without a controller
        for i, (v, ctl) in enumerate(zip(vehicles, controllers, strict=True)):
            if ctl is None:
                continue
            states = _leader_states(v.role, x, t, virtual_leader)
            nodes, rates = constant_velocity_forecast(states, ctl.ocp.n_steps, ctl.ocp.dtau)
            u, st = ctl.update(t, x[i], nodes, dt, leader_rates=rates)
            if np.all(np.isfinite(u)):
                commands[i] = u
            for name, ctls in shadow_ctls.items():
                _, sst = ctls[i].update(t, x[i], nodes, dt, leader_rates=rates)
                times, norms, sstats = log.shadows[name]
                times[step, i] = sst.solve_time_s
                norms[step, i] = sst.f_norm
                sstats.append((step, i, sst))
            log.solve_time_s[step, i] = st.solve_time_s
            log.f_norm[step, i] = st.f_norm
            log.stats.append((step, i, st))
        x = world.step(commands, dt)
        log.x[step] = x
        for i, ap in enumerate(world.autopilots):
            log.u[step, i] = ap.applied
            log.mode[step, i] = ap.mode
        for i, v in enumerate(vehicles):
            if v.role is not None:
                leaders = _leader_states(v.role, x, world.t, virtual_leader)
                y, _ = formation_output(v.role.scheme, x[i], leaders, v.model, config.yaw_relative)
                error_into(v.role.scheme, y, np.asarray(v.role.desired, dtype=float), e)
                log.error[step, i] = e
    return log


def _leader_states(
    role: Role, x: np.ndarray, t: float, virtual_leader: Callable[[float], np.ndarray] | None
) -> np.ndarray:
    """The leaders' truth states (system id k is row k - 1); TRACK: the path's."""
    if role.scheme == TRACK:
        return np.asarray(virtual_leader(t), dtype=float).reshape(1, NX)
    return x[[s - 1 for s in role.leaders]]
