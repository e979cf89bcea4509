"""Formation outputs of Section III and their Jacobians.

Three output maps y = g(x) of the follower's state x, each with four
components to match the four inputs:

* ``L_ALPHA`` (Eqs. 7-11): ``[l12 m, alpha12 rad, z12 m, psi2 rad]``. The
  follower's control point in the leader's frame f, which sits at the
  leader's control point with a horizontal xy-plane and x_f along the
  leader's heading, i.e. a rotation by the leader's yaw only. alpha is the
  four-quadrant ``atan2`` (erratum of Eq. 9); z12 > 0 means the follower is
  below its leader (NED).
* ``L_L`` (Eqs. 12-17): ``[l13 m, l23 m, beta123 rad, psi3 rad]``. beta is
  the signed angle, about the axis l12 from leader 1 to leader 2, between the
  vertical plane through l12 and the plane of the three control points:
  0 with the follower straight below the leaders' line, +90 deg level with it
  on the side of e_z x l12, -90 deg on the other side. It is the angle of
  Eq. (16) with its sign, computed as an ``atan2`` (smooth where Eq. 16's
  arccos is not) and with the vertical as z_1, as for frame f: the body axis
  would make beta swing with the leader's attitude.
* ``TRACK``: ``[x_f m, y_f m, z_f m, psi rad]``, the follower's control point
  in frame f of a (virtual) leader. The group leader follows the scenario's
  path with it; it is the Cartesian form of l-alpha and has no singularity at
  l = 0.

The fourth output is Eq. (10)'s absolute yaw, or (``yaw_rel``, the default
of a formation role) the yaw relative to the (first) leader's, so that the
whole formation turns when its leader does.

At degenerate geometry (l = 0, three collinear control points, leaders on
one vertical) the angle is defined as ``atan2`` of a vanishing pair and its
gradient is regularized to zero: finite, never NaN.

Leaders enter through their *geometry*: control point (3), cos/sin of yaw
and velocity (3), computed once per horizon node (``leader_geometry_into``),
because they do not depend on the follower's inputs.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core import fmath
from companion.core.dynamics import FRAME, frame_into, rotation_entries, sincos
from companion.core.jit import njit, njit_inline
from companion.core.params import HP_D, HeliParams
from companion.core.state import I_PITCH, I_ROLL, I_YAW, NX

TRACK = 0
L_ALPHA = 1
L_L = 2
SCHEME_NAMES = {"track": TRACK, "l-alpha": L_ALPHA, "l-l": L_L}
N_LEADERS = {TRACK: 1, L_ALPHA: 1, L_L: 2}
OUTPUT_NAMES = {
    TRACK: ("x_f_m", "y_f_m", "z_f_m", "yaw_rad"),
    L_ALPHA: ("l_m", "alpha_rad", "z_m", "yaw_rad"),
    L_L: ("l13_m", "l23_m", "beta_rad", "yaw_rad"),
}
# Which outputs are angles.
ANGLE_MASK = {  # wrapped into [-pi, pi) in the error
    TRACK: (False, False, False, True),
    L_ALPHA: (False, True, False, True),
    L_L: (False, False, True, True),
}
GEO = 10  # leader geometry per node: control point (3), cos(yaw), sin(yaw), velocity (3), yaw, yaw rate

# Regularization of the angle gradients at degenerate geometry [m].
_EPS = 1e-6
_TWO_PI = 2.0 * math.pi


@njit_inline
def wrap_angle(a):
    """a wrapped into [-pi, pi) by arithmetic (no transcendental call: it
    runs twice per horizon node per residual)."""
    return a - _TWO_PI * fmath.floor((a + math.pi) / _TWO_PI)


@njit_inline
def control_point_into(x, hp, out):
    """out = p + R_IB d: the control point of a helicopter in NED [m]."""
    sf, cf = sincos(x[I_ROLL])
    st, ct = sincos(x[I_PITCH])
    sp, cp = sincos(x[I_YAW])
    dx, dy, dz = hp[HP_D], hp[HP_D + 1], hp[HP_D + 2]
    r = rotation_entries(cf, sf, ct, st, cp, sp)
    out[0] = x[0] + r[0] * dx + r[1] * dy + r[2] * dz
    out[1] = x[1] + r[3] * dx + r[4] * dy + r[5] * dz
    out[2] = x[2] + r[6] * dx + r[7] * dy + r[8] * dz


@njit
def geometry_into(state, hp, out):
    """out = (p_c (3), cos psi, sin psi, v (3), psi, psi rate) of one leader
    state; the yaw rate from its body rates (Eq. (3))."""
    control_point_into(state, hp, out)
    out[3] = fmath.cos(state[8])
    out[4] = fmath.sin(state[8])
    out[5] = state[3]
    out[6] = state[4]
    out[7] = state[5]
    out[8] = state[8]
    ct = fmath.cos(state[7])
    sf, cf = fmath.sin(state[6]), fmath.cos(state[6])
    out[9] = (sf * state[10] + cf * state[11]) / ct if abs(ct) > 1e-6 else 0.0


@njit_inline
def geometry_rate_into(state, rate, hp, fr, out, dout):
    """Geometry of a leader state and its derivative along ``rate`` (a state
    derivative), from one evaluation of the trigonometry: the continuation
    needs the leaders at t and at t + h, and h is far below any curvature."""
    frame_into(state, fr)
    cf, sf, cp, sp = fr[0], fr[1], fr[4], fr[5]
    dx, dy, dz = hp[HP_D], hp[HP_D + 1], hp[HP_D + 2]
    rdx = fr[6] * dx + fr[7] * dy + fr[8] * dz
    rdy = fr[9] * dx + fr[10] * dy + fr[11] * dz
    rdz = fr[12] * dx + fr[13] * dy + fr[14] * dz
    out[0] = state[0] + rdx
    out[1] = state[1] + rdy
    out[2] = state[2] + rdz
    out[3] = cp
    out[4] = sp
    out[5] = state[3]
    out[6] = state[4]
    out[7] = state[5]
    out[8] = state[8]
    out[9] = rate[8]  # the forecast's yaw rate, held between nodes
    # d(R d) = R (e_x x d) dphi + R (a x d) dtheta + e_z x (R d) dpsi (see output_frame).
    ax, ay, az = 0.0, -dz * rate[6], dy * rate[6]
    bx, by, bz = (cf * dz + sf * dy) * rate[7], -sf * dx * rate[7], -cf * dx * rate[7]
    wx, wy, wz = ax + bx, ay + by, az + bz
    dout[0] = rate[0] + fr[6] * wx + fr[7] * wy + fr[8] * wz - rdy * rate[8]
    dout[1] = rate[1] + fr[9] * wx + fr[10] * wy + fr[11] * wz + rdx * rate[8]
    dout[2] = rate[2] + fr[12] * wx + fr[13] * wy + fr[14] * wz
    dout[3] = -sp * rate[8]
    dout[4] = cp * rate[8]
    dout[5] = rate[3]
    dout[6] = rate[4]
    dout[7] = rate[5]
    dout[8] = rate[8]
    dout[9] = 0.0


@njit
def leader_geometry_into(states, rates, shift, hp, out):
    """Geometry of predicted leader states at every node, moved by ``shift``
    seconds along their rates: out[j, i] = (p_c, cos psi, sin psi, v).

    ``states``/``rates``: (n_leaders, n_nodes, 12). The shift is how the
    continuation's dF/dt sees the leaders move (Eq. 29).
    """
    tmp = np.empty(NX)
    for j in range(states.shape[0]):
        for i in range(states.shape[1]):
            for k in range(NX):
                tmp[k] = states[j, i, k] + shift * rates[j, i, k]
            geometry_into(tmp, hp, out[j, i])


@njit
def output_into(scheme, yaw_rel, x, hp, geo1, geo2, y, jac):
    """y = g(x) for the follower state x; jac (4x6) = dy/d[p (3), phi, theta, psi].

    geo1/geo2: the leaders' geometry at this node (geo2 unused but for l-l).
    The other six state components (velocities, body rates) do not enter y.
    """
    fr = np.empty(FRAME)
    frame_into(x, fr)
    output_frame(scheme, yaw_rel, x, fr, hp, geo1, geo2, y, jac)


@njit_inline
def output_frame(scheme, yaw_rel, x, fr, hp, geo1, geo2, y, jac):
    """``output_into`` with x's attitude trigonometry ``fr`` at hand."""
    psi = x[I_YAW] - geo1[8] if yaw_rel else x[I_YAW]
    cf, sf = fr[0], fr[1]
    r00, r01, r02 = fr[6], fr[7], fr[8]
    r10, r11, r12 = fr[9], fr[10], fr[11]
    r20, r21, r22 = fr[12], fr[13], fr[14]
    dx, dy, dz = hp[HP_D], hp[HP_D + 1], hp[HP_D + 2]
    rdx = r00 * dx + r01 * dy + r02 * dz
    rdy = r10 * dx + r11 * dy + r12 * dz
    rdz = r20 * dx + r21 * dy + r22 * dz
    pcx, pcy, pcz = x[0] + rdx, x[1] + rdy, x[2] + rdz
    # d(R d)/dphi = R (e_x x d), d/dtheta = R (a x d), a = (0, cf, -sf),
    # d/dpsi = e_z x (R d). Columns 3..5 of d p_c / d[p, angles].
    ax, ay, az = 0.0, -dz, dy
    d_phi_x = r00 * ax + r01 * ay + r02 * az
    d_phi_y = r10 * ax + r11 * ay + r12 * az
    d_phi_z = r20 * ax + r21 * ay + r22 * az
    bx, by, bz = cf * dz + sf * dy, -sf * dx, -cf * dx
    d_th_x = r00 * bx + r01 * by + r02 * bz
    d_th_y = r10 * bx + r11 * by + r12 * bz
    d_th_z = r20 * bx + r21 * by + r22 * bz
    d_ps_x, d_ps_y = -rdy, rdx
    for r in range(4):
        for c in range(6):
            jac[r, c] = 0.0
    y[3] = psi  # the follower's yaw, absolute or relative to (first) leader's
    jac[3, 5] = 1.0
    if scheme == L_L:
        # Eqs. (13)-(14): distances to both leaders' control points.
        a_x, a_y, a_z = pcx - geo1[0], pcy - geo1[1], pcz - geo1[2]
        b_x, b_y, b_z = pcx - geo2[0], pcy - geo2[1], pcz - geo2[2]
        la = fmath.sqrt(a_x * a_x + a_y * a_y + a_z * a_z)
        lb = fmath.sqrt(b_x * b_x + b_y * b_y + b_z * b_z)
        y[0] = la
        y[1] = lb
        ia = 1.0 / max(la, _EPS)
        ib = 1.0 / max(lb, _EPS)
        ga_x, ga_y, ga_z = a_x * ia, a_y * ia, a_z * ia
        gb_x, gb_y, gb_z = b_x * ib, b_y * ib, b_z * ib
        # Eqs. (15)-(16), signed: c = unit l12, n = e_z x c, m = c x n;
        # beta = atan2(a . n, a . m) is the angle of a about the axis c.
        c_x, c_y, c_z = geo2[0] - geo1[0], geo2[1] - geo1[1], geo2[2] - geo1[2]
        lc = fmath.sqrt(c_x * c_x + c_y * c_y + c_z * c_z)
        ic = 1.0 / max(lc, _EPS)
        c_x, c_y, c_z = c_x * ic, c_y * ic, c_z * ic
        n_x, n_y, n_z = -c_y, c_x, 0.0
        m_x = c_y * n_z - c_z * n_y
        m_y = c_z * n_x - c_x * n_z
        m_z = c_x * n_y - c_y * n_x
        s = a_x * n_x + a_y * n_y
        c = a_x * m_x + a_y * m_y + a_z * m_z
        y[2] = fmath.atan2(s, c)
        den = 1.0 / (s * s + c * c + _EPS * _EPS)
        gc_x = (c * n_x - s * m_x) * den
        gc_y = (c * n_y - s * m_y) * den
        gc_z = (c * n_z - s * m_z) * den
        # Chain through d p_c / d[p, angles].
        _chain_row(jac, 0, ga_x, ga_y, ga_z, d_phi_x, d_phi_y, d_phi_z, d_th_x, d_th_y, d_th_z, d_ps_x, d_ps_y)
        _chain_row(jac, 1, gb_x, gb_y, gb_z, d_phi_x, d_phi_y, d_phi_z, d_th_x, d_th_y, d_th_z, d_ps_x, d_ps_y)
        _chain_row(jac, 2, gc_x, gc_y, gc_z, d_phi_x, d_phi_y, d_phi_z, d_th_x, d_th_y, d_th_z, d_ps_x, d_ps_y)
        return
    # Eq. (8): p12 = Rz(psi_1)^T (p_c2 - p_c1) in the leader's frame f.
    c1, s1 = geo1[3], geo1[4]
    rx, ry, rz = pcx - geo1[0], pcy - geo1[1], pcz - geo1[2]
    px = c1 * rx + s1 * ry
    py = -s1 * rx + c1 * ry
    # Rows of d p12 / d[p, angles]: Rz^T applied to the columns of d p_c.
    jx0, jx1, jx3, jx4, jx5 = c1, s1, c1 * d_phi_x + s1 * d_phi_y, c1 * d_th_x + s1 * d_th_y, c1 * d_ps_x + s1 * d_ps_y
    jy0, jy1, jy3, jy4, jy5 = (
        -s1,
        c1,
        -s1 * d_phi_x + c1 * d_phi_y,
        -s1 * d_th_x + c1 * d_th_y,
        -s1 * d_ps_x + c1 * d_ps_y,
    )
    y[2] = rz
    jac[2, 2] = 1.0
    jac[2, 3] = d_phi_z
    jac[2, 4] = d_th_z
    if scheme == TRACK:
        y[0] = px
        y[1] = py
        jac[0, 0], jac[0, 1], jac[0, 3], jac[0, 4], jac[0, 5] = jx0, jx1, jx3, jx4, jx5
        jac[1, 0], jac[1, 1], jac[1, 3], jac[1, 4], jac[1, 5] = jy0, jy1, jy3, jy4, jy5
        return
    # Eq. (9) with the four-quadrant arctangent.
    ll = fmath.sqrt(px * px + py * py)
    y[0] = ll
    y[1] = fmath.atan2(py, px)
    il = 1.0 / max(ll, _EPS)
    ia = 1.0 / (ll * ll + _EPS * _EPS)
    gl_x, gl_y = px * il, py * il
    ga_x, ga_y = -py * ia, px * ia
    jac[0, 0] = gl_x * jx0 + gl_y * jy0
    jac[0, 1] = gl_x * jx1 + gl_y * jy1
    jac[0, 3] = gl_x * jx3 + gl_y * jy3
    jac[0, 4] = gl_x * jx4 + gl_y * jy4
    jac[0, 5] = gl_x * jx5 + gl_y * jy5
    jac[1, 0] = ga_x * jx0 + ga_y * jy0
    jac[1, 1] = ga_x * jx1 + ga_y * jy1
    jac[1, 3] = ga_x * jx3 + ga_y * jy3
    jac[1, 4] = ga_x * jx4 + ga_y * jy4
    jac[1, 5] = ga_x * jx5 + ga_y * jy5


@njit_inline
def _chain_row(jac, r, gx, gy, gz, d_phi_x, d_phi_y, d_phi_z, d_th_x, d_th_y, d_th_z, d_ps_x, d_ps_y):
    """Row r of dy/d[p, angles] from dy/dp_c = (gx, gy, gz)."""
    jac[r, 0] = gx
    jac[r, 1] = gy
    jac[r, 2] = gz
    jac[r, 3] = gx * d_phi_x + gy * d_phi_y + gz * d_phi_z
    jac[r, 4] = gx * d_th_x + gy * d_th_y + gz * d_th_z
    jac[r, 5] = gx * d_ps_x + gy * d_ps_y


@njit_inline
def error_into(scheme, y, yd, e):
    """e = y - y_d with the angle components wrapped into [-pi, pi)."""
    for k in range(4):
        e[k] = y[k] - yd[k]
    e[3] = wrap_angle(e[3])
    if scheme == L_ALPHA:
        e[1] = wrap_angle(e[1])
    elif scheme == L_L:
        e[2] = wrap_angle(e[2])


def scheme_id(scheme: str | int) -> int:
    """The kernel's integer for a scheme name ('l-alpha', 'l-l', 'track')."""
    if isinstance(scheme, int | np.integer) and int(scheme) in N_LEADERS:
        return int(scheme)
    try:
        return SCHEME_NAMES[str(scheme).lower().replace("_", "-").replace("α", "alpha")]
    except KeyError:
        raise ValueError(f"unknown formation scheme {scheme!r}; expected one of {sorted(SCHEME_NAMES)}") from None


def leader_geometry(leaders: np.ndarray, params: HeliParams) -> np.ndarray:
    """Geometry (n_leaders, 5) of the current leader states (n_leaders, 12)."""
    states = np.asarray(leaders, dtype=float).reshape(-1, 1, NX)
    out = np.empty((states.shape[0], 1, GEO))
    leader_geometry_into(states, np.zeros_like(states), 0.0, params.packed, out)
    return out[:, 0, :]


def formation_output(
    scheme: str | int, x: np.ndarray, leaders: np.ndarray, params: HeliParams, yaw_relative: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(y (4,), dy/dx (4x12)) of the follower state x given leader states.

    ``leaders``: (n, 12) states of the leader(s), one for l-alpha and track,
    two for l-l (leader 1 then leader 2). ``yaw_relative``: the fourth
    output is the follower's yaw minus its (first) leader's, not Eq. (10)'s
    absolute yaw.
    """
    sid = scheme_id(scheme)
    geo = leader_geometry(leaders, params)
    if geo.shape[0] < N_LEADERS[sid]:
        raise ValueError(f"scheme {scheme!r} needs {N_LEADERS[sid]} leader state(s), got {geo.shape[0]}")
    y = np.empty(4)
    jac6 = np.empty((4, 6))
    output_into(sid, yaw_relative, np.asarray(x, dtype=float), params.packed, geo[0], geo[-1], y, jac6)
    jac = np.zeros((4, NX))
    jac[:, 0:3] = jac6[:, 0:3]
    jac[:, 6:9] = jac6[:, 3:6]
    return y, jac
