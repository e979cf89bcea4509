"""Rigid-body helicopter model of Eqs. (1)-(6) with analytic derivatives.

Frames and units as in ``companion.core.state``. The rotor forces are the
inputs (the paper's "aerodynamic tractions"): the main rotor thrust T_M acts
along -z_B, the tail rotor thrust T_T along -y_B (Eq. 6, A_1), and
A_2 maps u to body moments [M_phi, M_theta - l_r T_M, -k_m T_M + l_t T_T].
Body drag is linear, f_dB = -C v_B with C = diag(drag_nspm) (the paper
leaves f_dB open; a linear law keeps the model smooth at zero speed).

``dist`` is an additive disturbance [F_I (3) N, tau_B (3) N m]: the truth
plant's wind and the controller's offset-free estimate enter through it.

Kernels (``*_into``) write into caller-owned arrays so the controller can run
them allocation-free; the plain functions below them are for everyone else.
Only one set of derivatives is written by hand, the vector-Jacobian product
used by the costate recursion; the dense Jacobians are built from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.core import fmath
from companion.core.jit import njit, njit_exact, njit_inline
from companion.core.params import HP_CD, HP_G, HP_I, HP_IINV, HP_KM, HP_LR, HP_LT, HP_M, HeliParams
from companion.core.state import I_PITCH, I_ROLL, I_YAW, NU, NX

NO_DISTURBANCE = np.zeros(6)
NO_DISTURBANCE.flags.writeable = False


@njit_inline
def rotation_entries(cf, sf, ct, st, cp, sp):
    """R_IB = Rz(psi) Ry(theta) Rx(phi) (body FRD to inertial NED), row-major,
    from the cosines and sines of roll, pitch and yaw: the one place the
    rotation is written out."""
    return (
        ct * cp,
        sf * st * cp - cf * sp,
        cf * st * cp + sf * sp,
        ct * sp,
        sf * st * sp + cf * cp,
        cf * st * sp - sf * cp,
        -st,
        sf * ct,
        cf * ct,
    )


@njit
def rotation_into(phi, theta, psi, out):
    """R_IB = Rz(psi) Ry(theta) Rx(phi) into the 3 x 3 ``out``."""
    r = rotation_entries(
        fmath.cos(phi), fmath.sin(phi), fmath.cos(theta), fmath.sin(theta), fmath.cos(psi), fmath.sin(psi)
    )
    for i in range(3):
        for j in range(3):
            out[i, j] = r[3 * i + j]


FRAME = 15  # cos/sin of roll, pitch, yaw, then R_IB row-major

# fdlibm's minimax kernels of sin and cos on [-pi/4, pi/4] (error < 2^-58)
# and a two-part pi/2 for the argument reduction.
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_PIO2_HI, _PIO2_LO, _TWO_OVER_PI = 1.57079632673412561417e00, 6.07710050650619224932e-11, 6.36619772367581382433e-01


@njit_exact
def sincos(a):
    """(sin a, cos a) to 1 ulp, about twice as fast as two libm calls.

    The residual evaluates six of them per horizon node; libm's sincos was
    the largest single item in its profile. Beyond |a| = 1e5 the two-part
    reduction loses bits, and libm takes over.
    """
    if not abs(a) < 1e5:
        return fmath.sin(a), fmath.cos(a)
    n = fmath.floor(a * _TWO_OVER_PI + 0.5)
    r = (a - n * _PIO2_HI) - n * _PIO2_LO
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    c = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    q = int(n) & 3
    if q == 0:
        return s, c
    if q == 1:
        return c, -s
    if q == 2:
        return -s, -c
    return -c, s


@njit_inline
def frame_into(x, fr):
    """The trigonometry of x's attitude, computed once per horizon node and
    shared by the dynamics, its derivatives and the formation outputs."""
    sf, cf = sincos(x[I_ROLL])
    st, ct = sincos(x[I_PITCH])
    sp, cp = sincos(x[I_YAW])
    fr[0], fr[1], fr[2], fr[3], fr[4], fr[5] = cf, sf, ct, st, cp, sp
    r = rotation_entries(cf, sf, ct, st, cp, sp)
    for k in range(9):
        fr[6 + k] = r[k]


@njit
def fc_into(x, u, hp, dist, out):
    """out = f_c(x, u), the right-hand side of Eq. (5)."""
    fr = np.empty(FRAME)
    frame_into(x, fr)
    fc_frame(x, fr, u, hp, dist, out)


@njit_inline
def fc_frame(x, fr, u, hp, dist, out):
    """f_c(x, u) with x's attitude trigonometry ``fr`` already at hand."""
    m = hp[HP_M]
    cf, sf, ct, st = fr[0], fr[1], fr[2], fr[3]
    r00, r01, r02 = fr[6], fr[7], fr[8]
    r10, r11, r12 = fr[9], fr[10], fr[11]
    r20, r21, r22 = fr[12], fr[13], fr[14]
    vx, vy, vz = x[3], x[4], x[5]
    # Body force: A_1 u plus drag on the body-frame velocity R^T v.
    fx = -hp[HP_CD] * (r00 * vx + r10 * vy + r20 * vz)
    fy = -u[3] - hp[HP_CD + 1] * (r01 * vx + r11 * vy + r21 * vz)
    fz = -u[2] - hp[HP_CD + 2] * (r02 * vx + r12 * vy + r22 * vz)
    out[0] = vx
    out[1] = vy
    out[2] = vz
    # Eq. (1); gravity is +z in NED.
    out[3] = (r00 * fx + r01 * fy + r02 * fz + dist[0]) / m
    out[4] = (r10 * fx + r11 * fy + r12 * fz + dist[1]) / m
    out[5] = (r20 * fx + r21 * fy + r22 * fz + dist[2]) / m + hp[HP_G]
    # Eqs. (2)-(3): Euler rates gamma = E^-1 omega.
    p, q, r = x[9], x[10], x[11]
    tt = st / ct
    out[6] = p + sf * tt * q + cf * tt * r
    out[7] = cf * q - sf * r
    out[8] = (sf * q + cf * r) / ct
    # Eq. (4): I^-1 (A_2 u + tau_dist - omega x I omega).
    ix = hp[HP_I] * p + hp[HP_I + 1] * q + hp[HP_I + 2] * r
    iy = hp[HP_I + 3] * p + hp[HP_I + 4] * q + hp[HP_I + 5] * r
    iz = hp[HP_I + 6] * p + hp[HP_I + 7] * q + hp[HP_I + 8] * r
    tx = u[0] + dist[3] - (q * iz - r * iy)
    ty = u[1] - hp[HP_LR] * u[2] + dist[4] - (r * ix - p * iz)
    tz = -hp[HP_KM] * u[2] + hp[HP_LT] * u[3] + dist[5] - (p * iy - q * ix)
    out[9] = hp[HP_IINV] * tx + hp[HP_IINV + 1] * ty + hp[HP_IINV + 2] * tz
    out[10] = hp[HP_IINV + 3] * tx + hp[HP_IINV + 4] * ty + hp[HP_IINV + 5] * tz
    out[11] = hp[HP_IINV + 6] * tx + hp[HP_IINV + 7] * ty + hp[HP_IINV + 8] * tz


@njit
def vjp_into(x, u, hp, lam, gx, gu):
    """gx = (df_c/dx)^T lam and gu = (df_c/du)^T lam.

    The costate recursion (Eq. 23, corrected) needs exactly these products,
    so the 12x12 Jacobian is never formed on the controller's path. The
    additive disturbance does not depend on x or u and drops out.
    """
    fr = np.empty(FRAME)
    frame_into(x, fr)
    vjp_frame(x, fr, u, hp, lam, gx, gu)


@njit_inline
def vjp_frame(x, fr, u, hp, lam, gx, gu):
    """``vjp_into`` with x's attitude trigonometry ``fr`` already at hand."""
    m = hp[HP_M]
    cf, sf, ct, st = fr[0], fr[1], fr[2], fr[3]
    r00, r01, r02 = fr[6], fr[7], fr[8]
    r10, r11, r12 = fr[9], fr[10], fr[11]
    r20, r21, r22 = fr[12], fr[13], fr[14]
    vx, vy, vz = x[3], x[4], x[5]
    cdx, cdy, cdz = hp[HP_CD], hp[HP_CD + 1], hp[HP_CD + 2]
    bx = r00 * vx + r10 * vy + r20 * vz
    by = r01 * vx + r11 * vy + r21 * vz
    bz = r02 * vx + r12 * vy + r22 * vz
    fx = -cdx * bx
    fy = -u[3] - cdy * by
    fz = -u[2] - cdz * bz
    lvx, lvy, lvz = lam[3], lam[4], lam[5]
    # l = R^T lam_v / m (body frame), cl = C l.
    lx = (r00 * lvx + r10 * lvy + r20 * lvz) / m
    ly = (r01 * lvx + r11 * lvy + r21 * lvz) / m
    lz = (r02 * lvx + r12 * lvy + r22 * lvz) / m
    clx, cly, clz = cdx * lx, cdy * ly, cdz * lz
    gx[0] = 0.0
    gx[1] = 0.0
    gx[2] = 0.0
    # d(pdot)/dv = I, d(vdot)/dv = -R C R^T / m (symmetric).
    gx[3] = lam[0] - (r00 * clx + r01 * cly + r02 * clz)
    gx[4] = lam[1] - (r10 * clx + r11 * cly + r12 * clz)
    gx[5] = lam[2] - (r20 * clx + r21 * cly + r22 * clz)
    # d(R w)/dphi = R (e_x x w), d(R w)/dtheta = R (a x w) with a = Rx^T e_y,
    # d(R w)/dpsi = e_z x (R w); the drag adds C (n x v_B) through R^T v.
    # roll: l . (e_x x F_B) + cl . (e_x x v_B)
    g_phi = (lz * fy - ly * fz) + (clz * by - cly * bz)
    # pitch, a = (0, cf, -sf): a x w = (cf w_z + sf w_y, -sf w_x, -cf w_x)
    g_theta = (
        lx * (cf * fz + sf * fy) - (ly * sf + lz * cf) * fx + clx * (cf * bz + sf * by) - (cly * sf + clz * cf) * bx
    )
    # yaw: (lam_v / m) . (e_z x R F_B) + (R cl) . (e_z x v)
    gfx = r00 * fx + r01 * fy + r02 * fz
    gfy = r10 * fx + r11 * fy + r12 * fz
    rclx = r00 * clx + r01 * cly + r02 * clz
    rcly = r10 * clx + r11 * cly + r12 * clz
    g_psi = (lvy * gfx - lvx * gfy) / m + (rcly * vx - rclx * vy)
    # Euler kinematics, Eqs. (2)-(3).
    p, q, r = x[9], x[10], x[11]
    lax, lay, laz = lam[6], lam[7], lam[8]
    tt = st / ct
    c2 = 1.0 / (ct * ct)
    qs = sf * q + cf * r  # s_phi q + c_phi r
    qc = cf * q - sf * r  # c_phi q - s_phi r
    gx[6] = g_phi + lax * tt * qc - lay * qs + laz * qc / ct
    gx[7] = g_theta + lax * qs * c2 + laz * qs * st * c2
    gx[8] = g_psi
    # Rates: E^-T lam_a + I (omega x mu) - (I omega) x mu, mu = I^-1 lam_w.
    lwx, lwy, lwz = lam[9], lam[10], lam[11]
    mx = hp[HP_IINV] * lwx + hp[HP_IINV + 1] * lwy + hp[HP_IINV + 2] * lwz
    my = hp[HP_IINV + 3] * lwx + hp[HP_IINV + 4] * lwy + hp[HP_IINV + 5] * lwz
    mz = hp[HP_IINV + 6] * lwx + hp[HP_IINV + 7] * lwy + hp[HP_IINV + 8] * lwz
    ix = hp[HP_I] * p + hp[HP_I + 1] * q + hp[HP_I + 2] * r
    iy = hp[HP_I + 3] * p + hp[HP_I + 4] * q + hp[HP_I + 5] * r
    iz = hp[HP_I + 6] * p + hp[HP_I + 7] * q + hp[HP_I + 8] * r
    wmx = q * mz - r * my
    wmy = r * mx - p * mz
    wmz = p * my - q * mx
    gx[9] = lax + hp[HP_I] * wmx + hp[HP_I + 1] * wmy + hp[HP_I + 2] * wmz - (iy * mz - iz * my)
    gx[10] = lax * sf * tt + lay * cf + laz * sf / ct
    gx[10] += hp[HP_I + 3] * wmx + hp[HP_I + 4] * wmy + hp[HP_I + 5] * wmz - (iz * mx - ix * mz)
    gx[11] = lax * cf * tt - lay * sf + laz * cf / ct
    gx[11] += hp[HP_I + 6] * wmx + hp[HP_I + 7] * wmy + hp[HP_I + 8] * wmz - (ix * my - iy * mx)
    # Inputs: B^T lam with the columns of A_1 (force) and A_2 (moment).
    gu[0] = mx
    gu[1] = my
    gu[2] = -lz - hp[HP_LR] * my - hp[HP_KM] * mz
    gu[3] = -ly + hp[HP_LT] * mz


@njit
def trim_into(hp, yaw, dist, u_out):
    """Hover trim under a constant disturbance; returns (phi, theta).

    Closed form of f_c = 0 with v = omega = 0 (Eqs. 5-6): the moment rows fix
    M_phi, M_theta and T_T as functions of T_M, the rotor pair must cancel
    weight plus disturbance force in magnitude, and the attitude turns
    (0, -T_T, -T_M) onto that force.
    """
    m, g = hp[HP_M], hp[HP_G]
    lr, lt, km = hp[HP_LR], hp[HP_LT], hp[HP_KM]
    wx, wy, wz = -dist[0], -dist[1], -(dist[2] + m * g)
    big_w = fmath.sqrt(wx * wx + wy * wy + wz * wz)
    kappa = km / lt
    delta = dist[5] / lt
    a = 1.0 + kappa * kappa
    disc = kappa * kappa * delta * delta - a * (delta * delta - big_w * big_w)
    t_main = (kappa * delta + fmath.sqrt(max(disc, 0.0))) / a
    t_tail = kappa * t_main - delta
    u_out[0] = -dist[3]
    u_out[1] = lr * t_main - dist[4]
    u_out[2] = t_main
    u_out[3] = t_tail
    # Required force in the yaw-rotated frame.
    cp, sp = fmath.cos(yaw), fmath.sin(yaw)
    fx = cp * wx + sp * wy
    fy = -sp * wx + cp * wy
    fz = wz
    theta = fmath.atan2(-fx, -fz)
    zb = -fmath.sqrt(fx * fx + fz * fz)
    phi = fmath.atan2(zb, fy) - fmath.atan2(-t_main, -t_tail)
    phi = fmath.atan2(fmath.sin(phi), fmath.cos(phi))
    return phi, theta


def _dist(disturbance: np.ndarray | None) -> np.ndarray:
    if disturbance is None:
        return NO_DISTURBANCE
    d = np.asarray(disturbance, dtype=float)
    if d.shape != (6,):
        raise ValueError(f"disturbance must be [F_I (3), tau_B (3)], got shape {d.shape}")
    return d


def rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """R_IB for the given Euler angles [rad]."""
    out = np.empty((3, 3))
    rotation_into(float(phi), float(theta), float(psi), out)
    return out


def f_c(x: np.ndarray, u: np.ndarray, params: HeliParams, disturbance: np.ndarray | None = None) -> np.ndarray:
    """Right-hand side of Eq. (5): dx/dt for state x (12,) and input u (4,)."""
    out = np.empty(NX)
    fc_into(np.asarray(x, dtype=float), np.asarray(u, dtype=float), params.packed, _dist(disturbance), out)
    return out


def jacobians(x: np.ndarray, u: np.ndarray, params: HeliParams) -> tuple[np.ndarray, np.ndarray]:
    """(df_c/dx (12x12), df_c/du (12x4)), analytic, row by row from the VJP."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    a = np.empty((NX, NX))
    b = np.empty((NX, NU))
    e = np.zeros(NX)
    for k in range(NX):
        e[:] = 0.0
        e[k] = 1.0
        vjp_into(x, u, params.packed, e, a[k], b[k])
    return a, b


@dataclass(frozen=True)
class Trim:
    """Hover equilibrium: the state (at the origin) and the input."""

    state: np.ndarray
    input: np.ndarray


def hover_trim(params: HeliParams, yaw: float = 0.0, disturbance: np.ndarray | None = None) -> Trim:
    """The hover equilibrium at heading ``yaw`` [rad], optionally with a
    constant disturbance force/torque to cancel."""
    u = np.empty(NU)
    phi, theta = trim_into(params.packed, float(yaw), _dist(disturbance), u)
    x = np.zeros(NX)
    x[I_ROLL], x[I_PITCH], x[I_YAW] = phi, theta, yaw
    return Trim(state=x, input=u)
