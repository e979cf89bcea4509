"""The optimal control problem of Section IV-A (its residual F(U): ``cgmres.residual``).

Cost (Eq. 19, with the corrections of docs/model.md):

    J = 1/2 e_N^T P e_N
        + sum_{i=0}^{N-1} dtau [ 1/2 e_i^T Q e_i + 1/2 (u_i - u_ref)^T R (u_i - u_ref)
                                 + W_c(p_i) ]          (state terms from i = 1)
      + terminal W_c(p_N) dtau

* the input is penalized about the hover trim ``u_ref`` (not about zero:
  Eq. 19 as printed pulls T_M to zero and leaves an altitude error);
* stage terms carry the horizon step dtau, so the weights keep their meaning
  per second of horizon whatever N and dtau are;
* ``W_c`` is an optional collision potential against other helicopters'
  predicted positions (the paper's "easy to incorporate", made concrete):
  ``1/2 w_c max(0, 1 - d^2/r_s^2)^2`` per neighbour, C^1 at d = r_s;
* input bounds by dummy inputs (Ohtsuka): per input j, a dummy v_j and a
  multiplier mu_j enforce ``((u_j - c_j)/r_j)^2 + v_j^2 - 1 = 0`` with
  c, r the centre and half-width of [u_min, u_max], and a small linear cost
  ``-r_v v_j`` keeps v_j away from the degenerate v_j = 0 branch. The block
  of unknowns per step is then [u (4), v (4), mu (4)].

The dynamics are discretized by explicit Euler on the horizon grid
(Eq. 18), x_{i+1} = x_i + dtau f_c(x_i, u_i). F is the gradient of the
augmented discrete cost divided by dtau; the costates follow the backward
recursion of Eqs. (22)-(23) with the missing lambda_{i+1} term restored:

    lambda_N = (dy/dx)^T P e_N
    lambda_i = lambda_{i+1} + dtau [ (dy/dx)^T Q e_i + dW_c/dx + (df_c/dx)^T lambda_{i+1} ]
    F_i      = R (u_i - u_ref) + (df_c/du)^T lambda_{i+1}  (+ bound terms)   (Eq. 25)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from companion.core.cgmres.residual import (
    C_P,
    C_Q,
    C_R,
    C_RS,
    C_RV,
    C_SIZE,
    C_UMAX,
    C_UMIN,
    C_VSLOT,
    C_W,
    C_WC,
    C_WN,
    C_YAWREL,
    Horizon,
    initial_guess_into,
    reference_into,
    residual_into,
    workspace_size,
)
from companion.core.formation import GEO, N_LEADERS, leader_geometry_into
from companion.core.params import HeliParams
from companion.core.state import I_YAW, NU, NX


def reference(model: HeliParams, yaw: float = 0.0, disturbance: np.ndarray | None = None) -> np.ndarray:
    ref = np.empty(6)
    reference_into(model.packed, yaw, np.zeros(6) if disturbance is None else disturbance, ref)
    return ref


def _matrix(value: object, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape == (4,):
        a = np.diag(a)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"weight {name} must be 4 finite numbers (a diagonal) or a 4x4 matrix")
    if not np.allclose(a, a.T):
        raise ValueError(f"weight {name} must be symmetric")
    if np.linalg.eigvalsh(a)[0] < 0.0:
        raise ValueError(f"weight {name} must be positive semi-definite")
    return a


@dataclass(frozen=True, eq=False)
class OCP:
    """An immutable problem definition; the solvers hold only U, dU/dt and
    their scratch arrays."""

    model: HeliParams
    scheme: int
    n_steps: int
    dtau: float
    q: np.ndarray
    r: np.ndarray
    p: np.ndarray
    saturate: bool = True
    dummy_weight: float = 0.01
    collision_weight: float = 0.0
    collision_radius_m: float = 1.0
    # Diagonal state regularization over x (velocity about the leaders',
    # roll/pitch about trim, body rates about zero); position and yaw
    # entries must be zero, the formation outputs own them.
    state_weights: tuple[float, ...] = (0.0,) * NX
    terminal_state_scale: float = 1.0
    yaw_relative: bool = False  # yaw output relative to the leader's (Eq. 10: absolute)
    slot_velocity: bool = False  # velocity reference: the slot's as the leaders' frame turns (else the leaders')

    def __post_init__(self) -> None:
        if self.scheme not in N_LEADERS:
            raise ValueError(f"unknown scheme id {self.scheme}")
        if int(self.n_steps) < 1:
            raise ValueError(f"horizon_steps must be >= 1 (got {self.n_steps})")
        if not (np.isfinite(self.dtau) and self.dtau > 0.0):
            raise ValueError(f"horizon_dt_s must be > 0 (got {self.dtau})")
        object.__setattr__(self, "n_steps", int(self.n_steps))
        object.__setattr__(self, "q", _matrix(self.q, "Q"))
        object.__setattr__(self, "r", _matrix(self.r, "R"))
        object.__setattr__(self, "p", _matrix(self.p, "P"))
        if np.linalg.eigvalsh(self.r)[0] <= 0.0:
            raise ValueError("weight R must be positive definite (the problem is singular in u otherwise)")
        if self.saturate and not self.dummy_weight > 0.0:
            raise ValueError("dummy_weight must be > 0 with input saturation")
        if self.collision_weight < 0.0 or not self.collision_radius_m > 0.0:
            raise ValueError("collision weight must be >= 0 and radius > 0")
        w = np.asarray(self.state_weights, dtype=float)
        if w.shape != (NX,) or not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError("state_weights must be 12 finite numbers >= 0")
        if np.any(w[[0, 1, 2, 8]] != 0.0):
            raise ValueError("state_weights on position and yaw must be 0: the formation outputs weight them")
        if not self.terminal_state_scale >= 0.0:
            raise ValueError("terminal_state_scale must be >= 0")
        object.__setattr__(self, "state_weights", tuple(float(v) for v in w))

    @property
    def block(self) -> int:
        """Unknowns per horizon step: u, or u plus dummies and multipliers."""
        return 3 * NU if self.saturate else NU

    @property
    def size(self) -> int:
        return self.n_steps * self.block

    @property
    def n_leaders(self) -> int:
        return N_LEADERS[self.scheme]

    @cached_property
    def cfg(self) -> np.ndarray:
        c = np.zeros(C_SIZE)
        c[C_Q : C_Q + 16] = self.q.ravel()
        c[C_R : C_R + 16] = self.r.ravel()
        c[C_P : C_P + 16] = self.p.ravel()
        c[C_UMIN : C_UMIN + 4] = self.model.limits.lower
        c[C_UMAX : C_UMAX + 4] = self.model.limits.upper
        c[C_RV] = self.dummy_weight
        c[C_WC] = self.collision_weight
        c[C_RS] = self.collision_radius_m
        c[C_W : C_W + NX] = self.state_weights
        c[C_WN] = self.terminal_state_scale
        c[C_YAWREL] = 1.0 if self.yaw_relative else 0.0
        c[C_VSLOT] = 1.0 if self.slot_velocity else 0.0
        c.flags.writeable = False
        return c

    def initial_guess(self, uref: np.ndarray) -> np.ndarray:
        """U with every step at ``uref`` and consistent dummies/multipliers
        (the solvers' own start, ``initial_guess_into``)."""
        ref = np.zeros(6)
        ref[:NU] = uref
        U = np.empty(self.size)
        initial_guess_into(U, self.n_steps, self.saturate, self.cfg, ref)
        return U

    def residual(
        self,
        x0: np.ndarray,
        U: np.ndarray,
        leaders: np.ndarray,
        desired: np.ndarray,
        uref: np.ndarray | None = None,
        disturbance: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
    ) -> tuple[np.ndarray, float]:
        """(F(U), J(U)) for tests and tools (allocates; not the fast path).

        ``leaders``: (n_leaders, N+1, 12) predicted leader states at the nodes;
        ``desired``: (N+1, 4) or (4,) desired outputs; ``obstacles``:
        (n, N+1, 3) predicted neighbour positions.
        """
        n1 = self.n_steps + 1
        geo = np.zeros((2, max(self.n_leaders, 1), n1, GEO))
        states = np.asarray(leaders, dtype=float).reshape(-1, n1, NX)
        leader_geometry_into(states, np.zeros_like(states), 0.0, self.model.packed, geo[0])
        yd = np.zeros((2, n1, 4))
        yd[0] = np.broadcast_to(np.asarray(desired, dtype=float), (n1, 4))
        obst = np.zeros((2, 0, n1, 3))
        if obstacles is not None:
            ob = np.asarray(obstacles, dtype=float).reshape(-1, n1, 3)
            obst = np.zeros((2, ob.shape[0], n1, 3))
            obst[0] = ob
        dist = np.zeros(6) if disturbance is None else np.asarray(disturbance, dtype=float)
        ref = reference(self.model, float(np.asarray(x0)[I_YAW]), dist)
        if uref is not None:
            ref[:NU] = uref
        F = np.empty(self.size)
        hz = Horizon(
            self.n_steps,
            self.scheme,
            self.saturate,
            self.model.packed,
            self.cfg,
            np.full(2, self.dtau),
            ref,
            dist,
            geo,
            yd,
            obst,
            np.empty(workspace_size(self.n_steps)),
        )
        cost = residual_into(0, np.asarray(x0, dtype=float), np.asarray(U, dtype=float), hz, F)
        return F, float(cost)
