"""Everything one controller update does, as one compiled call.

The disturbance observer, the horizon schedule and inputs, the trim, the
solver (C/GMRES, or Newton at a (re)start and as the baseline) and the
output: the Python side of an update is a handful of attribute reads.
"""

from __future__ import annotations

import math

from companion.core.cgmres.arena import (
    F_STARTED,
    F_TSTART,
    H_KDIM,
    H_KMAX,
    H_N,
    H_NB,
    H_NEWTON_IT,
    H_PRE,
    H_SAT,
    H_SCHEME,
    H_SHIFT,
    H_SIZE,
    P_CFG,
    P_HP,
    P_S,
    P_TP,
    R_DTS,
    R_DU,
    R_FLAGS,
    R_H,
    R_LGEO,
    R_OBST,
    R_PREC,
    R_REF,
    R_SMALL,
    R_TMP,
    R_U,
    R_UOUT,
    R_V,
    R_VECS,
    R_WS,
    R_XV,
    R_YD,
    S_DTAU,
    S_GROWTH,
    S_H,
    S_TOL,
    S_WARM,
    S_ZETA,
    Krylov,
    view1,
    view2,
    view3,
    view4,
)
from companion.core.cgmres.continuation import cgmres_update
from companion.core.cgmres.horizon import Forecasts, horizon_step, prepare_into, shift_core
from companion.core.cgmres.newton import newton_solve
from companion.core.cgmres.residual import C_SIZE, C_UMAX, C_UMIN, Horizon, initial_guess_into, reference_into
from companion.core.jit import njit
from companion.core.observer import O_DIST, observer_update
from companion.core.params import HP_SIZE
from companion.core.state import I_YAW, NU, NX
from companion.core.target import T_SIZE

METHOD_CGMRES = 0
METHOD_NEWTON = 1


@njit
def horizon_record(arena, lay, prob, obs):
    """The ``Horizon`` record of the arena's views."""
    return Horizon(
        lay[H_N],
        lay[H_SCHEME],
        lay[H_SAT] != 0,
        prob[P_HP : P_HP + HP_SIZE],
        prob[P_CFG : P_CFG + C_SIZE],
        view1(arena, lay, R_DTS),
        view1(arena, lay, R_REF),
        obs[O_DIST : O_DIST + 6],
        view4(arena, lay, R_LGEO),
        view3(arena, lay, R_YD),
        view4(arena, lay, R_OBST),
        view1(arena, lay, R_WS),
    )


@njit
def step_kernel(
    method, t, dt, x, leaders, leader_rates, have_rates, obst, obst_rates, have_obst_rates, dgrid, prob, arena, lay, obs
):
    """One controller update. Returns (f_norm, gmres iterations, gmres
    residual, F evaluations, Newton iterations, started, finite state).
    The input to apply is then in the arena's ``uout``; ``obs`` is the
    disturbance observer's state. The forecasts come as separate arguments
    (numba's dispatcher types plain arrays fastest) and become a record here."""
    for k in range(NX):
        if not math.isfinite(x[k]):
            return math.nan, 0, math.nan, 0, 0, False, False
    n_steps, sat = lay[H_N], lay[H_SAT] != 0
    precondition = lay[H_PRE] != 0
    n = lay[H_SIZE]
    hz = horizon_record(arena, lay, prob, obs)
    cfg = hz.cfg
    tp = prob[P_TP : P_TP + T_SIZE]
    s = prob[P_S:]
    U = view1(arena, lay, R_U)
    dU = view1(arena, lay, R_DU)
    vecs = view2(arena, lay, R_VECS)
    small = view2(arena, lay, R_SMALL)
    kr = Krylov(view2(arena, lay, R_V), view2(arena, lay, R_H), small[0], small[1], small[2], small[3])
    pre = view2(arena, lay, R_PREC)
    xv = view2(arena, lay, R_XV)
    uout = view1(arena, lay, R_UOUT)
    flags = view1(arena, lay, R_FLAGS)
    fc = Forecasts(leaders, leader_rates, have_rates, obst, obst_rates, have_obst_rates, dgrid)

    started = flags[F_STARTED] == 0.0
    if started:
        flags[F_TSTART] = t
    # Offset-free: the force/torque the model missed over the last period.
    observer_update(obs, x, uout, dt, hz.hp)
    # Horizon schedule, then the horizon's inputs at t and t + h.
    h = s[S_H]
    for si in range(2):
        hz.dts[si] = horizon_step(t + si * h, flags[F_TSTART], s[S_GROWTH], s[S_DTAU])
    prepare_into(t, h, hz.dts, fc, tp, hz.hp, hz.lgeo, hz.yd, hz.obst, view2(arena, lay, R_TMP))
    reference_into(hz.hp, x[I_YAW], hz.dist, hz.ref)

    gm_k, gm_res, evals, newton_it = 0, 0.0, 0, 0
    if started or method == METHOD_NEWTON:
        if started:
            initial_guess_into(U, n_steps, sat, cfg, hz.ref)
            for i in range(n):
                dU[i] = 0.0
        elif lay[H_SHIFT] != 0:
            shift_core(U, lay[H_NB], dt / max(hz.dts[0], 1e-9))
        fn, newton_it, evals, gm_k = newton_solve(
            x, U, s[S_TOL], lay[H_NEWTON_IT], lay[H_KDIM], precondition, hz, kr, vecs, pre
        )
        gm_res = fn
        flags[F_STARTED] = 1.0
    else:
        for i in range(n):
            dU[i] *= s[S_WARM]
        fn, gm_res, gm_k = cgmres_update(x, U, dU, dt, h, s[S_ZETA], lay[H_KMAX], precondition, hz, kr, vecs, xv, pre)
        evals = 3 + gm_k
        if lay[H_SHIFT] != 0:
            steps = dt / max(hz.dts[0], 1e-9)
            shift_core(U, lay[H_NB], steps)
            shift_core(dU, lay[H_NB], steps)
    for j in range(NU):
        uout[j] = min(max(U[j], cfg[C_UMIN + j]), cfg[C_UMAX + j])
    return fn, gm_k, gm_res, evals, newton_it, started, True
