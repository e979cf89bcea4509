"""The formation NMPC behind one small API: C/GMRES (Section IV-B) or the Newton baseline.

::

    controller = Controller(ocp, target, settings, method="cgmres")  # or "newton"
    u, stats = controller.update(t, x, leaders, dt)

``leaders`` are the leaders' predicted states on the horizon grid
t + k dtau (k = 0, 1, ...), shape (n_leaders, n_nodes, 12), e.g. from
``prediction.constant_velocity_forecast``; optional ``leader_rates`` of the
same shape are their time derivatives (by default the differences between
nodes). ``obstacles`` (n, n_nodes, 3) are other helicopters' predicted
positions for the optional collision potential.

The pieces, in the shape of Ohtsuka's C/GMRES codes: ``residual`` (F of
Eq. 27), ``continuation`` (b and A v of Eqs. 28-29), ``gmres``,
``preconditioner``, ``newton`` (the baseline and the start), ``horizon``
(T(t) and the horizon's inputs), ``arena`` (the scratch layout) and
``update`` (one compiled call per update); the disturbance observer keeps
its own state (``companion.core.observer``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from companion.core.cgmres.arena import (
    F_STARTED,
    P_CFG,
    P_HP,
    P_S,
    P_TP,
    PROB_SIZE,
    S_DTAU,
    S_GROWTH,
    S_H,
    S_TOL,
    S_WARM,
    S_ZETA,
    Layout,
)
from companion.core.cgmres.residual import C_SIZE, Horizon, residual_into, workspace_size
from companion.core.cgmres.update import METHOD_CGMRES, METHOD_NEWTON, step_kernel
from companion.core.jit import HAVE_NUMBA
from companion.core.observer import DisturbanceObserver
from companion.core.params import HP_SIZE
from companion.core.plan import Plan, rollout_into, shared_plan
from companion.core.state import NX
from companion.core.target import T_SIZE, FormationTarget

if TYPE_CHECKING:
    from companion.core.ocp import OCP

METHODS = {"cgmres": METHOD_CGMRES, "newton": METHOD_NEWTON}


@dataclass(frozen=True)
class SolverSettings:
    """Knobs of the solvers (the problem's weights live in ``OCP``).

    Defaults are the measured ones of docs/tuning.md.
    """

    k_max: int = 3  # GMRES iterations per C/GMRES update
    zeta: float = 100.0  # Eq. (28) decay rate of F [1/s], about 1/dt
    fd_step: float = 1e-8  # forward-difference step h [s and U units]
    shift: bool = False  # the paper's shift of U after the update
    precondition: bool = True  # block-Jacobi right preconditioner in GMRES
    newton_tol: float = 1e-6  # |F| at which Newton stops (baseline and start)
    newton_max_iter: int = 50
    newton_inner: int = 60  # GMRES iterations per Newton step (at most)
    offset_free: bool = True  # estimate a disturbance force/torque
    observer_time_constant_s: float = 0.2
    observer_torque_time_constant_s: float = 2.0  # slower than the force: see docs/tuning.md; 0: off
    # Horizon T(t) = T_f (1 - exp(-rate (t - t_start))) after every (re)start;
    # 0 starts with Newton on the full horizon.
    horizon_growth_rate: float = 1.0
    warm_start: float = 0.5  # GMRES starts from warm_start * the last dU (docs/tuning.md)

    def __post_init__(self) -> None:
        if self.k_max < 1:
            raise ValueError(f"k_max must be >= 1 (got {self.k_max})")
        if not self.zeta > 0.0:
            raise ValueError(f"zeta must be > 0 (got {self.zeta})")
        if not 0.0 < self.fd_step < 1e-2:
            raise ValueError(f"fd_step must be in (0, 1e-2) (got {self.fd_step})")
        if self.newton_max_iter < 1 or self.newton_inner < 1 or not self.newton_tol > 0.0:
            raise ValueError("Newton settings must be positive")
        if not self.observer_time_constant_s > 0.0:
            raise ValueError("observer_time_constant_s must be > 0")
        if not self.observer_torque_time_constant_s >= 0.0:
            raise ValueError("observer_torque_time_constant_s must be >= 0 (0: no torque estimate)")
        if not self.horizon_growth_rate >= 0.0:
            raise ValueError(f"horizon_growth_rate must be >= 0 (got {self.horizon_growth_rate})")
        if not 0.0 <= self.warm_start <= 1.0:
            raise ValueError(f"warm_start must be in [0, 1] (got {self.warm_start})")


class SolveStats(NamedTuple):
    """What one update did (a NamedTuple: built at 100 Hz, it must be cheap).

    ``f_norm`` is |F(t, x, U)| of the solution the update started from (for
    C/GMRES: how far the last update's solution is from optimal at the new
    state; for Newton: after its solve). ``ok`` is False when the state was
    not finite or the solver produced a non-finite residual.
    """

    f_norm: float
    gmres_iterations: int
    gmres_residual: float
    solve_time_s: float
    f_evaluations: int
    newton_iterations: int = 0
    initialized: bool = False  # this update (re)started the solution

    @property
    def ok(self) -> bool:
        return math.isfinite(self.f_norm) and math.isfinite(self.gmres_residual)


_NO_OBSTACLES = np.zeros((0, 1, 3))


def _step_quietly(*args: object) -> tuple:
    """The plain-Python update: it computes on numpy scalars, which give NaN
    and inf as the compiled kernel does, here without a warning each."""
    with np.errstate(all="ignore"):
        return step_kernel(*args)


_step = step_kernel if HAVE_NUMBA else _step_quietly


class Controller:
    """Saffarian & Fahimi's non-iterative NMPC (``method="cgmres"``: one
    continuation step per update) or the baseline (``method="newton"``:
    F(U) = 0 solved to ``newton_tol`` at every step)."""

    def __init__(
        self,
        ocp: OCP,
        target: FormationTarget,
        settings: SolverSettings | None = None,
        method: str = "cgmres",
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected 'cgmres' or 'newton'")
        self.method = method
        self._method_id = METHODS[method]
        self._rollout: tuple[np.ndarray, np.ndarray] | None = None  # shared_plan's buffers (X, XD)
        self.settings = settings or SolverSettings()
        s = self.settings
        self._ocp = ocp
        self._prob = np.zeros(PROB_SIZE)
        self.observer = DisturbanceObserver(
            ocp.model, s.offset_free, s.observer_time_constant_s, s.observer_torque_time_constant_s
        )
        self._layout = self._new_layout(0)
        self._pack()
        self.set_target(target)
        self.reset()

    @property
    def ocp(self) -> OCP:
        return self._ocp

    def _new_layout(self, n_obstacles: int) -> Layout:
        ocp, s = self._ocp, self.settings
        header = {
            "n_steps": ocp.n_steps,
            "scheme": ocp.scheme,
            "sat": int(ocp.saturate),
            "k_max": s.k_max,
            "precondition": int(s.precondition),
            "block": ocp.block,
            "size": ocp.size,
            "kdim": max(s.k_max, min(s.newton_inner, ocp.size)),
            "newton_max_iter": s.newton_max_iter,
            "shift": int(s.shift),
        }
        return Layout(ocp.n_steps, header, ocp.n_leaders, n_obstacles)

    def _pack(self) -> None:
        ocp, s, prob = self._ocp, self.settings, self._prob
        prob[P_HP : P_HP + HP_SIZE] = ocp.model.packed
        prob[P_CFG : P_CFG + C_SIZE] = ocp.cfg
        sv = prob[P_S:]
        sv[S_H] = s.fd_step
        sv[S_ZETA] = s.zeta
        sv[S_TOL] = s.newton_tol
        sv[S_GROWTH] = s.horizon_growth_rate
        sv[S_DTAU] = ocp.dtau
        sv[S_WARM] = s.warm_start
        self.observer.set_model(ocp.model)

    def set_problem(self, ocp: OCP, target: FormationTarget) -> None:
        """Swap in a new problem (a new role or new weights). A problem of
        the same size keeps U and dU as the warm start; otherwise the next
        update restarts. The disturbance estimate is kept either way."""
        old = self._layout
        same = ocp.size == self._ocp.size and ocp.n_steps == self._ocp.n_steps
        self._ocp = ocp
        self._layout = self._new_layout(old.n_obstacles)
        self._pack()
        self.set_target(target)
        lay = self._layout
        lay.view("uout")[:] = old.view("uout")
        lay.view("flags")[:] = old.view("flags")
        if same:
            lay.view("U")[:] = old.view("U")
            lay.view("dU")[:] = old.view("dU")
        else:
            lay.view("flags")[F_STARTED] = 0.0

    def set_target(self, target: FormationTarget) -> None:
        """New desired parameters (or a transition) for the same scheme."""
        if target.scheme != self._ocp.scheme:
            raise ValueError("a new scheme needs a new problem (set_problem)")
        self.target = target
        self._prob[P_TP : P_TP + T_SIZE] = target.packed

    def reset(self) -> None:
        """Forget the solution and the disturbance estimate: the next update
        starts again (Newton on a short horizon that then grows)."""
        self._layout.arena[:] = 0.0
        self._layout.view("uout")[:] = self._ocp.model.hover_input
        self.observer.reset()

    @property
    def U(self) -> np.ndarray:
        """The horizon's unknowns (a view)."""
        return self._layout.view("U")

    @property
    def dU(self) -> np.ndarray:
        return self._layout.view("dU")

    @property
    def disturbance(self) -> np.ndarray:
        """Current estimate [F_I (3) N, tau_B (3) N m] (zeros if disabled)."""
        return self.observer.disturbance.copy()

    @property
    def horizon_dt(self) -> float:
        """The horizon step of the last update, T(t)/N."""
        return float(self._layout.view("dts")[0])

    @property
    def predicted_states(self) -> np.ndarray:
        """The (N+1, 12) state rollout of the last residual evaluation."""
        n1 = self._ocp.n_steps + 1
        return self._layout.view("ws")[: n1 * NX].reshape(n1, NX).copy()

    def planned_states(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """(dtau, states (N+1, 12)): the trajectory the current solution plans
        from ``x`` (the state of the last update), the rollout of Eq. (18)
        under U with the disturbance estimate, on the horizon step of the
        last update. What a leader shares with its followers."""
        ocp = self._ocp
        X = np.empty((ocp.n_steps + 1, NX))
        XD = np.empty_like(X)
        dtau = self.horizon_dt
        rollout_into(
            np.asarray(x, dtype=float), self.U, ocp.block, dtau, ocp.model.packed, self.observer.disturbance, X, XD
        )
        return dtau, X

    def shared_plan(self, t: float, x: np.ndarray, prev: Plan | None, time_constant_s: float, max_gap_s: float):
        """The Bézier of ``planned_states(x)`` at ``t``, smoothed against the
        plan shared before (``plan.shared_plan``; None if there is nothing
        to share), without allocating the rollout."""
        ocp = self._ocp
        if self._rollout is None or self._rollout[0].shape[0] != ocp.n_steps + 1:
            self._rollout = (np.empty((ocp.n_steps + 1, NX)), np.empty((ocp.n_steps + 1, NX)))
        X, XD = self._rollout
        x = np.asarray(x, dtype=float)
        dist = self.observer.disturbance
        hp = ocp.model.packed
        return shared_plan(prev, t, x, self.U, ocp.block, self.horizon_dt, hp, dist, time_constant_s, max_gap_s, X, XD)

    def residual_norm(self, x: np.ndarray) -> float:
        """|F(t, x, U)| of the current solution with the horizon inputs of
        the last update (one extra evaluation, for benchmarks and tests)."""
        ocp, lay = self._ocp, self._layout
        F = np.empty(ocp.size)
        hz = Horizon(
            ocp.n_steps,
            ocp.scheme,
            ocp.saturate,
            ocp.model.packed,
            ocp.cfg,
            lay.view("dts"),
            lay.view("ref"),
            self.observer.disturbance,
            lay.view("lgeo"),
            lay.view("yd"),
            lay.view("obst"),
            np.empty(workspace_size(ocp.n_steps)),
        )
        residual_into(0, np.asarray(x, dtype=float), lay.view("U"), hz, F)
        return float(np.linalg.norm(F))

    def update(
        self,
        t: float,
        x: np.ndarray,
        leaders: np.ndarray,
        dt: float,
        leader_rates: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
        obstacle_rates: np.ndarray | None = None,
    ) -> tuple[np.ndarray, SolveStats]:
        """The input to apply now and what it took. ``dt`` is the control
        period since the last update (for the continuation step and the
        disturbance observer)."""
        t0 = time.perf_counter()
        ocp = self._ocp
        if leaders.ndim != 3 or leaders.shape[0] != ocp.n_leaders or leaders.shape[2] != NX:
            raise ValueError(f"leaders must have shape ({ocp.n_leaders}, nodes, {NX}), got {leaders.shape}")
        if obstacles is None:
            obstacles = _NO_OBSTACLES
        if obstacles.shape[0] != self._layout.n_obstacles:
            self._regrow(obstacles.shape[0])
        lay = self._layout
        fn, k, res, evals, nit, started, _finite = _step(
            self._method_id,
            t,
            dt,
            x,
            leaders,
            leaders if leader_rates is None else leader_rates,
            leader_rates is not None,
            obstacles,
            obstacles if obstacle_rates is None else obstacle_rates,
            obstacle_rates is not None,
            ocp.dtau,
            self._prob,
            lay.arena,
            lay.lay,
            self.observer.state,
        )
        u = lay.uout.copy()
        return u, SolveStats(fn, k, res, time.perf_counter() - t0, evals, nit, started)

    def _regrow(self, n_obstacles: int) -> None:
        old = self._layout
        self._layout = self._new_layout(n_obstacles)
        for name in ("U", "dU", "uout", "flags"):
            self._layout.view(name)[:] = old.view(name)
