"""The optimality residual F(t, x, U) of Eq. (27) for the problem of ``ocp``.

``residual_into`` rolls the state out over the horizon (Eq. 18), runs the
costates backwards (Eqs. 22-23, with the missing lambda_{i+1} term
restored) and writes the stationarity conditions of Eq. (25) with the
bound terms of the dummy inputs. Every input of the horizon comes in one
``Horizon`` record of array views: the model, the packed weights, the
horizon step, the trim, the disturbance estimate, and the leaders', desired
and neighbours' values at the nodes, each at two times (t and t + h) so the
continuation can evaluate F at both.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from companion.core import fmath
from companion.core.dynamics import FRAME, fc_frame, frame_into, trim_into, vjp_frame
from companion.core.formation import L_L, error_into, output_frame
from companion.core.jit import njit, njit_inline
from companion.core.state import NX


class Horizon(NamedTuple):
    """What one evaluation of F needs besides x0 and U (numba takes a
    NamedTuple of arrays as one argument)."""

    n_steps: int
    scheme: int
    sat: bool  # input bounds by dummy inputs: 12 unknowns per step, else 4
    hp: np.ndarray  # packed model (``HeliParams.packed``)
    cfg: np.ndarray  # packed weights and bounds (C_* below)
    dts: np.ndarray  # horizon step at t and t + h (2)
    ref: np.ndarray  # [u_trim (4), roll_trim, pitch_trim]
    dist: np.ndarray  # disturbance estimate [F_I (3), tau_B (3)]
    lgeo: np.ndarray  # leader geometry (2, n_leaders, N+1, GEO)
    yd: np.ndarray  # desired outputs (2, N+1, 4)
    obst: np.ndarray  # neighbours' positions (2, n, N+1, 3)
    ws: np.ndarray  # scratch of ``workspace_size(n_steps)``


# The packed problem array ``cfg`` (``OCP.cfg``), declared once: (name, length).
CFG_FIELDS = (
    ("Q", 16),  # Q, 4x4 row-major
    ("R", 16),  # R, 4x4
    ("P", 16),  # P, 4x4
    ("UMIN", 4),  # input lower bounds
    ("UMAX", 4),  # input upper bounds
    ("RV", 1),  # dummy-input weight r_v
    ("WC", 1),  # collision weight w_c
    ("RS", 1),  # collision radius r_s [m]
    ("W", NX),  # state regularization weights, diagonal over x
    ("WN", 1),  # terminal multiple of the state regularization
    ("YAWREL", 1),  # 1: the yaw output is relative to the leader's
    ("VSLOT", 1),  # 1: the velocity reference is the slot's (the leaders' frame turning), 0: the leaders'
)
CFG_OFFSETS: dict[str, int] = {}
C_SIZE = 0
for _name, _length in CFG_FIELDS:
    CFG_OFFSETS[_name] = C_SIZE
    C_SIZE += _length
C_Q = CFG_OFFSETS["Q"]
C_R = CFG_OFFSETS["R"]
C_P = CFG_OFFSETS["P"]
C_UMIN = CFG_OFFSETS["UMIN"]
C_UMAX = CFG_OFFSETS["UMAX"]
C_RV = CFG_OFFSETS["RV"]
C_WC = CFG_OFFSETS["WC"]
C_RS = CFG_OFFSETS["RS"]
C_W = CFG_OFFSETS["W"]
C_WN = CFG_OFFSETS["WN"]
C_YAWREL = CFG_OFFSETS["YAWREL"]
C_VSLOT = CFG_OFFSETS["VSLOT"]

# Scratch needed by one residual evaluation beyond the (N+1) x 12 states.
_SCRATCH = 12 + 12 + 4 + 4 + 4 + 4 + 24 + 12


def workspace_size(n_steps: int) -> int:
    """Length of the float scratch array ``residual_into`` needs: states and
    attitude trigonometry of every node, then a few small vectors."""
    return (n_steps + 1) * (NX + FRAME) + _SCRATCH


@njit_inline
def _slot_velocity(xn, geo1, geo2, two, cfg, scale, lam):
    """The velocity part of ``_regularization`` with VSLOT: the reference is
    v_L + psi_dot e_z x (p - p_L) (the leaders' mean velocity, yaw rate and
    control point), which moves with the follower's position p, so p gets
    its share of the gradient too. Its own function, so that the plain
    reference compiles to the same instructions as before it existed."""
    if two:
        om = 0.5 * (geo1[9] + geo2[9])
        rx = xn[0] - 0.5 * (geo1[0] + geo2[0])
        ry = xn[1] - 0.5 * (geo1[1] + geo2[1])
    else:
        om = geo1[9]
        rx = xn[0] - geo1[0]
        ry = xn[1] - geo1[1]
    cost = 0.0
    for k in range(3):
        w = cfg[C_W + 3 + k]
        if w != 0.0:
            vref = 0.5 * (geo1[5 + k] + geo2[5 + k]) if two else geo1[5 + k]
            if k == 0:
                vref -= om * ry
            elif k == 1:
                vref += om * rx
            d = xn[3 + k] - vref
            lam[3 + k] += scale * w * d
            cost += 0.5 * scale * w * d * d
            if k == 0:
                lam[1] += scale * w * d * om
            elif k == 1:
                lam[0] -= scale * w * d * om
    return cost


@njit_inline
def _regularization(xn, ref, geo1, geo2, two, cfg, scale, lam):
    """Adds scale * W (x - r) to lam and returns scale * 1/2 |x - r|_W^2.

    r holds the leaders' mean velocity at the node, the trim roll and pitch,
    and zero body rates: damping of the internal dynamics that the four
    formation outputs leave free (docs/tuning.md). With VSLOT the velocity
    reference is the velocity of the follower's point in the leaders' frame
    as it turns, v_L + psi_dot e_z x (p - p_L): in a steady turn a slot off
    the leader's track moves at another speed and direction than the leader,
    and the leader's own velocity as the reference pulls the follower back
    along its arc (0.13 m at 4 m in a 15 m turn at 1.5 m/s, measured)."""
    cost = 0.0
    if cfg[C_VSLOT] != 0.0:
        cost += _slot_velocity(xn, geo1, geo2, two, cfg, scale, lam)
    else:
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
def residual_into(si, x0, U, hz, F):
    """F(U) of Eq. (27) into ``F``; returns the augmented cost J.

    ``hz`` is the ``Horizon`` record; ``si`` selects its time shift (0: t,
    1: t + h) of the horizon step ``dts[si]``, of the leader geometry, of
    the desired outputs and of the neighbours' positions.
    """
    n_steps, scheme, sat, hp, cfg = hz.n_steps, hz.scheme, hz.sat, hz.hp, hz.cfg
    dts, ref, dist, lgeo, yd, obst, ws = hz.dts, hz.ref, hz.dist, hz.lgeo, hz.yd, hz.obst, hz.ws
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


@njit
def initial_guess_into(U, n_steps, sat, cfg, ref):
    """Every step at the trim ``ref[:4]``, with consistent dummies and
    multipliers: v from the bound equality, mu from dH/dv = 0. The one
    start of both solvers."""
    nb = 12 if sat else 4
    for i in range(n_steps):
        for j in range(4):
            U[i * nb + j] = ref[j]
            if sat:
                lo, hi = cfg[C_UMIN + j], cfg[C_UMAX + j]
                z = (min(max(ref[j], lo), hi) - 0.5 * (hi + lo)) / (0.5 * (hi - lo))
                v = fmath.sqrt(max(1.0 - z * z, 1e-6))
                U[i * nb + 4 + j] = v
                U[i * nb + 8 + j] = cfg[C_RV] / (2.0 * v)
