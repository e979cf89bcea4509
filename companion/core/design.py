"""From a role to a controller: the measured defaults and the weight scaling.

``ControllerConfig`` holds every tuning knob in the units a person sets them
in; its defaults are the ones chosen by measurement (docs/tuning.md).
``make_controller`` turns it, a scheme and the desired formation parameters
into an ``OCP`` and a C/GMRES (or Newton) controller.

Angle outputs are weighted in metres: an error of beta at distance rho from
the axis is a displacement of about rho * beta, so Q_alpha = q_pos l_d^2 and
Q_beta = q_pos rho_d^2. Without that, unit weights mix metres and radians
badly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.cgmres.controller import Controller, SolverSettings
from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.core.ocp import OCP
from companion.core.params import HeliParams
from companion.core.state import I_PITCH, I_ROLL, NX, RATE, VEL
from companion.core.target import FormationTarget

LEADER_FORECASTS = ("horizon", "constant_velocity")


@dataclass(frozen=True)
class ControllerConfig:
    """Tuning of the formation NMPC. Units in the names; defaults measured."""

    horizon_steps: int = 20  # N_t
    horizon_dt_s: float = 0.05  # dtau: horizon T = 1 s, independent of the control period
    k_max: int = 4  # GMRES iterations per update; P = Q needs 4 (docs/tuning.md)
    warm_start: float = 0.5  # GMRES starts from this fraction of the last dU
    zeta: float = 100.0  # Eq. (28) [1/s]; 1/dt at 100 Hz
    fd_step: float = 1e-8  # h of the forward differences
    shift: bool = False  # the paper's shift of U (off: the continuation already moves U)
    q_position: float = 10.0  # per m^2 s of formation error (angles scaled to metres)
    q_yaw: float = 10.0  # per rad^2 s of heading error
    r_input: tuple[float, float, float, float] = (300.0, 300.0, 1.0, 30.0)  # M_phi, M_theta, T_M, T_T
    terminal_scale: float = 1.0  # P = terminal_scale * Q; Q keeps a shared plan's tail (docs/tuning.md)
    terminal_state_scale: float = 1.0  # terminal multiple of the state regularization
    w_velocity: float = 1.0  # relative velocity to the leaders [per (m/s)^2 s]
    w_attitude: float = 1.0  # roll/pitch about trim [per rad^2 s]
    w_rate: float = 0.1  # body rates [per (rad/s)^2 s]
    saturate: bool = True  # input bounds by dummy inputs
    dummy_weight: float = 0.01  # r_v
    collision_weight: float = 0.0  # w_c of the potential (0: off)
    collision_radius_m: float = 1.5  # r_s
    offset_free: bool = True
    observer_time_constant_s: float = 0.2
    observer_torque_time_constant_s: float = 2.0  # slower than the force: see docs/tuning.md; 0: off
    horizon_growth_rate: float = 1.0  # [1/s]
    yaw_relative: bool = True  # desired yaw relative to the leader's, so the formation turns with it
    precondition: bool = True
    newton_tol: float = 1e-6
    newton_max_iter: int = 50
    # How a follower forecasts its leaders over the horizon: "horizon", the
    # plan each leader shares (constant velocity where none is fresh), or
    # "constant_velocity" (and no plan is shared). docs/string_stability.md.
    leader_forecast: str = "horizon"
    horizon_share_every: int = 1  # a plan goes out with every k-th state (bandwidth: docs/protocol.md)
    horizon_max_age_s: float = 0.1  # an older plan is stale: constant velocity instead
    horizon_smoothing_s: float = 0.01  # the shared plan low-passed in time (core/plan.py blend_plan); 0: off
    # How far into a leader's plan its forecast follows it [s]: the plan's last
    # part lags (its inputs relax toward trim where the horizon ends), so
    # beyond this the forecast flies on from there as a steady turn.
    horizon_trust_s: float = 0.8
    # With horizon forecasts: the velocity reference of the state regularization
    # is the slot's (the leaders' frame turning at their planned yaw rate).
    slot_velocity: bool = True

    def __post_init__(self) -> None:
        if self.leader_forecast not in LEADER_FORECASTS:
            raise ValueError(
                f"leader_forecast must be one of {', '.join(LEADER_FORECASTS)} (got {self.leader_forecast!r})"
            )
        positive = (
            "horizon_max_age_s",
            "horizon_trust_s",
            "horizon_dt_s",
            "zeta",
            "q_position",
            "fd_step",
            "collision_radius_m",
            "observer_time_constant_s",
        )
        if not self.observer_torque_time_constant_s >= 0.0:
            raise ValueError("observer_torque_time_constant_s must be >= 0 (0: off)")
        for name in positive:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0.0):
                raise ValueError(f"{name} must be a finite number > 0 (got {getattr(self, name)})")
        nonneg = (
            "q_yaw",
            "terminal_scale",
            "terminal_state_scale",
            "w_velocity",
            "w_attitude",
            "w_rate",
            "collision_weight",
            "horizon_growth_rate",
            "horizon_smoothing_s",
        )
        for name in nonneg:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0 (got {getattr(self, name)})")
        if len(self.r_input) != 4 or not all(math.isfinite(r) and r > 0.0 for r in self.r_input):
            raise ValueError(f"r_input must be 4 numbers > 0 (got {self.r_input})")
        if self.horizon_steps < 1 or self.k_max < 1:
            raise ValueError("horizon_steps and k_max must be >= 1")
        if not 0.0 <= self.warm_start <= 1.0:
            raise ValueError(f"warm_start must be in [0, 1] (got {self.warm_start})")

    def solver_settings(self) -> SolverSettings:
        return SolverSettings(
            k_max=self.k_max,
            zeta=self.zeta,
            fd_step=self.fd_step,
            shift=self.shift,
            precondition=self.precondition,
            newton_tol=self.newton_tol,
            newton_max_iter=self.newton_max_iter,
            offset_free=self.offset_free,
            observer_time_constant_s=self.observer_time_constant_s,
            observer_torque_time_constant_s=self.observer_torque_time_constant_s,
            horizon_growth_rate=self.horizon_growth_rate,
            warm_start=self.warm_start,
        )


def triangle_height(l13: float, l23: float, l12: float) -> float:
    """Distance of the follower's slot from its leaders' axis (Heron)."""
    s = 0.5 * (l13 + l23 + l12)
    area2 = max(s * (s - l13) * (s - l23) * (s - l12), 0.0)
    return 2.0 * math.sqrt(area2) / max(l12, 1e-9)


def output_weights(
    config: ControllerConfig, scheme: int, desired: np.ndarray, leader_separation_m: float | None = None
) -> np.ndarray:
    """Q (4x4) with the angle outputs scaled to metres at the desired geometry."""
    q, qy = config.q_position, config.q_yaw
    if scheme == TRACK:
        return np.diag([q, q, q, qy])
    if scheme == L_ALPHA:
        return np.diag([q, q * max(desired[0], 0.5) ** 2, q, qy])
    if scheme == L_L:
        l12 = leader_separation_m if leader_separation_m is not None else 0.5 * (desired[0] + desired[1])
        rho = max(triangle_height(desired[0], desired[1], l12), 0.5)
        return np.diag([q, q, q * rho * rho, qy])
    raise ValueError(f"unknown scheme id {scheme}")


def make_problem(
    params: HeliParams,
    config: ControllerConfig,
    scheme: int,
    desired: np.ndarray,
    leader_separation_m: float | None = None,
) -> OCP:
    """The OCP of a role: prediction model, horizon and scaled weights."""
    qm = output_weights(config, scheme, np.asarray(desired, dtype=float), leader_separation_m)
    w = np.zeros(NX)
    w[VEL] = config.w_velocity
    w[I_ROLL : I_PITCH + 1] = config.w_attitude
    w[RATE] = config.w_rate
    return OCP(
        model=params,
        scheme=scheme,
        n_steps=config.horizon_steps,
        dtau=config.horizon_dt_s,
        q=qm,
        r=np.diag(config.r_input),
        p=config.terminal_scale * qm,
        saturate=config.saturate,
        dummy_weight=config.dummy_weight,
        collision_weight=config.collision_weight,
        collision_radius_m=config.collision_radius_m,
        state_weights=tuple(w),
        terminal_state_scale=config.terminal_state_scale,
        yaw_relative=config.yaw_relative,
        slot_velocity=config.slot_velocity and config.leader_forecast == "horizon",
    )


def make_controller(
    params: HeliParams,
    config: ControllerConfig,
    scheme: int,
    desired: np.ndarray,
    leader_separation_m: float | None = None,
    method: str = "cgmres",
) -> Controller:
    """A ready controller for one follower (``method``: 'cgmres' or 'newton')."""
    ocp = make_problem(params, config, scheme, desired, leader_separation_m)
    target = FormationTarget(scheme, np.asarray(desired, dtype=float))
    return Controller(ocp, target, config.solver_settings(), method=method)
