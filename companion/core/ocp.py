"""The optimal control problem of Section IV-A and its residual F(U).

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

from companion.core.dynamics import FRAME, fc_frame, frame_into, trim_into, vjp_frame
from companion.core.formation import GEO, L_L, N_LEADERS, error_into, leader_geometry_into, output_frame
from companion.core.jit import njit, njit_inline
from companion.core.params import HeliParams
from companion.core.state import NU, NX

# Layout of the packed problem array ``cfg``.
C_Q = 0  # Q, 4x4 row-major
C_R = 16  # R, 4x4
C_P = 32  # P, 4x4
C_UMIN = 48  # input lower bounds (4)
C_UMAX = 52  # input upper bounds (4)
C_RV = 56  # dummy-input weight r_v
C_WC = 57  # collision weight w_c
C_RS = 58  # collision radius r_s [m]
C_W = 59  # state regularization weights, diagonal over x (12)
C_WN = 71  # terminal multiple of the state regularization
C_YAWREL = 72  # 1: the yaw output is relative to the leader's
C_SIZE = 73

# Scratch needed by one residual evaluation beyond the (N+1) x 12 states.
_SCRATCH = 12 + 12 + 4 + 4 + 4 + 4 + 24 + 12


def workspace_size(n_steps: int) -> int:
    """Length of the float scratch array ``residual_into`` needs: states and
    attitude trigonometry of every node, then a few small vectors."""
    return (n_steps + 1) * (NX + FRAME) + _SCRATCH


@njit_inline
def _regularization(xn, ref, geo1, geo2, two, cfg, scale, lam):
    """Adds scale * W (x - r) to lam and returns scale * 1/2 |x - r|_W^2.

    r holds the leaders' mean velocity at the node, the trim roll and pitch,
    and zero body rates: damping of the internal dynamics that the four
    formation outputs leave free (docs/tuning.md)."""
    cost = 0.0
    for k in range(3):
        w = cfg[C_W + 3 + k]
        if w != 0.0:
            vref = 0.5 * (geo1[5 + k] + geo2[5 + k]) if two else geo1[5 + k]
            d = xn[3 + k] - vref
            lam[3 + k] += scale * w * d
            cost += 0.5 * scale * w * d * d
    for k in range(2):
        w = cfg[C_W + 6 + k]
        if w != 0.0:
            d = xn[6 + k] - ref[4 + k]
            lam[6 + k] += scale * w * d
            cost += 0.5 * scale * w * d * d
    for k in range(3):
        w = cfg[C_W + 9 + k]
        if w != 0.0:
            d = xn[9 + k]
            lam[9 + k] += scale * w * d
            cost += 0.5 * scale * w * d * d
    return cost


@njit
def residual_into(si, x0, U, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, F):
    """F(U) of Eq. (27) into ``F``; returns the augmented cost J.

    ``si`` selects the time shift (0: t, 1: t + h) of the horizon step
    ``dts[si]``, of the leader geometry ``lgeo`` (2, n_leaders, N+1, 5), of
    the desired outputs ``yd`` (2, N+1, 4) and of the neighbours' positions
    ``obst`` (2, n, N+1, 3). ``ref`` = [u_trim (4), roll_trim, pitch_trim].
    """
    nb = 12 if sat else 4
    dtau = dts[si]
    nx1 = (n_steps + 1) * 12
    X = ws[0:nx1].reshape((n_steps + 1, 12))
    nfr = (n_steps + 1) * FRAME
    FR = ws[nx1 : nx1 + nfr].reshape((n_steps + 1, FRAME))
    o = nx1 + nfr
    lam = ws[o : o + 12]
    gx = ws[o + 12 : o + 24]
    gu = ws[o + 24 : o + 28]
    y = ws[o + 28 : o + 32]
    e = ws[o + 32 : o + 36]
    qe = ws[o + 36 : o + 40]
    jac = ws[o + 40 : o + 64].reshape((4, 6))
    xd = ws[o + 64 : o + 76]
    j2 = 1 if scheme == L_L else 0
    yaw_rel = cfg[C_YAWREL] != 0.0
    n_obst = obst.shape[1]
    wc = cfg[C_WC]
    rs2 = cfg[C_RS] * cfg[C_RS]

    # Eq. (18): explicit Euler rollout over the horizon.
    for k in range(12):
        X[0, k] = x0[k]
    for i in range(n_steps):
        frame_into(X[i], FR[i])
        fc_frame(X[i], FR[i], U[i * nb : i * nb + 4], hp, dist, xd)
        for k in range(12):
            X[i + 1, k] = X[i, k] + dtau * xd[k]
    frame_into(X[n_steps], FR[n_steps])

    # Eq. (22): terminal costate.
    cost = 0.0
    output_frame(scheme, yaw_rel, X[n_steps], FR[n_steps], hp, lgeo[si, 0, n_steps], lgeo[si, j2, n_steps], y, jac)
    error_into(scheme, y, yd[si, n_steps], e)
    for r in range(4):
        acc = 0.0
        for c in range(4):
            acc += cfg[C_P + 4 * r + c] * e[c]
        qe[r] = acc
        cost += 0.5 * e[r] * acc
    for k in range(12):
        lam[k] = 0.0
    for c in range(3):
        acc_p = 0.0
        acc_a = 0.0
        for r in range(4):
            acc_p += jac[r, c] * qe[r]
            acc_a += jac[r, 3 + c] * qe[r]
        lam[c] = acc_p
        lam[6 + c] = acc_a
    cost += _regularization(X[n_steps], ref, lgeo[si, 0, n_steps], lgeo[si, j2, n_steps], j2 == 1, cfg, cfg[C_WN], lam)
    node = n_steps
    for i in range(n_steps - 1, -1, -1):
        # Collision potential at the node the costate is at (i + 1).
        if wc > 0.0:
            for j in range(n_obst):
                dx = X[node, 0] - obst[si, j, node, 0]
                dy = X[node, 1] - obst[si, j, node, 1]
                dz = X[node, 2] - obst[si, j, node, 2]
                s = 1.0 - (dx * dx + dy * dy + dz * dz) / rs2
                if s > 0.0:
                    cost += dtau * 0.5 * wc * s * s
                    gfac = -2.0 * dtau * wc * s / rs2
                    lam[0] += gfac * dx
                    lam[1] += gfac * dy
                    lam[2] += gfac * dz
        # Eq. (25) with u about the trim, plus the bound terms.
        b = i * nb
        vjp_frame(X[i], FR[i], U[b : b + 4], hp, lam, gx, gu)
        for r in range(4):
            acc = 0.0
            for c in range(4):
                acc += cfg[C_R + 4 * r + c] * (U[b + c] - ref[c])
            F[b + r] = acc + gu[r]
            cost += dtau * 0.5 * (U[b + r] - ref[r]) * acc
        if sat:
            rv = cfg[C_RV]
            for j in range(4):
                lo, hi = cfg[C_UMIN + j], cfg[C_UMAX + j]
                half = 0.5 * (hi - lo)
                z = (U[b + j] - 0.5 * (hi + lo)) / half
                v = U[b + 4 + j]
                mu = U[b + 8 + j]
                con = z * z + v * v - 1.0
                F[b + j] += 2.0 * mu * z / half
                F[b + 4 + j] = 2.0 * mu * v - rv
                F[b + 8 + j] = con
                cost += dtau * (mu * con - rv * v)
        if i == 0:
            break
        # Eq. (23), corrected: lambda_i from lambda_{i+1}.
        output_frame(scheme, yaw_rel, X[i], FR[i], hp, lgeo[si, 0, i], lgeo[si, j2, i], y, jac)
        error_into(scheme, y, yd[si, i], e)
        for r in range(4):
            acc = 0.0
            for c in range(4):
                acc += cfg[C_Q + 4 * r + c] * e[c]
            qe[r] = acc
            cost += dtau * 0.5 * e[r] * acc
        for k in range(12):
            lam[k] += dtau * gx[k]
        for c in range(3):
            acc_p = 0.0
            acc_a = 0.0
            for r in range(4):
                acc_p += jac[r, c] * qe[r]
                acc_a += jac[r, 3 + c] * qe[r]
            lam[c] += dtau * acc_p
            lam[6 + c] += dtau * acc_a
        cost += _regularization(X[i], ref, lgeo[si, 0, i], lgeo[si, j2, i], j2 == 1, cfg, dtau, lam)
        node = i
    return cost


@njit
def reference_into(hp, yaw, dist, ref):
    """ref = [u_trim (4), roll_trim, pitch_trim] at heading ``yaw``."""
    phi, theta = trim_into(hp, yaw, dist, ref)
    ref[4] = phi
    ref[5] = theta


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
        c.flags.writeable = False
        return c

    def initial_guess(self, uref: np.ndarray) -> np.ndarray:
        """U with every step at ``uref`` and consistent dummies/multipliers:
        v from the bound equality, mu from dH/dv = 0."""
        block = np.zeros(self.block)
        block[:NU] = uref
        if self.saturate:
            lo, hi = self.model.limits.lower, self.model.limits.upper
            z = (np.clip(uref, lo, hi) - 0.5 * (hi + lo)) / (0.5 * (hi - lo))
            v = np.sqrt(np.maximum(1.0 - z * z, 1e-6))
            block[NU : 2 * NU] = v
            block[2 * NU :] = self.dummy_weight / (2.0 * v)
        return np.tile(block, self.n_steps)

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
        ref = reference(self.model, float(np.asarray(x0)[8]), dist)
        if uref is not None:
            ref[:NU] = uref
        F = np.empty(self.size)
        ws = np.empty(workspace_size(self.n_steps))
        cost = residual_into(
            0,
            np.asarray(x0, dtype=float),
            np.asarray(U, dtype=float),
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
            ws,
            F,
        )
        return F, float(cost)
