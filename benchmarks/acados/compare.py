"""heliform's C/GMRES against acados's SQP-RTI on the same formation OCP.

``python -m benchmarks.acados.compare [--json PATH]``

One l-alpha follower starts 1 m and 30 deg off its slot 3 m behind a leader
(hovering, or flying a straight line at 1 m/s), as in ``heliform-companion
bench``. Every controller flies its own copy of that follower in closed
loop, the plant being heliform's RK4 (``sim_backend.plant.transition``, 2 ms
steps, control at 100 Hz), against the same leader. The controllers advance
in turns of a few control periods each, in a rotating order, so that the
machine's drift hits all of them alike.

Two times per update, for both:

* the solver alone: heliform's compiled step kernel as Python calls it, and
  acados's own ``time_tot`` (its solve() call timed from Python is beside it);
* the whole update as a companion calls it: the leader's constant-velocity
  forecast, the Python side, the disturbance observer, the trim, and for
  acados the stage parameters and x0 handed over.

The closed-loop formation error is the distance of the follower's control
point from its slot in the leader's frame (Eqs. 8-9), RMS and max after
``--settle`` seconds, and the time after which it stays below 5 cm.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from companion.core.design import ControllerConfig, make_controller
from companion.core.dynamics import hover_trim
from companion.core.formation import L_ALPHA, L_L, formation_output, leader_geometry
from companion.core.params import HeliParams
from companion.core.prediction import constant_velocity_forecast

DESIRED = np.array([3.0, math.pi, 0.0, 0.0])  # l [m], alpha [rad], z [m], yaw relative [rad]
# l-l: 3 m from both leaders (3 m apart), level with them (beta = 90 deg).
DESIRED_LL = np.array([3.0, 3.0, math.pi / 2, 0.0])
LEADER_SEPARATION_M = 3.0
SCHEMES = {"l-alpha": L_ALPHA, "l-l": L_L}
SCENARIOS = ("hover", "line")
LINE_SPEED_MPS = 1.0
SETTLED_M = 0.05
NAME_WIDTH = 56
# Errors closer than this are equal: a tenth of a millimetre is far below
# what a formation of model helicopters can hold or measure.
ERROR_EQUAL_M = 1e-4
# Table I's count for l-alpha at k_max = 2, N_t = 20 (Saffarian & Fahimi).
TABLE_I_L_ALPHA_K2_N20 = 82339


def solver_grid(available: tuple[str, ...], horizon_steps: int) -> list:
    """Every acados configuration tried: each QP solver this build has, partial
    condensing at a few horizons, explicit Euler (heliform's Eq. 18) and ERK
    with 2 and 4 stages."""
    from benchmarks.acados.formation_ocp import NATIVE_FLAGS, SolverConfig

    qps: list[tuple[str, int | None]] = []
    for qp in available:
        if qp == "PARTIAL_CONDENSING_HPIPM":
            for n in sorted({2, 5, 10, horizon_steps}):
                if n <= horizon_steps:
                    qps.append((qp, n))
        else:
            qps.append((qp, None))
    grid = [SolverConfig(qp_solver=qp, cond_n=n, integrator_stages=s) for s in (1, 2, 4) for qp, n in qps]
    # Around the usual winners: HPIPM's faster modes, its warm start, the
    # Euler step written out as discrete dynamics, and the generated
    # functions compiled as heliform's kernels are (native, fast math).
    for qp, n in (("FULL_CONDENSING_HPIPM", None), ("PARTIAL_CONDENSING_HPIPM", 5)):
        if qp not in available:
            continue
        grid += [
            SolverConfig(qp_solver=qp, cond_n=n, hpipm_mode="SPEED"),
            SolverConfig(qp_solver=qp, cond_n=n, hpipm_mode="SPEED_ABS"),
            SolverConfig(qp_solver=qp, cond_n=n, qp_warm_start=1),
            SolverConfig(qp_solver=qp, cond_n=n, integrator="DISCRETE"),
            SolverConfig(qp_solver=qp, cond_n=n, compile_flags=NATIVE_FLAGS),
            SolverConfig(
                qp_solver=qp, cond_n=n, hpipm_mode="SPEED_ABS", integrator="DISCRETE", compile_flags=NATIVE_FLAGS
            ),
        ]
    return grid


def short_grid(available: tuple[str, ...]) -> list:
    """The defaults per QP solver with explicit Euler, and the two fastest
    configurations of the full grid (for ``--quick`` and for l-l)."""
    from benchmarks.acados.formation_ocp import NATIVE_FLAGS, SolverConfig

    grid = [SolverConfig(qp_solver=qp, cond_n=5 if qp.startswith("PARTIAL") else None) for qp in available]
    for qp, n in (("FULL_CONDENSING_HPIPM", None), ("PARTIAL_CONDENSING_HPIPM", 5)):
        if qp in available:
            grid.append(
                SolverConfig(
                    qp_solver=qp, cond_n=n, hpipm_mode="SPEED_ABS", integrator="DISCRETE", compile_flags=NATIVE_FLAGS
                )
            )
    return grid


def leader_state(scenario: str, trim: np.ndarray, t: float) -> np.ndarray:
    """The leader at time t: hovering at its trim, or flying north at 1 m/s
    with its hover attitude (a kinematic leader, identical for every lane)."""
    x = trim.copy()
    if scenario == "line":
        x[0] += LINE_SPEED_MPS * t
        x[3] = LINE_SPEED_MPS
    return x


def leader_states(scheme: int, scenario: str, trim: np.ndarray, t: float) -> np.ndarray:
    """(n_leaders, 12): for l-l a second leader 3 m east of the first, flying with it."""
    first = leader_state(scenario, trim, t)
    if scheme != L_L:
        return first[None]
    second = first.copy()
    second[1] += LEADER_SEPARATION_M
    return np.stack([first, second])


def desired_outputs(scheme: int) -> np.ndarray:
    return DESIRED_LL if scheme == L_L else DESIRED


def follower_start(trim: np.ndarray, scheme: int = L_ALPHA) -> np.ndarray:
    """1 m and 30 deg off the slot (the starts of ``heliform-companion bench``)."""
    x = trim.copy()
    if scheme == L_L:
        x[0], x[1] = -3.0 * math.sqrt(3.0) / 2.0 + 0.7071, 1.5 + 0.7071
    else:
        x[0], x[1] = -3.0 + 0.7071, 0.7071
    x[8] = math.radians(30)
    return x


def slot_distance_m(y: np.ndarray, desired: np.ndarray) -> float:
    """|p12 - p12_d| from the l-alpha outputs: the follower's control point
    against its slot, both in the leader's frame f (Eqs. 8-9)."""
    dx = y[0] * math.cos(y[1]) - desired[0] * math.cos(desired[1])
    dy = y[0] * math.sin(y[1]) - desired[0] * math.sin(desired[1])
    return math.sqrt(dx * dx + dy * dy + (y[2] - desired[2]) ** 2)


def _l_l_point(geo: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The point at distances y[0], y[1] from the leaders' control points and
    at angle y[2] about their axis (Eqs. 13-16 inverted)."""
    g1, g2 = geo[0, :3], geo[1, :3]
    c = g2 - g1
    l12 = float(np.linalg.norm(c))
    c = c / l12
    n = np.array([-c[1], c[0], 0.0])
    n /= np.linalg.norm(n)
    m = np.cross(c, n)
    along = (y[0] ** 2 - y[1] ** 2 + l12**2) / (2.0 * l12)
    rho = math.sqrt(max(y[0] ** 2 - along**2, 0.0))
    return g1 + along * c + rho * (math.cos(y[2]) * m + math.sin(y[2]) * n)


def slot_distance_l_l_m(y: np.ndarray, desired: np.ndarray, geo: np.ndarray) -> float:
    """The follower's control point against its l-l slot, both rebuilt from
    the outputs and the leaders' control points."""
    return float(np.linalg.norm(_l_l_point(geo, y) - _l_l_point(geo, desired)))


class _KernelTimer:
    """Times heliform's compiled step kernel as ``Controller.update`` calls
    it: the controller module's name for it is wrapped for the run and
    restored after."""

    def __init__(self) -> None:
        import companion.core.cgmres.controller as nmpc

        self._nmpc = nmpc
        self._kernel = nmpc._step
        self.last_s = 0.0

    def __enter__(self) -> _KernelTimer:
        kernel = self._kernel
        clock = time.perf_counter

        def timed(*args):
            t0 = clock()
            out = kernel(*args)
            self.last_s = clock() - t0
            return out

        self._nmpc._step = timed
        return self

    def __exit__(self, *exc: object) -> None:
        self._nmpc._step = self._kernel


@dataclass
class Lane:
    """One controller flying its own follower."""

    name: str
    kind: str  # "heliform" or "acados"
    controller: object
    x: np.ndarray
    settings: dict
    t: float = 0.0
    solver_us: list = field(default_factory=list)
    call_us: list = field(default_factory=list)  # acados: solve() timed from Python
    whole_us: list = field(default_factory=list)
    error_m: list = field(default_factory=list)
    yaw_error_rad: list = field(default_factory=list)
    failures: int = 0
    qp_iterations: list = field(default_factory=list)
    lin_us: list = field(default_factory=list)  # acados: linearization (integrator and cost derivatives)
    qp_us: list = field(default_factory=list)  # acados: the QP (condensing and solver)


def _step(lane: Lane, params: HeliParams, scenario: str, trim: np.ndarray, dt: float, timer: _KernelTimer) -> None:
    from sim_backend.plant import transition

    ctl = lane.controller
    cfg = lane.settings["config"]
    scheme = lane.settings["scheme"]
    leader = leader_states(scheme, scenario, trim, lane.t)
    t0 = time.perf_counter()
    nodes, rates = constant_velocity_forecast(leader, cfg.horizon_steps, cfg.horizon_dt_s)
    u, st = ctl.update(lane.t, lane.x, nodes, dt, leader_rates=rates)
    t1 = time.perf_counter()
    lane.whole_us.append((t1 - t0) * 1e6)
    if lane.kind == "heliform":
        lane.solver_us.append(timer.last_s * 1e6)
        lane.call_us.append(timer.last_s * 1e6)
        lane.failures += 0 if st.ok else 1
    else:
        ctl.last_stats(st)
        lane.solver_us.append(st.time_tot_s * 1e6)
        lane.call_us.append(st.solve_call_s * 1e6)
        lane.qp_iterations.append(st.qp_iterations)
        lane.lin_us.append(st.time_lin_s * 1e6)
        lane.qp_us.append(st.time_qp_s * 1e6)
        lane.failures += 0 if st.status == 0 else 1
    lane.x = transition(lane.x, u, params, dt)
    lane.t += dt
    leaders = leader_states(scheme, scenario, trim, lane.t)
    y, _ = formation_output(scheme, lane.x, leaders, params, True)
    desired = desired_outputs(scheme)
    if scheme == L_L:
        lane.error_m.append(slot_distance_l_l_m(y, desired, leader_geometry(leaders, params)))
    else:
        lane.error_m.append(slot_distance_m(y, desired))
    lane.yaw_error_rad.append(math.remainder(y[3] - desired[3], 2.0 * math.pi))


def _summary(lane: Lane, dt: float, settle_s: float) -> dict:
    err = np.asarray(lane.error_m)
    t = np.arange(1, err.size + 1) * dt
    after = t >= settle_s
    above = np.nonzero(err > SETTLED_M)[0]
    settled = 0.0 if above.size == 0 else (float(t[above[-1]]) if above[-1] + 1 < err.size else math.inf)
    # The first update is the start (C/GMRES: Newton on a zero-length horizon): reported apart.
    solver, call, whole = (np.asarray(v[1:]) for v in (lane.solver_us, lane.call_us, lane.whole_us))
    finite = np.all(np.isfinite(err))
    return {
        "name": lane.name,
        "kind": lane.kind,
        "settings": {k: (asdict(v) if hasattr(v, "__dataclass_fields__") else v) for k, v in lane.settings.items()},
        "solver_median_us": float(np.median(solver)),
        "solver_p99_us": float(np.percentile(solver, 99)),
        "call_median_us": float(np.median(call)),
        "whole_median_us": float(np.median(whole)),
        "whole_p99_us": float(np.percentile(whole, 99)),
        "first_update_us": float(lane.whole_us[0]),
        "rms_error_m": float(np.sqrt(np.mean(err[after] ** 2))) if finite else math.inf,
        "max_error_m": float(np.max(err[after])) if finite else math.inf,
        "final_error_m": float(err[-1]),
        "max_yaw_error_deg": float(np.degrees(np.max(np.abs(lane.yaw_error_rad)[after]))),
        "rms_error_whole_flight_m": float(np.sqrt(np.mean(err**2))) if finite else math.inf,
        "settle_time_s": settled,
        "failures": lane.failures,
        "qp_iterations_median": float(np.median(lane.qp_iterations[1:])) if lane.qp_iterations else None,
        "acados_lin_median_us": float(np.median(lane.lin_us[1:])) if lane.lin_us else None,
        "acados_qp_median_us": float(np.median(lane.qp_us[1:])) if lane.qp_us else None,
    }


def run(
    scenario: str = "hover",
    duration_s: float = 20.0,
    settle_s: float = 10.0,
    block: int = 10,
    configs: list | None = None,
    heliform_k_max: tuple[int, ...] | None = None,
    api_lane: bool = True,
    dt: float = 0.01,
    build_dir: Path | None = None,
    progress: bool = False,
    scheme: str = "l-alpha",
) -> dict:
    """Fly every lane for ``duration_s`` and summarize; see the module docstring."""
    from benchmarks.acados.formation_ocp import BUILD_DIR, AcadosFollower, _package_version, available_qp_solvers
    from companion.config.loader import load_heli_params

    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of {SCENARIOS}")
    if scheme not in SCHEMES:
        raise ValueError(f"unknown scheme {scheme!r}; expected one of {tuple(SCHEMES)}")
    sid = SCHEMES[scheme]
    desired = desired_outputs(sid)
    sep = LEADER_SEPARATION_M if sid == L_L else None
    params = load_heli_params()
    base = ControllerConfig()
    trim = hover_trim(params).state
    available = available_qp_solvers()
    if configs is None:
        configs = solver_grid(available, base.horizon_steps)
    lanes: list[Lane] = []
    # The shipped default and one iteration fewer, unless told.
    for k in heliform_k_max or (base.k_max, base.k_max - 1):
        cfg = replace(base, k_max=k)
        ctl = make_controller(params, cfg, sid, desired, sep)
        name = f"heliform C/GMRES k_max={k}" + (" (default)" if k == base.k_max else "")
        lanes.append(Lane(name, "heliform", ctl, follower_start(trim, sid), {"config": cfg, "scheme": sid}))
    t_build = time.perf_counter()
    pairs = [(sc, "handover") for sc in configs] + ([(configs[0], "api")] if api_lane and configs else [])
    for sc, interface in pairs:
        if progress:
            print(f"  acados {sc.label} ({interface}) ...", file=sys.stderr, flush=True)
        ctl = AcadosFollower(
            params, base, desired, sc, build_dir or BUILD_DIR, interface=interface, scheme=sid, leader_separation_m=sep
        )
        name = f"acados {sc.label}" + ("" if interface == "handover" else " [Python API]")
        settings = {"config": base, "solver": sc, "interface": interface, "scheme": sid}
        lanes.append(Lane(name, "acados", ctl, follower_start(trim, sid), settings))
    build_s = time.perf_counter() - t_build
    steps = round(duration_s / dt)
    t0 = time.perf_counter()
    with _KernelTimer() as timer:
        n_blocks = math.ceil(steps / block)
        for b in range(n_blocks):
            shift = b % len(lanes)
            order = lanes[shift:] + lanes[:shift]
            for lane in order:
                for _ in range(min(block, steps - b * block)):
                    _step(lane, params, scenario, trim, dt, timer)
    wall_s = time.perf_counter() - t0
    rows = [_summary(lane, dt, settle_s) for lane in lanes]
    return {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
        "acados_package": f"comma-deps-acados {_package_version()}",
        "qp_solvers_in_build": list(available),
        "scheme": scheme,
        "scenario": scenario,
        "duration_s": duration_s,
        "settle_s": settle_s,
        "block_periods": block,
        "control_period_s": dt,
        "horizon": {"steps": base.horizon_steps, "dtau_s": base.horizon_dt_s},
        "acados_build_or_load_s": build_s,
        "wall_s": wall_s,
        "table_i_flops_l_alpha_k2_n20": TABLE_I_L_ALPHA_K2_N20,
        "rows": rows,
        "verdict": verdict(rows),
    }


def verdict(rows: list[dict]) -> dict:
    """heliform's default against acados's fastest converged configuration,
    by the whole update and by the solver alone."""
    hf = next(r for r in rows if r["kind"] == "heliform")
    ok = [r for r in rows if r["kind"] == "acados" and math.isfinite(r["rms_error_m"]) and r["failures"] == 0]
    if not ok:
        return {"heliform": hf["name"], "acados_fastest": None}
    fastest_whole = min(ok, key=lambda r: r["whole_median_us"])
    fastest_solver = min(ok, key=lambda r: r["solver_median_us"])
    return {
        "heliform": hf["name"],
        "acados_fastest_whole": fastest_whole["name"],
        "acados_fastest_solver": fastest_solver["name"],
        "speedup_whole_update": fastest_whole["whole_median_us"] / hf["whole_median_us"],
        "speedup_solver_alone": fastest_solver["solver_median_us"] / hf["solver_median_us"],
        "heliform_rms_error_m": hf["rms_error_m"],
        "acados_rms_error_m": fastest_whole["rms_error_m"],
        "error_equal_or_better": hf["rms_error_m"] <= fastest_whole["rms_error_m"] + ERROR_EQUAL_M,
    }


def format_table(result: dict) -> str:
    head = (
        f"{'controller':{NAME_WIDTH}} {'solver us':>9} {'p99':>7} {'call us':>8} {'whole us':>9} {'p99':>7} "
        f"{'RMS m':>8} {'max m':>8} {'yaw deg':>7} {'settle s':>8} {'QP it':>5} {'fail':>4}"
    )
    lines = [
        f"heliform C/GMRES vs acados SQP-RTI ({result['acados_package']}), {result['scheme']}, "
        f"N = {result['horizon']['steps']}, "
        f"dtau = {result['horizon']['dtau_s']} s, leader: {result['scenario']}; {result['duration_s']:g} s flights, "
        f"errors after {result['settle_s']:g} s",
        f"Python {result['python']}, {result['machine']}; lanes interleaved every {result['block_periods']} periods",
        head,
        "-" * len(head),
    ]
    for r in result["rows"]:
        qp = "" if r["qp_iterations_median"] is None else f"{r['qp_iterations_median']:.0f}"
        lines.append(
            f"{r['name']:{NAME_WIDTH}} {r['solver_median_us']:9.1f} {r['solver_p99_us']:7.1f} "
            f"{r['call_median_us']:8.1f} "
            f"{r['whole_median_us']:9.1f} {r['whole_p99_us']:7.1f} {r['rms_error_m']:8.1e} {r['max_error_m']:8.1e} "
            f"{r['max_yaw_error_deg']:7.3f} {r['settle_time_s']:8.2f} {qp:>5} {r['failures']:4d}"
        )
    v = result["verdict"]
    if v.get("acados_fastest_whole"):
        lines += [
            "",
            f"whole update: {v['acados_fastest_whole']} / {v['heliform']} = {v['speedup_whole_update']:.1f}x",
            f"solver alone: {v['acados_fastest_solver']} / {v['heliform']} = {v['speedup_solver_alone']:.1f}x",
            f"closed-loop RMS error after settling: heliform {v['heliform_rms_error_m']:.2e} m, "
            f"acados {v['acados_rms_error_m']:.2e} m "
            f"({'equal (within 0.1 mm) or better' if v['error_equal_or_better'] else 'worse'})",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.acados.compare", description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="PATH", help="also write the result as JSON to PATH")
    parser.add_argument("--scenario", choices=(*SCENARIOS, "all"), default="all", help="the leader (default: all)")
    parser.add_argument(
        "--scheme",
        choices=(*SCHEMES, "all"),
        default="all",
        help="the formation outputs (default: all; l-l with the short grid of --quick)",
    )
    parser.add_argument("--duration", type=float, default=20.0, metavar="S", help="simulated seconds (default 20)")
    parser.add_argument("--settle", type=float, default=10.0, metavar="S", help="errors after S seconds (default 10)")
    parser.add_argument("--block", type=int, default=10, metavar="K", help="periods per turn of a lane (default 10)")
    parser.add_argument(
        "--quick", action="store_true", help="acados's defaults per QP solver and its two fastest configurations"
    )
    parser.add_argument(
        "--no-python-api",
        action="store_true",
        help="leave out the lane that runs the first configuration through AcadosOcpSolver.set/get",
    )
    args = parser.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration >= 0.1):
        parser.error(f"--duration must be >= 0.1 s (got {args.duration})")
    if not (0.0 <= args.settle < args.duration):
        parser.error(f"--settle must be in [0, duration) (got {args.settle})")
    if args.block < 1:
        parser.error(f"--block must be >= 1 (got {args.block})")
    from benchmarks.acados.formation_ocp import AcadosUnavailable, available_qp_solvers

    try:
        short = short_grid(available_qp_solvers())
        results = []
        for scheme in SCHEMES if args.scheme == "all" else (args.scheme,):
            configs = short if (args.quick or scheme == "l-l") else None
            for scenario in SCENARIOS if args.scenario == "all" else (args.scenario,):
                result = run(
                    scenario,
                    args.duration,
                    args.settle,
                    args.block,
                    configs,
                    api_lane=not args.no_python_api,
                    progress=True,
                    scheme=scheme,
                )
                print(format_table(result))
                print()
                results.append(result)
    except AcadosUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
