"""The formation NMPC: C/GMRES (Section IV-B) and the Newton baseline.

Both controllers solve the same ``OCP`` behind the same small API::

    u, stats = controller.update(t, x, leaders, dt)

``leaders`` are the leaders' predicted states on the horizon grid
t + k dtau (k = 0, 1, ...), shape (n_leaders, n_nodes, 12), e.g. from
``prediction.constant_velocity_forecast``; optional ``leader_rates`` of the
same shape are their time derivatives (by default the differences between
nodes). ``obstacles`` (n, n_nodes, 3) are other helicopters' predicted
positions for the optional collision potential.

C/GMRES (Ohtsuka 2004, as in Eqs. 28-29): with F0 = F(t, x, U),
x1 = x + h f_c(x, u0), F1 = F(t+h, x1, U) and F2 = F(t+h, x1, U + h dU),
GMRES solves (F(t+h, x1, U + h v) - F1)/h = -zeta F0 - (F1 - F0)/h for v
from the warm start dU in a fixed ``k_max`` iterations, then
U <- U + dt v. That is 3 + k_max evaluations of F per update whatever the
state: the paper's constant cost per step. GMRES is right-preconditioned
by the block-diagonal of the inputs' own Hessian (``precond_setup``).

The start is well posed as Eq. (28) assumes: after every (re)start the
horizon grows as T(t) = T_f (1 - exp(-a (t - t0))), so the first problem is
a zero-length horizon that Newton solves exactly; C/GMRES then follows the
solution as the horizon grows (Ohtsuka's schedule).

Newton baseline (the paper's "iterative" method, Section VI): at every step
solve F(U) = 0 to a tolerance with inexact Newton-GMRES (forward-difference
Jacobian-vector products, the same preconditioner, backtracking on |F|),
warm-started from the last U.

Everything one update does is one compiled call (``step_kernel``): the
disturbance observer, the horizon inputs, the trim, the solver and the
output. Its scratch lives in one array (``_Layout``), so the Python side of
an update is a handful of attribute reads.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from companion.core.dynamics import fc_into
from companion.core.estimator import observer_step
from companion.core.formation import GEO, geometry_rate_into
from companion.core.gmres import gmres_arnoldi, gmres_begin, gmres_finish
from companion.core.jit import njit, njit_inline
from companion.core.ocp import C_R, C_RV, C_SIZE, C_UMAX, C_UMIN, OCP, reference_into, residual_into, workspace_size
from companion.core.params import HP_G, HP_M, HP_SIZE
from companion.core.state import NU, NX
from companion.core.target import T_SIZE, FormationTarget, desired_into

METHOD_CGMRES = 0
METHOD_NEWTON = 1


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


# --------------------------------------------------------------- layout

# Integer layout entries (``lay``).
L_N, L_SCHEME, L_SAT, L_KMAX, L_PRE, L_NB, L_SIZE, L_KDIM, L_NEWTON_IT, L_OFFSET_FREE, L_SHIFT = range(11)
(
    L_U,
    L_DU,
    L_WS,
    L_VECS,
    L_V,
    L_H,
    L_SMALL,
    L_PREC,
    L_LGEO,
    L_YD,
    L_OBST,
    L_XV,
    L_DTS,
    L_REF,
    L_DIST,
    L_XPREV,
    L_UOUT,
    L_OBSW,
    L_FLAGS,
    L_END,
) = range(11, 31)
LAY_SIZE = 31

# Float problem entries after hp, cfg and the target (``prob``).
P_HP = 0
P_CFG = P_HP + HP_SIZE
P_TP = P_CFG + C_SIZE
P_S = P_TP + T_SIZE
S_H, S_ZETA, S_TOL, S_OBS_TC, S_LIM_F, S_LIM_T, S_GROWTH, S_DTAU, S_WARM, S_OBS_TC_T = range(10)
PROB_SIZE = P_S + 10

# Flags in the arena: started, t_start, have x_prev.
F_STARTED, F_TSTART, F_HAVE_PREV = range(3)


class _Layout:
    """One float arena for all of a controller's scratch, and its map."""

    def __init__(self, ocp: OCP, settings: SolverSettings, n_obstacles: int) -> None:
        n, n1 = ocp.size, ocp.n_steps + 1
        kdim = max(settings.k_max, min(settings.newton_inner, n))
        sizes = [
            ("U", n),
            ("dU", n),
            ("ws", workspace_size(ocp.n_steps)),
            ("vecs", 6 * n),
            ("V", (kdim + 1) * n),
            ("H", (kdim + 1) * kdim),
            ("small", 4 * (kdim + 1)),
            ("prec", ocp.n_steps * NU * 9),
            ("lgeo", 2 * max(ocp.n_leaders, 1) * n1 * GEO),
            ("yd", 2 * n1 * 4),
            ("obst", 2 * n_obstacles * n1 * 3),
            ("xv", 2 * NX),
            ("dts", 2),
            ("ref", 6),
            ("dist", 6),
            ("xprev", NX),
            ("uout", NU),
            ("obsw", 4 * 16),
            ("flags", 3),
        ]
        self.lay = np.zeros(LAY_SIZE, dtype=np.int64)
        self.lay[:L_U] = [
            ocp.n_steps,
            ocp.scheme,
            int(ocp.saturate),
            settings.k_max,
            int(settings.precondition),
            ocp.block,
            n,
            kdim,
            settings.newton_max_iter,
            int(settings.offset_free),
            int(settings.shift),
        ]
        offset = 0
        self.slices: dict[str, slice] = {}
        for k, (name, size) in enumerate(sizes):
            self.lay[L_U + k] = offset
            self.slices[name] = slice(offset, offset + size)
            offset += size
        self.lay[L_END] = offset
        self.arena = np.zeros(offset)
        self.n_obstacles = n_obstacles
        self.uout = self.view("uout")

    def view(self, name: str) -> np.ndarray:
        return self.arena[self.slices[name]]


# ---------------------------------------------------------------- kernels


@njit_inline
def _forecast_at(grid, rates, have_rates, dgrid, tau, out, dout):
    """A forecast on the grid t + k dgrid read at offset tau (``out``) with its
    rate (``dout``): the node at or below tau moved along its rate (given, or
    the difference to the next node), so a constant-velocity forecast is
    reproduced exactly."""
    ng = grid.shape[0]
    k = int(tau / dgrid) if dgrid > 0.0 else 0
    k = min(max(k, 0), ng - 1)
    ds = tau - k * dgrid
    for c in range(out.shape[0]):
        if have_rates:
            rate = rates[k, c]
        elif ng > 1:
            k0 = k if k < ng - 1 else ng - 2
            rate = (grid[k0 + 1, c] - grid[k0, c]) / dgrid
        else:
            rate = 0.0
        out[c] = grid[k, c] + ds * rate
        dout[c] = rate


@njit
def _prepare(
    t,
    h,
    dts,
    leaders,
    leader_rates,
    have_rates,
    obst,
    obst_rates,
    have_obst_rates,
    tp,
    dgrid,
    hp,
    lgeo,
    yd,
    obst_out,
    tmp,
):
    """Horizon inputs at the nodes t + i dts[0] and (t + h) + i dts[1]:
    leader geometry, desired outputs and neighbour positions. The shifted
    set is the first moved along its rate over the (tiny) shift."""
    n1 = lgeo.shape[2]
    st, rt, fr, dg = tmp[0, :NX], tmp[1, :NX], tmp[2, :15], tmp[3, :GEO]
    for i in range(n1):
        tau0 = i * dts[0]
        delta = h + i * dts[1] - tau0
        for j in range(leaders.shape[0]):
            _forecast_at(leaders[j], leader_rates[j], have_rates, dgrid, tau0, st, rt)
            geometry_rate_into(st, rt, hp, fr, lgeo[0, j, i], dg)
            for c in range(GEO):
                lgeo[1, j, i, c] = lgeo[0, j, i, c] + delta * dg[c]
        desired_into(tp, t + tau0, yd[0, i])
        desired_into(tp, t + tau0 + delta, yd[1, i])
        for j in range(obst.shape[0]):
            _forecast_at(obst[j], obst_rates[j], have_obst_rates, dgrid, tau0, st[:3], rt[:3])
            for c in range(3):
                obst_out[0, j, i, c] = st[c]
                obst_out[1, j, i, c] = st[c] + delta * rt[c]


@njit
def _norm(a):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * a[i]
    return math.sqrt(s)


@njit
def precond_setup(U, n_steps, sat, cfg, pre):
    """Block-Jacobi preconditioner: per step and input, the inverse of the
    Hessian of that step's own terms (R, and with bounds the dummy-input
    constraint), ignoring the coupling through the dynamics. It collapses
    the spread that the input units and the bound terms put into dF/dU,
    leaving a cluster near 1 and a few outliers from the tracking terms
    (docs/tuning.md)."""
    nb = 12 if sat else 4
    for i in range(n_steps):
        for j in range(4):
            rjj = cfg[C_R + 5 * j]
            o = i * 4 + j
            if not sat:
                pre[o, 0] = 1.0 / rjj
                continue
            lo, hi = cfg[C_UMIN + j], cfg[C_UMAX + j]
            half = 0.5 * (hi - lo)
            z = (U[i * nb + j] - 0.5 * (hi + lo)) / half
            v = U[i * nb + 4 + j]
            mu = U[i * nb + 8 + j]
            a = rjj + 2.0 * mu / (half * half)
            b = 2.0 * z / half
            c = 2.0 * mu
            d = 2.0 * v
            # K = [[a, 0, b], [0, c, d], [b, d, 0]] is symmetric; K^-1 = cof / det.
            det = -(a * d * d + b * b * c)
            if abs(det) > 1e-12 * (abs(a) * d * d + b * b * abs(c)) and abs(det) > 1e-300:
                inv = 1.0 / det
                pre[o, 0] = -d * d * inv
                pre[o, 1] = b * d * inv
                pre[o, 2] = -b * c * inv
                pre[o, 3] = b * d * inv
                pre[o, 4] = -b * b * inv
                pre[o, 5] = -a * d * inv
                pre[o, 6] = -b * c * inv
                pre[o, 7] = -a * d * inv
                pre[o, 8] = a * c * inv
            else:
                for k in range(9):
                    pre[o, k] = 0.0
                pre[o, 0] = 1.0 / rjj
                pre[o, 4] = 1.0
                pre[o, 8] = 1.0


@njit
def precond_apply(pre, n_steps, sat, v, out):
    """out = M v with the block-Jacobi preconditioner of ``precond_setup``."""
    if not sat:
        for i in range(n_steps):
            for j in range(4):
                out[i * 4 + j] = pre[i * 4 + j, 0] * v[i * 4 + j]
        return
    for i in range(n_steps):
        for j in range(4):
            o = i * 4 + j
            iu, iv, im = i * 12 + j, i * 12 + 4 + j, i * 12 + 8 + j
            a, b, c = v[iu], v[iv], v[im]
            out[iu] = pre[o, 0] * a + pre[o, 1] * b + pre[o, 2] * c
            out[iv] = pre[o, 3] * a + pre[o, 4] * b + pre[o, 5] * c
            out[im] = pre[o, 6] * a + pre[o, 7] * b + pre[o, 8] * c


@njit
def _precondition(pre, n_steps, sat, enabled, v, out):
    if enabled:
        precond_apply(pre, n_steps, sat, v, out)
    else:
        for i in range(v.shape[0]):
            out[i] = v[i]


@njit
def cgmres_core(
    x0,
    U,
    dU,
    dt,
    h,
    zeta,
    k_max,
    precondition,
    n_steps,
    scheme,
    sat,
    hp,
    cfg,
    dts,
    ref,
    dist,
    lgeo,
    yd,
    obst,
    ws,
    vecs,
    V,
    H,
    small,
    xv,
    pre,
):
    """One C/GMRES update of U and dU in place; returns (|F0|, residual, k)."""
    n = U.shape[0]
    F0, F1, F2, Ut, r, mv = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4], vecs[5]
    cs, sn, g, y = small[0], small[1], small[2], small[3]
    x1, xd = xv[0], xv[1]
    residual_into(0, x0, U, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, F0)
    # dx/dt from the model at the current input: the continuation's x(t+h).
    fc_into(x0, U[0:NU], hp, dist, xd)
    for k in range(NX):
        x1[k] = x0[k] + h * xd[k]
    residual_into(1, x1, U, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, F1)
    for i in range(n):
        Ut[i] = U[i] + h * dU[i]
    residual_into(1, x1, Ut, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, F2)
    # Eq. (29) by forward differences; r = b - A dU with the warm start dU.
    inv_h = 1.0 / h
    for i in range(n):
        r[i] = (inv_h - zeta) * F0[i] - F2[i] * inv_h
    if precondition:
        precond_setup(U, n_steps, sat, cfg, pre)
    beta = gmres_begin(r, V, g)
    res = beta
    k = 0
    while k < k_max and beta > 0.0:
        _precondition(pre, n_steps, sat, precondition, V[k], mv)
        for i in range(n):
            Ut[i] = U[i] + h * mv[i]
        w = V[k + 1]
        residual_into(1, x1, Ut, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, w)
        for i in range(n):
            w[i] = (w[i] - F1[i]) * inv_h
        res = gmres_arnoldi(k, V, H, cs, sn, g)
        k += 1
    for i in range(n):
        Ut[i] = 0.0
    gmres_finish(k, V, H, g, y, Ut)
    _precondition(pre, n_steps, sat, precondition, Ut, mv)
    for i in range(n):
        dU[i] += mv[i]
        U[i] += dt * dU[i]
    return _norm(F0), res, k


@njit
def newton_core(
    x0,
    U,
    tol,
    max_iter,
    k_inner,
    precondition,
    n_steps,
    scheme,
    sat,
    hp,
    cfg,
    dts,
    ref,
    dist,
    lgeo,
    yd,
    obst,
    ws,
    vecs,
    V,
    H,
    small,
    pre,
):
    """Solve F(U) = 0 in place; returns (|F|, Newton iterations, F evaluations,
    GMRES iterations in all). Same preconditioner as C/GMRES."""
    n = U.shape[0]
    F, Ft, Ut, d, r, mv = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4], vecs[5]
    cs, sn, g, y = small[0], small[1], small[2], small[3]
    residual_into(0, x0, U, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, F)
    fn = _norm(F)
    evals = 1
    gm_total = 0
    it = 0
    while it < max_iter and fn > tol:
        # Inexact Newton with an Eisenstat-Walker style forcing term.
        eta = min(0.1, math.sqrt(fn))
        hfd = 1e-7 * (1.0 + _norm(U))
        if precondition:
            precond_setup(U, n_steps, sat, cfg, pre)
        for i in range(n):
            r[i] = -F[i]
        beta = gmres_begin(r, V, g)
        k = 0
        while k < k_inner and beta > 0.0:
            _precondition(pre, n_steps, sat, precondition, V[k], mv)
            scale = hfd / max(_norm(mv), 1e-300)
            for i in range(n):
                Ut[i] = U[i] + scale * mv[i]
            w = V[k + 1]
            residual_into(0, x0, Ut, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, w)
            evals += 1
            for i in range(n):
                w[i] = (w[i] - F[i]) / scale
            res = gmres_arnoldi(k, V, H, cs, sn, g)
            k += 1
            if res <= eta * beta:
                break
        for i in range(n):
            Ut[i] = 0.0
        gmres_finish(k, V, H, g, y, Ut)
        _precondition(pre, n_steps, sat, precondition, Ut, d)
        gm_total += k
        # Backtracking on |F| (Armijo on the merit function 1/2 |F|^2).
        step = 1.0
        accepted = False
        fnt = fn
        for _ in range(12):
            for i in range(n):
                Ut[i] = U[i] + step * d[i]
            residual_into(0, x0, Ut, n_steps, scheme, sat, hp, cfg, dts, ref, dist, lgeo, yd, obst, ws, Ft)
            evals += 1
            fnt = _norm(Ft)
            if fnt <= (1.0 - 1e-4 * step) * fn:
                accepted = True
                break
            step *= 0.5
        it += 1
        if not accepted:
            break
        for i in range(n):
            U[i] = Ut[i]
            F[i] = Ft[i]
        fn = fnt
    return fn, it, evals, gm_total


@njit
def shift_core(U, nb, steps):
    """The paper's shift by a (possibly fractional) number of steps: u_i <-
    u(tau_i + steps dtau), holding the last step (Section IV-B)."""
    n_steps = U.shape[0] // nb
    last = n_steps - 1
    for i in range(n_steps):
        s = i + steps
        i0 = math.floor(s)
        if i0 >= last:
            for k in range(nb):
                U[i * nb + k] = U[last * nb + k]
            continue
        w = s - i0
        for k in range(nb):
            U[i * nb + k] = (1.0 - w) * U[i0 * nb + k] + w * U[(i0 + 1) * nb + k]


@njit
def _initial_guess(U, n_steps, sat, cfg, ref):
    """Every step at the trim; dummies from the bound equality and
    multipliers from dH/dv = 0."""
    nb = 12 if sat else 4
    for i in range(n_steps):
        for j in range(4):
            U[i * nb + j] = ref[j]
            if sat:
                lo, hi = cfg[C_UMIN + j], cfg[C_UMAX + j]
                z = (min(max(ref[j], lo), hi) - 0.5 * (hi + lo)) / (0.5 * (hi - lo))
                v = math.sqrt(max(1.0 - z * z, 1e-6))
                U[i * nb + 4 + j] = v
                U[i * nb + 8 + j] = cfg[C_RV] / (2.0 * v)


@njit
def step_kernel(
    method, t, dt, x, leaders, leader_rates, have_rates, obst, obst_rates, have_obst_rates, dgrid, prob, arena, lay
):
    """One controller update. Returns (f_norm, gmres iterations, gmres
    residual, F evaluations, Newton iterations, started, finite state).
    The input to apply is then in the arena's ``uout``."""
    for k in range(NX):
        if not math.isfinite(x[k]):
            return math.nan, 0, math.nan, 0, 0, False, False
    n_steps, scheme, sat = lay[L_N], lay[L_SCHEME], lay[L_SAT] != 0
    precondition = lay[L_PRE] != 0
    n = lay[L_SIZE]
    kdim = lay[L_KDIM]
    n1 = n_steps + 1
    nl = max(leaders.shape[0], 1)
    hp = prob[P_HP : P_HP + HP_SIZE]
    cfg = prob[P_CFG : P_CFG + C_SIZE]
    tp = prob[P_TP : P_TP + T_SIZE]
    s = prob[P_S:]
    U = arena[lay[L_U] : lay[L_U] + n]
    dU = arena[lay[L_DU] : lay[L_DU] + n]
    ws = arena[lay[L_WS] : lay[L_VECS]]
    vecs = arena[lay[L_VECS] : lay[L_V]].reshape((6, n))
    V = arena[lay[L_V] : lay[L_H]].reshape((kdim + 1, n))
    H = arena[lay[L_H] : lay[L_SMALL]].reshape((kdim + 1, kdim))
    small = arena[lay[L_SMALL] : lay[L_PREC]].reshape((4, kdim + 1))
    pre = arena[lay[L_PREC] : lay[L_LGEO]].reshape((n_steps * 4, 9))
    lgeo = arena[lay[L_LGEO] : lay[L_YD]].reshape((2, nl, n1, GEO))
    yd = arena[lay[L_YD] : lay[L_OBST]].reshape((2, n1, 4))
    obst_out = arena[lay[L_OBST] : lay[L_XV]].reshape((2, obst.shape[0], n1, 3))
    xv = arena[lay[L_XV] : lay[L_DTS]].reshape((2, NX))
    dts = arena[lay[L_DTS] : lay[L_REF]]
    ref = arena[lay[L_REF] : lay[L_DIST]]
    dist = arena[lay[L_DIST] : lay[L_XPREV]]
    xprev = arena[lay[L_XPREV] : lay[L_UOUT]]
    uout = arena[lay[L_UOUT] : lay[L_OBSW]]
    obsw = arena[lay[L_OBSW] : lay[L_FLAGS]].reshape((4, 16))
    flags = arena[lay[L_FLAGS] : lay[L_END]]

    started = flags[F_STARTED] == 0.0
    if started:
        flags[F_TSTART] = t
    # Offset-free: the force/torque the model missed over the last period.
    if lay[L_OFFSET_FREE] != 0 and flags[F_HAVE_PREV] != 0.0 and dt > 0.0:
        gain_f = min(1.0, dt / s[S_OBS_TC])
        gain_t = min(1.0, dt / s[S_OBS_TC_T]) if s[S_OBS_TC_T] > 0.0 else 0.0
        observer_step(xprev, x, uout, dt, gain_f, gain_t, s[S_LIM_F], s[S_LIM_T], hp, dist, obsw[:2, :NX])
    for k in range(NX):
        xprev[k] = x[k]
    flags[F_HAVE_PREV] = 1.0
    # Horizon schedule, then the horizon's inputs at t and t + h.
    h = s[S_H]
    for si in range(2):
        if s[S_GROWTH] > 0.0:
            age = max(t + si * h - flags[F_TSTART], 0.0)
            dts[si] = -s[S_DTAU] * math.expm1(-s[S_GROWTH] * age)
        else:
            dts[si] = s[S_DTAU]
    _prepare(
        t,
        h,
        dts,
        leaders,
        leader_rates,
        have_rates,
        obst,
        obst_rates,
        have_obst_rates,
        tp,
        dgrid,
        hp,
        lgeo,
        yd,
        obst_out,
        obsw,
    )
    reference_into(hp, x[8], dist, ref)

    gm_k, gm_res, evals, newton_it = 0, 0.0, 0, 0
    if started or method == METHOD_NEWTON:
        if started:
            _initial_guess(U, n_steps, sat, cfg, ref)
            for i in range(n):
                dU[i] = 0.0
        elif lay[L_SHIFT] != 0:
            shift_core(U, lay[L_NB], dt / max(dts[0], 1e-9))
        fn, newton_it, evals, gm_k = newton_core(
            x,
            U,
            s[S_TOL],
            lay[L_NEWTON_IT],
            kdim,
            precondition,
            n_steps,
            scheme,
            sat,
            hp,
            cfg,
            dts,
            ref,
            dist,
            lgeo,
            yd,
            obst_out,
            ws,
            vecs,
            V,
            H,
            small,
            pre,
        )
        gm_res = fn
        flags[F_STARTED] = 1.0
    else:
        for i in range(n):
            dU[i] *= s[S_WARM]
        fn, gm_res, gm_k = cgmres_core(
            x,
            U,
            dU,
            dt,
            h,
            s[S_ZETA],
            lay[L_KMAX],
            precondition,
            n_steps,
            scheme,
            sat,
            hp,
            cfg,
            dts,
            ref,
            dist,
            lgeo,
            yd,
            obst_out,
            ws,
            vecs,
            V,
            H,
            small,
            xv,
            pre,
        )
        evals = 3 + gm_k
        if lay[L_SHIFT] != 0:
            steps = dt / max(dts[0], 1e-9)
            shift_core(U, lay[L_NB], steps)
            shift_core(dU, lay[L_NB], steps)
    for j in range(NU):
        uout[j] = min(max(U[j], cfg[C_UMIN + j]), cfg[C_UMAX + j])
    return fn, gm_k, gm_res, evals, newton_it, started, True


# ------------------------------------------------------------ controllers


class _Controller:
    """Shared plumbing of both controllers (they differ in one kernel flag)."""

    method = METHOD_CGMRES

    def __init__(self, ocp: OCP, target: FormationTarget, settings: SolverSettings | None = None) -> None:
        self.settings = settings or SolverSettings()
        self._ocp = ocp
        self._prob = np.zeros(PROB_SIZE)
        self._layout = _Layout(ocp, self.settings, 0)
        self._pack()
        self.set_target(target)
        self.reset()

    @property
    def ocp(self) -> OCP:
        return self._ocp

    def _pack(self) -> None:
        ocp, s, prob = self._ocp, self.settings, self._prob
        prob[P_HP : P_HP + HP_SIZE] = ocp.model.packed
        prob[P_CFG : P_CFG + C_SIZE] = ocp.cfg
        hp = ocp.model.packed
        sv = prob[P_S:]
        sv[S_H] = s.fd_step
        sv[S_ZETA] = s.zeta
        sv[S_TOL] = s.newton_tol
        sv[S_OBS_TC] = s.observer_time_constant_s
        sv[S_OBS_TC_T] = s.observer_torque_time_constant_s
        # Bounds keep a glitch from teaching the model absurd physics.
        sv[S_LIM_F] = 0.5 * hp[HP_M] * hp[HP_G]
        sv[S_LIM_T] = 0.5 * float(np.max(np.abs(ocp.model.limits.upper[:2])))
        sv[S_GROWTH] = s.horizon_growth_rate
        sv[S_DTAU] = ocp.dtau
        sv[S_WARM] = s.warm_start

    def set_problem(self, ocp: OCP, target: FormationTarget) -> None:
        """Swap in a new problem (a new role or new weights). A problem of
        the same size keeps U, dU and the disturbance estimate as the warm
        start; otherwise the next update restarts."""
        old = self._layout
        U, dU, dist = old.view("U").copy(), old.view("dU").copy(), old.view("dist").copy()
        flags, xprev, uout = old.view("flags").copy(), old.view("xprev").copy(), old.view("uout").copy()
        same = ocp.size == self._ocp.size and ocp.n_steps == self._ocp.n_steps
        self._ocp = ocp
        self._layout = _Layout(ocp, self.settings, old.n_obstacles)
        self._pack()
        self.set_target(target)
        lay = self._layout
        lay.view("dist")[:] = dist
        lay.view("xprev")[:] = xprev
        lay.view("uout")[:] = uout
        lay.view("flags")[:] = flags
        if same:
            lay.view("U")[:] = U
            lay.view("dU")[:] = dU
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
        return self._layout.view("dist").copy()

    @property
    def horizon_dt(self) -> float:
        """The horizon step of the last update, T(t)/N."""
        return float(self._layout.view("dts")[0])

    @property
    def predicted_states(self) -> np.ndarray:
        """The (N+1, 12) state rollout of the last residual evaluation."""
        n1 = self._ocp.n_steps + 1
        return self._layout.view("ws")[: n1 * NX].reshape(n1, NX).copy()

    def residual_norm(self, x: np.ndarray) -> float:
        """|F(t, x, U)| of the current solution with the horizon inputs of
        the last update (one extra evaluation, for benchmarks and tests)."""
        ocp, lay = self._ocp, self._layout
        n1 = ocp.n_steps + 1
        F = np.empty(ocp.size)
        lgeo = lay.view("lgeo").reshape(2, -1, n1, GEO)
        yd = lay.view("yd").reshape(2, n1, 4)
        obst = lay.view("obst").reshape(2, lay.n_obstacles, n1, 3)
        residual_into(
            0,
            np.asarray(x, dtype=float),
            lay.view("U"),
            ocp.n_steps,
            ocp.scheme,
            ocp.saturate,
            ocp.model.packed,
            ocp.cfg,
            lay.view("dts"),
            lay.view("ref"),
            lay.view("dist"),
            lgeo,
            yd,
            obst,
            np.empty(workspace_size(ocp.n_steps)),
            F,
        )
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
        fn, k, res, evals, nit, started, _finite = step_kernel(
            self.method,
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
        )
        u = lay.uout.copy()
        return u, SolveStats(fn, k, res, time.perf_counter() - t0, evals, nit, started)

    def _regrow(self, n_obstacles: int) -> None:
        old = self._layout
        self._layout = _Layout(self._ocp, self.settings, n_obstacles)
        for name in ("U", "dU", "dist", "xprev", "uout", "flags"):
            self._layout.view(name)[:] = old.view(name)


_NO_OBSTACLES = np.zeros((0, 1, 3))


class CGMRESController(_Controller):
    """Saffarian & Fahimi's non-iterative NMPC: one continuation step per update."""

    method = METHOD_CGMRES


class NewtonController(_Controller):
    """The baseline: F(U) = 0 solved to ``newton_tol`` at every step."""

    method = METHOD_NEWTON
