"""heliform's l-alpha formation OCP for acados (SQP-RTI, Gauss-Newton).

The same problem the C/GMRES controller solves (``companion.core.ocp``):

* model: f_c of Eqs. (1)-(6) (``companion.core.dynamics``), written once more
  in CasADi because acados differentiates it itself; ``tests`` hold the two
  copies against each other at random states;
* outputs: the l-alpha outputs of Eqs. (7)-(11) (``companion.core.formation``)
  with the yaw relative to the leader's, errors wrapped as ``atan2`` of the
  rotated pair (smooth, equal to the wrapped difference);
* cost (Eq. 19 as corrected in ``companion.core.ocp``): stage terms dtau [1/2
  e^T Q e + 1/2 (u - u_trim)^T R (u - u_trim) + state regularization], the
  terminal 1/2 e_N^T P e_N plus the terminal multiple of the regularization.
  acados scales every stage cost by its time step, as heliform does, and
  leaves the terminal one unscaled;
* horizon N_t steps of dtau (``ControllerConfig``), input bounds from the
  parameter file (hard bounds in the QP; heliform enforces them by dummy
  inputs), the disturbance estimate and the trim as stage parameters.

Per stage the parameters are, in this order: the leader's geometry at the
node (``formation.GEO``: control point, cos/sin of yaw, velocity, yaw), the
desired outputs (4), the reference [u_trim (4), roll_trim, pitch_trim] and
the disturbance [F_I (3), tau_B (3)].

Generated C code lives under a build folder, one sub-folder per problem and
solver configuration keyed by a hash of everything that enters it, and is
compiled only once per machine.
"""

from __future__ import annotations

import ctypes
import hashlib
import inspect
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from companion.core.cgmres.residual import reference_into
from companion.core.design import ControllerConfig, output_weights
from companion.core.formation import GEO, L_ALPHA, L_L, leader_geometry_into
from companion.core.jit import njit
from companion.core.observer import observer_step
from companion.core.params import HeliParams
from companion.core.state import NU, NX

N_YD = 4
N_REF = 6
N_DIST = 6
P_GEO = 0
P_YD = P_GEO + GEO
P_REF = P_YD + N_YD
P_DIST = P_REF + N_REF
NP = P_DIST + N_DIST
# l-l: the second leader's geometry follows.
P_GEO2 = NP
NP_LL = P_GEO2 + GEO


def n_params(scheme: int) -> int:
    """Stage parameters of a scheme's OCP."""
    return NP_LL if scheme == L_L else NP


BUILD_DIR = Path(__file__).resolve().parent / "build"

# The generated functions compiled as numba compiles heliform's kernels: for
# this CPU, with reassociation.
NATIVE_FLAGS = "-O3 -march=native -ffast-math"
QP_SOLVERS = ("FULL_CONDENSING_HPIPM", "PARTIAL_CONDENSING_HPIPM", "FULL_CONDENSING_QPOASES", "FULL_CONDENSING_DAQP")


class AcadosUnavailable(RuntimeError):
    """acados (or its CasADi) cannot be imported or cannot build a solver here."""


@dataclass(frozen=True)
class SolverConfig:
    """One acados configuration: QP solver, condensing and integrator."""

    qp_solver: str = "FULL_CONDENSING_HPIPM"
    cond_n: int | None = None  # partial condensing horizon (None: acados's default, N)
    integrator_stages: int = 1  # ERK stages: 1 is explicit Euler, as heliform's Eq. (18)
    hpipm_mode: str = "BALANCE"
    compile_flags: str = "-O2"  # acados's default for the generated functions
    integrator: str = "ERK"  # or "DISCRETE": x + dtau f_c written out, Jacobian by CasADi
    qp_warm_start: int = 0  # HPIPM's warm start from the last QP solution (0: off)

    @property
    def label(self) -> str:
        short = {
            "FULL_CONDENSING_HPIPM": "FC-HPIPM",
            "PARTIAL_CONDENSING_HPIPM": "PC-HPIPM",
            "FULL_CONDENSING_QPOASES": "FC-qpOASES",
            "FULL_CONDENSING_DAQP": "FC-DAQP",
        }[self.qp_solver]
        if self.cond_n is not None:
            short += f"(N={self.cond_n})"
        if self.integrator == "DISCRETE":
            integ = "Euler(discrete)"
        else:
            integ = "Euler" if self.integrator_stages == 1 else f"ERK{self.integrator_stages}"
        extra = "" if self.hpipm_mode == "BALANCE" else f" {self.hpipm_mode}"
        extra += f" warm{self.qp_warm_start}" if self.qp_warm_start else ""
        flags = {"-O2": "", NATIVE_FLAGS: " native"}.get(self.compile_flags, f" [{self.compile_flags}]")
        return f"{short} {integ}{extra}{flags}"


def acados_modules():
    """(acados_template, casadi) from the ``comma-deps-acados`` packaging, with
    the environment its code generator reads pointed at the package itself."""
    try:
        import acados
        import casadi
    except ImportError as exc:
        raise AcadosUnavailable(
            f"acados is not installed ({exc}); install the optional extra: pip install 'comma-deps-acados'"
        ) from None
    # The code generator finds its headers, libraries and template renderer
    # through these; the packaging keeps them inside the package.
    os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
    os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
    _preload(acados.LIB_DIR)
    from acados import acados_template

    return acados_template, casadi


_LIBS: dict[str, ctypes.CDLL] = {}


def _preload(lib_dir: str) -> None:
    """Load the packaging's libraries by path, dependencies first: they carry
    no run path, and libacados needs libqpOASES_e by its versioned name."""
    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
        if name not in _LIBS:
            _LIBS[name] = ctypes.CDLL(os.path.join(lib_dir, name), mode=ctypes.RTLD_GLOBAL)


def available_qp_solvers() -> tuple[str, ...]:
    """The QP solvers compiled into this acados build (qpOASES and DAQP are optional there)."""
    acados_modules()
    lib = _LIBS["libacados.so"]
    have = []
    probe = {
        "FULL_CONDENSING_HPIPM": "dense_qp_hpipm_config_initialize_default",
        "PARTIAL_CONDENSING_HPIPM": "ocp_qp_hpipm_config_initialize_default",
        "FULL_CONDENSING_QPOASES": "dense_qp_qpoases_config_initialize_default",
        "FULL_CONDENSING_DAQP": "dense_qp_daqp_config_initialize_default",
    }
    for name, symbol in probe.items():
        if hasattr(lib, symbol):
            have.append(name)
    return tuple(have)


def casadi_fc(ca, x, u, dist, params: HeliParams):
    """f_c(x, u) of Eq. (5) in CasADi, term by term as ``dynamics.fc_frame``."""
    m = params.mass_kg
    inertia = params.inertia
    iinv = np.linalg.inv(inertia)
    cdx, cdy, cdz = params.drag_nspm
    phi, theta, psi = x[6], x[7], x[8]
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(psi), ca.sin(psi)
    r00, r01, r02 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    r10, r11, r12 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
    r20, r21, r22 = -st, sf * ct, cf * ct
    vx, vy, vz = x[3], x[4], x[5]
    # Eq. (6): A_1 u plus linear drag on the body-frame velocity.
    fx = -cdx * (r00 * vx + r10 * vy + r20 * vz)
    fy = -u[3] - cdy * (r01 * vx + r11 * vy + r21 * vz)
    fz = -u[2] - cdz * (r02 * vx + r12 * vy + r22 * vz)
    # Eq. (1), gravity +z in NED.
    ax = (r00 * fx + r01 * fy + r02 * fz + dist[0]) / m
    ay = (r10 * fx + r11 * fy + r12 * fz + dist[1]) / m
    az = (r20 * fx + r21 * fy + r22 * fz + dist[2]) / m + params.gravity_mps2
    # Eqs. (2)-(3).
    p, q, r = x[9], x[10], x[11]
    tt = st / ct
    dphi = p + sf * tt * q + cf * tt * r
    dtheta = cf * q - sf * r
    dpsi = (sf * q + cf * r) / ct
    # Eq. (4).
    w = ca.vertcat(p, q, r)
    iw = ca.mtimes(ca.DM(inertia), w)
    tau = ca.vertcat(
        u[0] + dist[3],
        u[1] - params.main_rotor_offset_m * u[2] + dist[4],
        -params.torque_coeff_m * u[2] + params.tail_arm_m * u[3] + dist[5],
    )
    dw = ca.mtimes(ca.DM(iinv), tau - ca.cross(w, iw))
    return ca.vertcat(vx, vy, vz, ax, ay, az, dphi, dtheta, dpsi, dw)


def _control_point(ca, x, params: HeliParams):
    """p + R_IB d (Eq. 8's control point), as ``formation.control_point_into``."""
    phi, theta, psi = x[6], x[7], x[8]
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(psi), ca.sin(psi)
    dx, dy, dz = params.control_point_m
    pcx = x[0] + ct * cp * dx + (sf * st * cp - cf * sp) * dy + (cf * st * cp + sf * sp) * dz
    pcy = x[1] + ct * sp * dx + (sf * st * sp + cf * cp) * dy + (cf * st * sp - sf * cp) * dz
    pcz = x[2] - st * dx + sf * ct * dy + cf * ct * dz
    return pcx, pcy, pcz


def _wrapped(ca, a):
    return ca.atan2(ca.sin(a), ca.cos(a))


def casadi_l_alpha_error(ca, x, p, params: HeliParams):
    """e = g(x) - y_d of Eqs. (7)-(11) (l-alpha, yaw relative to the leader's),
    angle errors wrapped; the leader's geometry and y_d come from ``p``."""
    psi = x[8]
    pcx, pcy, pcz = _control_point(ca, x, params)
    g = p[P_GEO : P_GEO + GEO]
    yd = p[P_YD : P_YD + N_YD]
    c1, s1 = g[3], g[4]
    rx, ry, rz = pcx - g[0], pcy - g[1], pcz - g[2]
    # Eq. (8): the control point in the leader's heading frame f.
    px = c1 * rx + s1 * ry
    py = -s1 * rx + c1 * ry
    # Eq. (9) four-quadrant; its error is the angle of p12 rotated by -alpha_d.
    ca_d, sa_d = ca.cos(yd[1]), ca.sin(yd[1])
    e_l = ca.sqrt(px * px + py * py) - yd[0]
    e_alpha = ca.atan2(py * ca_d - px * sa_d, px * ca_d + py * sa_d)
    e_z = rz - yd[2]
    e_psi = _wrapped(ca, psi - g[8] - yd[3])
    return ca.vertcat(e_l, e_alpha, e_z, e_psi)


def casadi_l_l_error(ca, x, p, params: HeliParams):
    """e = g(x) - y_d of Eqs. (12)-(17) (l-l, yaw relative to leader 1's):
    the distances to both leaders' control points and the signed angle beta
    about their axis, as ``formation.output_frame`` computes them."""
    pcx, pcy, pcz = _control_point(ca, x, params)
    g1 = p[P_GEO : P_GEO + GEO]
    g2 = p[P_GEO2 : P_GEO2 + GEO]
    yd = p[P_YD : P_YD + N_YD]
    ax, ay, az = pcx - g1[0], pcy - g1[1], pcz - g1[2]
    bx, by, bz = pcx - g2[0], pcy - g2[1], pcz - g2[2]
    # Eqs. (15)-(16), signed: c = unit l12, n = e_z x c, m = c x n.
    cx, cy, cz = g2[0] - g1[0], g2[1] - g1[1], g2[2] - g1[2]
    lc = ca.sqrt(cx * cx + cy * cy + cz * cz)
    cx, cy, cz = cx / lc, cy / lc, cz / lc
    nx, ny = -cy, cx
    mx, my, mz = -cz * ny, cz * nx, cx * ny - cy * nx
    sb = ax * nx + ay * ny
    cb = ax * mx + ay * my + az * mz
    cd, sd = ca.cos(yd[2]), ca.sin(yd[2])
    e_la = ca.sqrt(ax * ax + ay * ay + az * az) - yd[0]
    e_lb = ca.sqrt(bx * bx + by * by + bz * bz) - yd[1]
    e_beta = ca.atan2(sb * cd - cb * sd, cb * cd + sb * sd)
    e_psi = _wrapped(ca, x[8] - g1[8] - yd[3])
    return ca.vertcat(e_la, e_lb, e_beta, e_psi)


def casadi_regularization(ca, x, p, two_leaders: bool = False):
    """The state terms of ``ocp._regularization``: velocity about the leader's
    (the leaders' mean with two), roll/pitch about trim, body rates about zero."""
    g = p[P_GEO : P_GEO + GEO]
    ref = p[P_REF : P_REF + N_REF]
    v = [g[5 + k] for k in range(3)]
    if two_leaders:
        g2 = p[P_GEO2 : P_GEO2 + GEO]
        v = [0.5 * (g[5 + k] + g2[5 + k]) for k in range(3)]
    return ca.vertcat(x[3] - v[0], x[4] - v[1], x[5] - v[2], x[6] - ref[4], x[7] - ref[5], x[9], x[10], x[11])


def weights(
    params: HeliParams,
    config: ControllerConfig,
    desired: np.ndarray,
    scheme: int = L_ALPHA,
    leader_separation_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(W of a stage, W_e of the terminal node) over the least-squares residuals."""
    q = output_weights(config, scheme, desired, leader_separation_m)
    reg = np.array([config.w_velocity] * 3 + [config.w_attitude] * 2 + [config.w_rate] * 3)
    w = np.zeros((4 + 8 + NU, 4 + 8 + NU))
    w[:4, :4] = q
    w[4:12, 4:12] = np.diag(reg)
    w[12:, 12:] = np.diag(config.r_input)
    we = np.zeros((12, 12))
    we[:4, :4] = config.terminal_scale * q
    we[4:, 4:] = config.terminal_state_scale * np.diag(reg)
    return w, we


def _key(
    params: HeliParams,
    config: ControllerConfig,
    desired: np.ndarray,
    solver: SolverConfig,
    version: str,
    scheme: int,
    leader_separation_m: float | None,
) -> str:
    """What the generated code depends on: the numbers, the options, the
    packaging's version and the source of the functions that build it."""
    src = "".join(
        inspect.getsource(f)
        for f in (
            casadi_fc,
            _control_point,
            casadi_l_alpha_error,
            casadi_l_l_error,
            casadi_regularization,
            weights,
            build_solver,
        )
    )
    blob = json.dumps(
        {
            "params": params.packed.tolist(),
            "limits": [params.limits.lower.tolist(), params.limits.upper.tolist()],
            "config": asdict(config),
            "desired": np.asarray(desired, dtype=float).tolist(),
            "solver": asdict(solver),
            "acados": version,
            "layout": [GEO, NP, NP_LL, NX, NU],
            "scheme": scheme,
            "leader_separation_m": leader_separation_m,
            "source": src + _CUSTOM_UPDATE_C + _CUSTOM_UPDATE_H,
        },
        sort_keys=True,
        default=str,
    ).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def build_solver(
    params: HeliParams,
    config: ControllerConfig,
    desired: np.ndarray,
    solver: SolverConfig,
    build_dir: Path = BUILD_DIR,
    verbose: bool = False,
    scheme: int = L_ALPHA,
    leader_separation_m: float | None = None,
):
    """An ``AcadosOcpSolver`` of the l-alpha (or l-l) OCP, generated and
    compiled on the first call for this problem and configuration, loaded from
    ``build_dir`` afterwards."""
    if scheme not in (L_ALPHA, L_L):
        raise ValueError(f"the acados OCP is written for l-alpha and l-l (scheme id {scheme})")
    at, ca = acados_modules()
    import acados

    version = _package_version()
    key = _key(params, config, desired, solver, version, scheme, leader_separation_m)
    n_p = n_params(scheme)
    name = f"hf_{key}"
    export = Path(build_dir) / name
    json_file = export.parent / f"{name}.json"
    lib = export / f"libacados_ocp_solver_{name}.so"
    fresh = not (lib.is_file() and json_file.is_file())

    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", n_p)
    dist = p[P_DIST : P_DIST + N_DIST]
    ref = p[P_REF : P_REF + N_REF]
    model = at.AcadosModel()
    model.name = name
    model.x = x
    model.u = u
    model.p = p
    model.xdot = ca.SX.sym("xdot", NX)
    fc = casadi_fc(ca, x, u, dist, params)
    model.f_expl_expr = fc
    model.f_impl_expr = model.xdot - fc
    e = (casadi_l_l_error if scheme == L_L else casadi_l_alpha_error)(ca, x, p, params)
    reg = casadi_regularization(ca, x, p, scheme == L_L)
    model.cost_y_expr = ca.vertcat(e, reg, u - ref[:NU])
    model.cost_y_expr_e = ca.vertcat(e, reg)

    ocp = at.AcadosOcp()
    ocp.model = model
    ocp.acados_include_path = acados.INCLUDE_DIR
    ocp.acados_lib_path = acados.LIB_DIR
    ocp.code_export_directory = str(export)
    ocp.dims.N = config.horizon_steps
    w, we = weights(params, config, desired, scheme, leader_separation_m)
    ocp.cost.cost_type = "NONLINEAR_LS"
    ocp.cost.cost_type_e = "NONLINEAR_LS"
    ocp.cost.W = w
    ocp.cost.W_e = we
    ocp.cost.yref = np.zeros(w.shape[0])
    ocp.cost.yref_e = np.zeros(we.shape[0])
    ocp.constraints.lbu = params.limits.lower
    ocp.constraints.ubu = params.limits.upper
    ocp.constraints.idxbu = np.arange(NU)
    ocp.constraints.x0 = np.zeros(NX)
    ocp.parameter_values = np.zeros(n_p)
    opts = ocp.solver_options
    opts.tf = config.horizon_steps * config.horizon_dt_s
    opts.nlp_solver_type = "SQP_RTI"
    opts.hessian_approx = "GAUSS_NEWTON"
    if solver.integrator == "DISCRETE":
        model.disc_dyn_expr = x + config.horizon_dt_s * fc  # Eq. (18)
        opts.integrator_type = "DISCRETE"
    else:
        opts.integrator_type = "ERK"
        opts.sim_method_num_stages = solver.integrator_stages
        opts.sim_method_num_steps = 1
    opts.qp_solver_warm_start = solver.qp_warm_start
    opts.qp_solver = solver.qp_solver
    if solver.cond_n is not None:
        opts.qp_solver_cond_N = solver.cond_n
    opts.hpipm_mode = solver.hpipm_mode
    opts.ext_fun_compile_flags = solver.compile_flags
    opts.print_level = 0
    # The handover of x0 and every node's parameters in one C call (acados's
    # "custom update" hook), so Python pays one ctypes call instead of N + 3.
    opts.custom_update_filename = f"{name}_handover.c"
    opts.custom_update_header_filename = f"{name}_handover.h"
    export.parent.mkdir(parents=True, exist_ok=True)
    if fresh:
        fmt = {"name": name, "NAME": name.upper(), "nx": NX, "np": n_p, "n": config.horizon_steps}
        (export.parent / opts.custom_update_filename).write_text(_CUSTOM_UPDATE_C.format(**fmt))
        (export.parent / opts.custom_update_header_filename).write_text(_CUSTOM_UPDATE_H.format(**fmt))
    cwd = os.getcwd()
    try:
        # The generator writes c_generated_code-relative files into the cwd.
        os.chdir(export.parent)
        if fresh:
            _quiet(lambda: at.AcadosOcpSolver.generate(ocp, json_file=str(json_file)), verbose)
            _quiet(lambda: at.AcadosOcpSolver.build(str(export), verbose=verbose), verbose)
            if not lib.is_file():
                raise AcadosUnavailable(f"acados could not compile its solver in {export} (is a C compiler installed?)")
        out = _quiet(
            lambda: at.AcadosOcpSolver(ocp, json_file=str(json_file), build=False, generate=False, verbose=verbose),
            verbose,
        )
    finally:
        os.chdir(cwd)
    return out


_CUSTOM_UPDATE_H = """#ifndef {NAME}_HANDOVER_H
#define {NAME}_HANDOVER_H
#include "acados_solver_{name}.h"
int custom_update_init_function({name}_solver_capsule* capsule);
int custom_update_function({name}_solver_capsule* capsule, double* data, int data_len);
int custom_update_terminate_function({name}_solver_capsule* capsule);
#endif
"""

# One call hands over a whole update: data = [x0 (NX), p of nodes 0..N (NP each)].
_CUSTOM_UPDATE_C = """#include "{name}_handover.h"
#include "acados_c/ocp_nlp_interface.h"

int custom_update_init_function({name}_solver_capsule* capsule) {{ return 0; }}

int custom_update_function({name}_solver_capsule* capsule, double* data, int data_len)
{{
    if (data_len != {nx} + ({n} + 1) * {np}) return 1;
    ocp_nlp_constraints_model_set(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_in, 0, "lbx", data);
    ocp_nlp_constraints_model_set(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_in, 0, "ubx", data);
    for (int i = 0; i <= {n}; i++)
        {name}_acados_update_params(capsule, i, data + {nx} + i * {np}, {np});
    return 0;
}}

int custom_update_terminate_function({name}_solver_capsule* capsule) {{ return 0; }}
"""


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("comma-deps-acados")
    except PackageNotFoundError:
        return "unknown"


def _quiet(fn, verbose: bool):
    """Run ``fn`` with the generator's and the C library's chatter on stdout
    sent to /dev/null unless ``verbose`` (it prints per configuration)."""
    if verbose:
        return fn()
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        return fn()
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


@njit
def prepare_into(x, u_prev, have_prev, dt, leaders, leader_rates, yd, obs, hp, xprev, dist, ref, geo, work, data):
    """Everything an update does before the solver, in one compiled call (as
    heliform's step kernel does it before C/GMRES): the disturbance observer,
    the trim at the follower's heading, the leaders' geometry at the nodes,
    then data = [x0, p of every node]. ``obs`` = [force gain, torque gain,
    force limit, torque limit]; ``geo`` (n_leaders, N+1, GEO)."""
    if have_prev and dt > 0.0:
        observer_step(xprev, x, u_prev, dt, obs[0], obs[1], obs[2], obs[3], hp, dist, work)
    for k in range(NX):
        xprev[k] = x[k]
        data[k] = x[k]
    reference_into(hp, x[8], dist, ref)
    leader_geometry_into(leaders, leader_rates, 0.0, hp, geo)
    n_p = (data.shape[0] - NX) // geo.shape[1]
    for i in range(geo.shape[1]):
        o = NX + i * n_p
        for k in range(GEO):
            data[o + P_GEO + k] = geo[0, i, k]
        if geo.shape[0] > 1:
            for k in range(GEO):
                data[o + P_GEO2 + k] = geo[1, i, k]
        for k in range(N_YD):
            data[o + P_YD + k] = yd[k]
        for k in range(N_REF):
            data[o + P_REF + k] = ref[k]
        for k in range(N_DIST):
            data[o + P_DIST + k] = dist[k]


def wrap(a: float) -> float:
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


class AcadosStats:
    """What one acados update did: its own total time, the solve() call timed
    from Python, the QP's status and iterations."""

    __slots__ = ("qp_iterations", "solve_call_s", "status", "time_lin_s", "time_qp_s", "time_tot_s")

    def __init__(self, time_tot_s: float, solve_call_s: float, status: int, qp_iterations: int) -> None:
        self.time_tot_s = time_tot_s
        self.time_lin_s = 0.0
        self.time_qp_s = 0.0
        self.solve_call_s = solve_call_s
        self.status = status
        self.qp_iterations = qp_iterations


class AcadosFollower:
    """An l-alpha follower controlled by acados, called the way a companion
    calls ``Controller.update``: the current state, the leader's
    forecast on the horizon grid, the control period.

    Around the solver it does what heliform's step kernel does around
    C/GMRES, in one compiled call (``prepare_into``): the same disturbance
    observer with the same gains and limits, the trim at the follower's
    heading under that disturbance, the leader's geometry at every node.
    ``interface``: 'handover' passes x0 and all stage parameters in one C call
    (the custom update compiled into the solver) and binds its ctypes handles
    once, the fastest Python route this packaging offers; 'api' uses
    ``AcadosOcpSolver.set``/``get`` per stage, as acados's examples do.
    """

    def __init__(
        self,
        params: HeliParams,
        config: ControllerConfig,
        desired: np.ndarray,
        solver: SolverConfig,
        build_dir: Path = BUILD_DIR,
        interface: str = "handover",
        scheme: int = L_ALPHA,
        leader_separation_m: float | None = None,
    ) -> None:
        if interface not in ("handover", "api"):
            raise ValueError(f"interface must be 'handover' or 'api' (got {interface!r})")
        self.params = params
        self.config = config
        self.solver_config = solver
        self.interface = interface
        self.desired = np.asarray(desired, dtype=float)
        self.scheme = scheme
        self.solver = build_solver(
            params, config, self.desired, solver, build_dir, scheme=scheme, leader_separation_m=leader_separation_m
        )
        n_p = n_params(scheme)
        self.n = config.horizon_steps
        self.hp = params.packed
        self.data = np.zeros(NX + (self.n + 1) * n_p)
        self.P = self.data[NX:].reshape(self.n + 1, n_p)
        self.geo = np.zeros((2 if scheme == L_L else 1, self.n + 1, GEO))
        self.ref = np.zeros(N_REF)
        self.dist = np.zeros(N_DIST)
        self.xprev = np.zeros(NX)
        self.have_prev = False
        self.u = params.hover_input.copy()
        self.work = np.zeros((2, NX))
        self._time = np.zeros(1)
        self.started = False
        dt = 0.01
        tc_t = config.observer_torque_time_constant_s
        # The observer's settings as the C/GMRES controller packs them; gains
        # for the period of the first update, recomputed if it changes.
        self._obs_dt = dt
        self.obs = np.array(
            [
                min(1.0, dt / config.observer_time_constant_s) if config.offset_free else 0.0,
                min(1.0, dt / tc_t) if (tc_t > 0.0 and config.offset_free) else 0.0,
                0.5 * params.mass_kg * params.gravity_mps2,
                0.5 * float(np.max(np.abs(params.limits.upper[:2]))),
            ]
        )
        self._bind()

    def _bind(self) -> None:
        s = self.solver
        lib = s.shared_lib
        name = s.model_name
        vp, dp, cp = ctypes.c_void_p, ctypes.POINTER(ctypes.c_double), ctypes.c_char_p
        self._c_handover = getattr(lib, f"{name}_acados_custom_update")
        self._c_handover.argtypes = [vp, dp, ctypes.c_int]
        self._c_handover.restype = ctypes.c_int
        self._c_solve = getattr(lib, f"{name}_acados_solve")
        self._c_solve.argtypes = [vp]
        self._c_solve.restype = ctypes.c_int
        self._c_out_get = lib.ocp_nlp_out_get
        self._c_out_get.argtypes = [vp, vp, vp, ctypes.c_int, cp, vp]
        self._c_get = lib.ocp_nlp_get
        self._c_get.argtypes = [vp, vp, cp, vp]
        self._capsule = vp(s.capsule)
        self._cfg, self._dims = vp(s.nlp_config), vp(s.nlp_dims)
        self._out, self._solver = vp(s.nlp_out), vp(s.nlp_solver)
        self._data_ptr = self.data.ctypes.data_as(dp)
        self._data_len = ctypes.c_int(self.data.size)
        self._u_ptr = vp(self.u.ctypes.data)
        self._time_ptr = vp(self._time.ctypes.data)

    def _start(self, x: np.ndarray) -> None:
        """Every node at the current state, every input at the trim: the
        initial guess C/GMRES starts from too."""
        for i in range(self.n + 1):
            self.solver.set(i, "x", x)
        for i in range(self.n):
            self.solver.set(i, "u", self.ref[:NU].copy())
        self.started = True

    def update(
        self, t: float, x: np.ndarray, leaders: np.ndarray, dt: float, leader_rates: np.ndarray
    ) -> tuple[np.ndarray, AcadosStats]:
        """The input to apply now. ``leaders``/``leader_rates``: (n_leaders,
        N+1, 12), the leaders' forecast on the horizon grid t + k dtau."""
        if dt != self._obs_dt:
            self._regain(dt)
        prepare_into(
            x,
            self.u,
            self.have_prev,
            dt,
            leaders,
            leader_rates,
            self.desired,
            self.obs,
            self.hp,
            self.xprev,
            self.dist,
            self.ref,
            self.geo,
            self.work,
            self.data,
        )
        self.have_prev = True
        if not self.started:
            self._start(x)
        if self.interface == "handover":
            self._c_handover(self._capsule, self._data_ptr, self._data_len)
            t0 = time.perf_counter()
            status = self._c_solve(self._capsule)
            t1 = time.perf_counter()
            self._c_out_get(self._cfg, self._dims, self._out, 0, b"u", self._u_ptr)
        else:
            s = self.solver
            for i in range(self.n + 1):
                s.set(i, "p", self.P[i])
            s.set(0, "lbx", self.data[:NX])
            s.set(0, "ubx", self.data[:NX])
            t0 = time.perf_counter()
            status = s.solve()
            t1 = time.perf_counter()
            self.u[:] = s.get(0, "u")
        return self.u.copy(), AcadosStats(0.0, t1 - t0, status, 0)

    def _regain(self, dt: float) -> None:
        c = self.config
        self._obs_dt = dt
        self.obs[0] = min(1.0, dt / c.observer_time_constant_s) if c.offset_free else 0.0
        tc_t = c.observer_torque_time_constant_s
        self.obs[1] = min(1.0, dt / tc_t) if (tc_t > 0.0 and c.offset_free) else 0.0

    def last_stats(self, stats: AcadosStats) -> AcadosStats:
        """Fill acados's own time and QP iterations of the last solve into
        ``stats`` (read after the timed update, not inside it)."""
        self._c_get(self._cfg, self._solver, b"time_tot", self._time_ptr)
        stats.time_tot_s = float(self._time[0])
        self._c_get(self._cfg, self._solver, b"time_lin", self._time_ptr)
        stats.time_lin_s = float(self._time[0])
        self._c_get(self._cfg, self._solver, b"time_qp", self._time_ptr)
        stats.time_qp_s = float(self._time[0])
        stats.qp_iterations = int(self.solver.get_stats("qp_iter")[-1])
        return stats
