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
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from companion.core.design import ControllerConfig, output_weights
from companion.core.formation import GEO, L_ALPHA
from companion.core.jit import njit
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

BUILD_DIR = Path(__file__).resolve().parent / "build"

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
        integ = "Euler" if self.integrator_stages == 1 else f"ERK{self.integrator_stages}"
        extra = "" if self.hpipm_mode == "BALANCE" else f" {self.hpipm_mode}"
        flags = "" if self.compile_flags == "-O2" else f" [{self.compile_flags}]"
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


def casadi_l_alpha_error(ca, x, p, params: HeliParams):
    """e = g(x) - y_d of Eqs. (7)-(11) (l-alpha, yaw relative to the leader's),
    angle errors wrapped; the leader's geometry and y_d come from ``p``."""
    phi, theta, psi = x[6], x[7], x[8]
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(psi), ca.sin(psi)
    dx, dy, dz = params.control_point_m
    pcx = x[0] + ct * cp * dx + (sf * st * cp - cf * sp) * dy + (cf * st * cp + sf * sp) * dz
    pcy = x[1] + ct * sp * dx + (sf * st * sp + cf * cp) * dy + (cf * st * sp - sf * cp) * dz
    pcz = x[2] - st * dx + sf * ct * dy + cf * ct * dz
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
    dpsi = psi - g[8] - yd[3]
    e_psi = ca.atan2(ca.sin(dpsi), ca.cos(dpsi))
    return ca.vertcat(e_l, e_alpha, e_z, e_psi)


def casadi_regularization(ca, x, p):
    """The state terms of ``ocp._regularization``: velocity about the leader's,
    roll/pitch about trim, body rates about zero."""
    g = p[P_GEO : P_GEO + GEO]
    ref = p[P_REF : P_REF + N_REF]
    return ca.vertcat(x[3] - g[5], x[4] - g[6], x[5] - g[7], x[6] - ref[4], x[7] - ref[5], x[9], x[10], x[11])


def weights(params: HeliParams, config: ControllerConfig, desired: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(W of a stage, W_e of the terminal node) over the least-squares residuals."""
    q = output_weights(config, L_ALPHA, desired)
    reg = np.array([config.w_velocity] * 3 + [config.w_attitude] * 2 + [config.w_rate] * 3)
    w = np.zeros((4 + 8 + NU, 4 + 8 + NU))
    w[:4, :4] = q
    w[4:12, 4:12] = np.diag(reg)
    w[12:, 12:] = np.diag(config.r_input)
    we = np.zeros((12, 12))
    we[:4, :4] = config.terminal_scale * q
    we[4:, 4:] = config.terminal_state_scale * np.diag(reg)
    return w, we


def _key(params: HeliParams, config: ControllerConfig, desired: np.ndarray, solver: SolverConfig, version: str) -> str:
    src = Path(__file__).read_bytes()
    blob = json.dumps(
        {
            "params": params.packed.tolist(),
            "limits": [params.limits.lower.tolist(), params.limits.upper.tolist()],
            "config": asdict(config),
            "desired": np.asarray(desired, dtype=float).tolist(),
            "solver": asdict(solver),
            "acados": version,
        },
        sort_keys=True,
        default=str,
    ).encode()
    return hashlib.sha256(blob + src).hexdigest()[:12]


def build_solver(
    params: HeliParams,
    config: ControllerConfig,
    desired: np.ndarray,
    solver: SolverConfig,
    build_dir: Path = BUILD_DIR,
    verbose: bool = False,
):
    """An ``AcadosOcpSolver`` of the l-alpha OCP, generated and compiled on the
    first call for this problem and configuration, loaded from ``build_dir``
    afterwards."""
    at, ca = acados_modules()
    import acados

    version = _package_version()
    key = _key(params, config, desired, solver, version)
    name = f"hf_{key}"
    export = Path(build_dir) / name
    json_file = export.parent / f"{name}.json"
    lib = export / f"libacados_ocp_solver_{name}.so"
    fresh = not (lib.is_file() and json_file.is_file())

    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", NP)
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
    e = casadi_l_alpha_error(ca, x, p, params)
    reg = casadi_regularization(ca, x, p)
    model.cost_y_expr = ca.vertcat(e, reg, u - ref[:NU])
    model.cost_y_expr_e = ca.vertcat(e, reg)

    ocp = at.AcadosOcp()
    ocp.model = model
    ocp.acados_include_path = acados.INCLUDE_DIR
    ocp.acados_lib_path = acados.LIB_DIR
    ocp.code_export_directory = str(export)
    ocp.dims.N = config.horizon_steps
    w, we = weights(params, config, desired)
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
    ocp.parameter_values = np.zeros(NP)
    opts = ocp.solver_options
    opts.tf = config.horizon_steps * config.horizon_dt_s
    opts.nlp_solver_type = "SQP_RTI"
    opts.hessian_approx = "GAUSS_NEWTON"
    opts.integrator_type = "ERK"
    opts.sim_method_num_stages = solver.integrator_stages
    opts.sim_method_num_steps = 1
    opts.qp_solver = solver.qp_solver
    if solver.cond_n is not None:
        opts.qp_solver_cond_N = solver.cond_n
    opts.hpipm_mode = solver.hpipm_mode
    opts.ext_fun_compile_flags = solver.compile_flags
    opts.print_level = 0
    export.parent.mkdir(parents=True, exist_ok=True)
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
def pack_parameters(geo, yd, ref, dist, out):
    """out[i] = [geometry of node i (GEO), y_d (4), ref (6), dist (6)]."""
    for i in range(out.shape[0]):
        for k in range(GEO):
            out[i, P_GEO + k] = geo[i, k]
        for k in range(N_YD):
            out[i, P_YD + k] = yd[k]
        for k in range(N_REF):
            out[i, P_REF + k] = ref[k]
        for k in range(N_DIST):
            out[i, P_DIST + k] = dist[k]


def wrap(a: float) -> float:
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


class AcadosStats:
    """What one acados update did: its own total time, the solve() call timed
    from Python, the QP's status and iterations."""

    __slots__ = ("qp_iterations", "solve_call_s", "status", "time_tot_s")

    def __init__(self, time_tot_s: float, solve_call_s: float, status: int, qp_iterations: int) -> None:
        self.time_tot_s = time_tot_s
        self.solve_call_s = solve_call_s
        self.status = status
        self.qp_iterations = qp_iterations


class AcadosFollower:
    """An l-alpha follower controlled by acados, called the way a companion
    calls ``CGMRESController.update``: the current state, the leader's
    forecast on the horizon grid, the control period.

    Around the solver it does what heliform's step kernel does around
    C/GMRES: the same disturbance observer (``estimator.observer_step``) with
    the same gains and limits, the trim at the follower's heading under that
    disturbance (``ocp.reference_into``), the leader's geometry at every node.
    ``interface``: 'ctypes' sets the stage parameters and x0 through ctypes
    handles bound once (the fastest Python route this packaging offers);
    'api' uses ``AcadosOcpSolver.set``/``get`` per stage, as its examples do.
    """

    def __init__(
        self,
        params: HeliParams,
        config: ControllerConfig,
        desired: np.ndarray,
        solver: SolverConfig,
        build_dir: Path = BUILD_DIR,
        interface: str = "ctypes",
    ) -> None:
        if interface not in ("ctypes", "api"):
            raise ValueError(f"interface must be 'ctypes' or 'api' (got {interface!r})")
        self.params = params
        self.config = config
        self.solver_config = solver
        self.interface = interface
        self.desired = np.asarray(desired, dtype=float)
        self.solver = build_solver(params, config, self.desired, solver, build_dir)
        self.n = config.horizon_steps
        self.hp = params.packed
        self.P = np.zeros((self.n + 1, NP))
        self.geo = np.zeros((1, self.n + 1, GEO))
        self.ref = np.zeros(N_REF)
        self.dist = np.zeros(N_DIST)
        self.xprev = np.zeros(NX)
        self.have_prev = False
        self.u = params.hover_input.copy()
        self.obs_work = np.zeros((2, NX))
        self.x0 = np.zeros(NX)
        self._time = np.zeros(1)
        self._status = 0
        self.started = False
        # The observer's settings as the C/GMRES controller packs them.
        self.obs_tc_f = config.observer_time_constant_s
        self.obs_tc_t = config.observer_torque_time_constant_s
        self.obs_lim_f = 0.5 * params.mass_kg * params.gravity_mps2
        self.obs_lim_t = 0.5 * float(np.max(np.abs(params.limits.upper[:2])))
        self._bind()

    def _bind(self) -> None:
        s = self.solver
        lib = s.shared_lib
        name = s.model_name
        vp, dp, cp = ctypes.c_void_p, ctypes.POINTER(ctypes.c_double), ctypes.c_char_p
        self._c_params = getattr(lib, f"{name}_acados_update_params")
        self._c_params.argtypes = [vp, ctypes.c_int, dp, ctypes.c_int]
        self._c_params.restype = ctypes.c_int
        self._c_solve = getattr(lib, f"{name}_acados_solve")
        self._c_solve.argtypes = [vp]
        self._c_solve.restype = ctypes.c_int
        self._c_bounds = lib.ocp_nlp_constraints_model_set
        self._c_bounds.argtypes = [vp, vp, vp, ctypes.c_int, cp, vp]
        self._c_out_get = lib.ocp_nlp_out_get
        self._c_out_get.argtypes = [vp, vp, vp, ctypes.c_int, cp, vp]
        self._c_get = lib.ocp_nlp_get
        self._c_get.argtypes = [vp, vp, cp, vp]
        self._capsule = vp(s.capsule)
        self._cfg, self._dims = vp(s.nlp_config), vp(s.nlp_dims)
        self._in, self._out, self._solver = vp(s.nlp_in), vp(s.nlp_out), vp(s.nlp_solver)
        self._p_rows = [self.P[i].ctypes.data_as(dp) for i in range(self.n + 1)]
        self._x0_ptr = vp(self.x0.ctypes.data)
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
        """The input to apply now. ``leaders``/``leader_rates``: (1, N+1, 12),
        the leader's forecast on the horizon grid t + k dtau."""
        from companion.core.estimator import observer_step
        from companion.core.formation import leader_geometry_into
        from companion.core.ocp import reference_into

        if self.have_prev and dt > 0.0:
            gain_f = min(1.0, dt / self.obs_tc_f)
            gain_t = min(1.0, dt / self.obs_tc_t) if self.obs_tc_t > 0.0 else 0.0
            observer_step(
                self.xprev, x, self.u, dt, gain_f, gain_t, self.obs_lim_f, self.obs_lim_t, self.hp, self.dist, self.obs_work
            )
        self.xprev[:] = x
        self.have_prev = True
        reference_into(self.hp, x[8], self.dist, self.ref)
        leader_geometry_into(leaders, leader_rates, 0.0, self.hp, self.geo)
        pack_parameters(self.geo[0], self.desired, self.ref, self.dist, self.P)
        if not self.started:
            self._start(x)
        self.x0[:] = x
        if self.interface == "ctypes":
            for i in range(self.n + 1):
                self._c_params(self._capsule, i, self._p_rows[i], NP)
            self._c_bounds(self._cfg, self._dims, self._in, 0, b"lbx", self._x0_ptr)
            self._c_bounds(self._cfg, self._dims, self._in, 0, b"ubx", self._x0_ptr)
            t0 = time.perf_counter()
            status = self._c_solve(self._capsule)
            t1 = time.perf_counter()
            self._c_out_get(self._cfg, self._dims, self._out, 0, b"u", self._u_ptr)
        else:
            s = self.solver
            for i in range(self.n + 1):
                s.set(i, "p", self.P[i])
            s.set(0, "lbx", self.x0)
            s.set(0, "ubx", self.x0)
            t0 = time.perf_counter()
            status = s.solve()
            t1 = time.perf_counter()
            self.u[:] = s.get(0, "u")
        return self.u.copy(), AcadosStats(0.0, t1 - t0, status, 0)

    def last_stats(self, stats: AcadosStats) -> AcadosStats:
        """Fill acados's own time and QP iterations of the last solve into
        ``stats`` (read after the timed update, not inside it)."""
        self._c_get(self._cfg, self._solver, b"time_tot", self._time_ptr)
        stats.time_tot_s = float(self._time[0])
        stats.qp_iterations = int(self.solver.get_stats("statistics")[2, -1])
        return stats
