"""The controller's cost per update, measured.

    python benchmarks/controller.py [--json] [--duration S] [--method M]

For each scheme (l-alpha, l-l), each (k_max, N_t) cell of the paper's
Table I and the shipped default (the default scenario's controller), and
each method (C/GMRES, the Newton baseline) it flies the same closed loop in
process (``sim_backend.inprocess``: the SITL's World, a follower 1 m and
30 deg off its slot behind leaders on their hover-hold, RK4 plant at 2 ms,
control at 100 Hz) and times every
``update`` call, C/GMRES flying and the others shadowing it at the same
states in the same control period (a fair ratio on a noisy machine):
median and p99 over the whole flight after the first
update (the start: Newton on the first horizon), which is reported apart,
as is the time to compile (cold cache) or load (warm cache) the kernels.
``|F| after`` is the median of |F(t+dt, x(t+dt), U(t+dt))|, the residual an
update leaves at the next state. Beside it, the FLOPs of Eqs. (30)-(31) and
the paper's Table I, which do not agree (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

# Run as a script from a checkout: its packages, whether installed or not.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from companion.core.design import ControllerConfig
from companion.core.dynamics import hover_trim
from companion.core.formation import L_ALPHA, L_L
from companion.core.jit import backend
from companion.core.params import HeliParams
from companion.mav.protocol import Role

PROG = "python benchmarks/controller.py"

CELLS = ((2, 5), (2, 20), (5, 5), (5, 20))  # (k_max, N_t) of Table I
TABLE_I = {
    ("l-alpha", 2, 5): 20629,
    ("l-alpha", 2, 20): 82339,
    ("l-alpha", 5, 5): 21676,
    ("l-alpha", 5, 20): 86086,
    ("l-l", 2, 5): 23319,
    ("l-l", 2, 20): 93099,
    ("l-l", 5, 5): 24366,
    ("l-l", 5, 20): 96846,
}


def flops_eq30_31(scheme: str, k_max: int, n_t: int) -> int:
    """OP of Eq. (30) (l-alpha) or Eq. (31) (l-l), exactly as printed."""
    a, b = (6063, 4006) if scheme == "l-alpha" else (6879, 4544)
    gm = sum(6 * k * k + 60 * n_t * k + 7 * k for k in range(1, k_max + 1))
    return a * n_t + b * k_max * n_t + 21 * k_max + 32 + gm


@dataclass
class Row:
    scheme: str
    k_max: int
    n_t: int
    method: str
    median_us: float
    p99_us: float
    p99_over_median: float
    max_us: float
    first_update_ms: float
    f_after_median: float
    final_error_m: float
    newton_iterations_median: float
    newton_iterations_max: float
    flops_eq: int
    flops_table_i: int | None  # None: a cell Table I does not have (the shipped default)
    time_vs_cgmres_same_flight: float


def shipped_cell() -> tuple[int, int]:
    """(k_max, N_t) of the controller the default flight flies."""
    from companion.config.scenario import load_scenario

    c = load_scenario().controller
    return c.k_max, c.horizon_steps


def _scenario(params: HeliParams, scheme: str):
    """Leaders hovering 10 m up; the follower 1 m and 30 deg off its slot."""
    from sim_backend.inprocess import Vehicle

    trim = hover_trim(params).state
    trim[2] = -10.0
    lead1 = trim.copy()
    if scheme == "l-alpha":
        x = trim.copy()
        x[0], x[1], x[8] = -3.0 + 0.7071, 0.7071, math.radians(30)
        return [
            Vehicle(params, params, lead1),
            Vehicle(params, params, x, Role(L_ALPHA, (1,), (3.0, math.pi, 0.0, 0.0))),
        ]
    lead2 = trim.copy()
    lead2[1] = 3.0
    x = trim.copy()
    x[0], x[1], x[8] = -3.0 * math.sqrt(3) / 2 + 0.7071, 1.5 + 0.7071, math.radians(30)
    return [
        Vehicle(params, params, lead1),
        Vehicle(params, params, lead2),
        Vehicle(params, params, x, Role(L_L, (1, 2), (3.0, 3.0, math.pi / 2, 0.0))),
    ]


METHODS = {
    "cgmres": ("cgmres", {}),
    "newton": ("newton", {}),
    # The paper's iterative method had no preconditioner: the same Newton
    # without ours, for context.
    "newton-plain": ("newton", {"precondition": False}),
}


def run_cells(
    params: HeliParams,
    base: ControllerConfig,
    scheme: str,
    k_max: int,
    n_t: int,
    methods: tuple[str, ...],
    duration_s: float,
) -> list[Row]:
    """Two flights flown by C/GMRES. In the first it runs alone: its times.
    In the second the other methods shadow it, solving the same problem at
    the same states in the same period, so a noisy machine slows all of them
    alike: their times, and every ratio. (Shadowing costs C/GMRES its warm
    caches, so its own times come from the solo flight. The shadows estimate
    no disturbance: they never see their input applied; the plant is nominal.)"""
    from sim_backend.inprocess import fly

    config = replace(base, k_max=k_max, horizon_steps=n_t)
    shadows = {
        m: (METHODS[m][0], replace(config, offset_free=False, **METHODS[m][1])) for m in methods if m != "cgmres"
    }
    solo = fly(_scenario(params, scheme), duration_s, config, method="cgmres")
    log = fly(_scenario(params, scheme), duration_s, config, method="cgmres", shadows=shadows)
    err = solo.error[-1, -1]
    pos = float(np.hypot(err[0], err[2] if scheme == "l-alpha" else err[1]))
    series = {"cgmres": (solo.solve_time_s, solo.f_norm, solo.stats), **log.shadows}
    shadowed_cgmres = float(np.median(log.solve_time_s[1:, -1]))
    rows = []
    for method in methods:
        solve, norms, stats = series[method]
        times = solve[:, -1] * 1e6
        steady = times[1:]
        kind = METHODS[method][0]
        # C/GMRES reports |F| before its step: the next update's value is the
        # residual this one left. Newton reports it after its solve.
        f_after = norms[1:, -1] if kind == "cgmres" else norms[:, -1]
        its = [st.newton_iterations for (_, i, st) in stats if i == len(log.x[0]) - 1]
        med = float(np.median(steady))
        p99 = float(np.percentile(steady, 99))
        ratio = 1.0 if kind == "cgmres" else float(np.median(solve[1:, -1])) / shadowed_cgmres
        rows.append(
            Row(
                scheme=scheme,
                k_max=k_max,
                n_t=n_t,
                method=method,
                median_us=med,
                p99_us=p99,
                p99_over_median=p99 / med,
                max_us=float(np.max(steady)),
                first_update_ms=float(times[0] / 1e3),
                f_after_median=float(np.median(f_after)),
                final_error_m=pos,
                newton_iterations_median=float(np.median(its[1:])) if kind == "newton" else 0.0,
                newton_iterations_max=float(np.max(its[1:])) if kind == "newton" else 0.0,
                flops_eq=flops_eq30_31(scheme, k_max, n_t),
                flops_table_i=TABLE_I.get((scheme, k_max, n_t)),
                time_vs_cgmres_same_flight=ratio,
            )
        )
    return rows


def warm_up(params: HeliParams) -> float:
    """Seconds to get every kernel ready: compiling them on a cold numba
    cache, loading them on a warm one. Excluded from the per-update times."""
    from sim_backend.inprocess import fly

    t0 = time.perf_counter()
    for scheme in ("l-alpha", "l-l"):
        fly(_scenario(params, scheme), 0.02, ControllerConfig(horizon_steps=2), method="cgmres")
    return time.perf_counter() - t0


def run(
    duration_s: float = 10.0,
    cells: tuple[tuple[int, int], ...] | None = None,
    methods: tuple[str, ...] = ("cgmres", "newton", "newton-plain"),
    schemes: tuple[str, ...] = ("l-alpha", "l-l"),
    config: ControllerConfig | None = None,
) -> dict:
    from companion.config.loader import load_heli_params
    from companion.config.scenario import load_scenario

    params = load_heli_params()
    base = config or load_scenario().controller  # what flies, Table I's cells changing k_max and N_t only
    if cells is None:  # Table I's, and the one that flies
        cells = CELLS if shipped_cell() in CELLS else (*CELLS, shipped_cell())
    jit_s = warm_up(params)
    t0 = time.perf_counter()
    if "cgmres" not in methods:
        methods = ("cgmres", *methods)
    rows = [r for s in schemes for (k, n) in cells for r in run_cells(params, base, s, k, n, methods, duration_s)]
    return {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
        "backend": backend(),
        "duration_s": duration_s,
        "jit_or_cache_load_s": jit_s,
        "config": asdict(base),
        "shipped_cell": list(shipped_cell()),
        "wall_s": time.perf_counter() - t0,
        "rows": [asdict(r) for r in rows],
    }


def format_table(result: dict) -> str:
    head = (
        f"{'scheme':8} {'k_max':>5} {'N_t':>4} {'method':12} {'median us':>10} {'p99 us':>8} {'p99/med':>7} "
        f"{'max us':>8} {'start ms':>9} {'|F| after':>10} {'err m':>7} {'Newton it':>10} {'Eq.30/31':>9} "
        f"{'Table I':>8}"
    )
    lines = [
        f"heliform controller benchmark: {result['backend']}, Python {result['python']}, "
        f"{result['machine']}, {result['duration_s']:g} s flights; kernels ready in "
        f"{result['jit_or_cache_load_s']:.1f} s (compiled on a cold cache, loaded on a warm one; not in the times)",
        head,
        "-" * len(head),
    ]
    shipped = tuple(result.get("shipped_cell", ()))
    for r in result["rows"]:
        table_i = "-" if r["flops_table_i"] is None else str(r["flops_table_i"])
        if (r["k_max"], r["n_t"]) == shipped:
            table_i += " *"
        lines.append(
            f"{r['scheme']:8} {r['k_max']:5d} {r['n_t']:4d} {r['method']:12} {r['median_us']:10.1f} {r['p99_us']:8.1f} "
            f"{r['p99_over_median']:7.2f} {r['max_us']:8.0f} {r['first_update_ms']:9.1f} {r['f_after_median']:10.2e} "
            f"{r['final_error_m']:7.3f} {r['newton_iterations_median']:5.0f}/{r['newton_iterations_max']:<4.0f} "
            f"{r['flops_eq']:9d} {table_i:>8}"
        )
    by = {(r["scheme"], r["k_max"], r["n_t"], r["method"]): r for r in result["rows"]}
    ratios = []
    for s, k, n, m in by:
        if m != "cgmres":
            continue
        parts = [
            f"{o}/C-GMRES {by[(s, k, n, o)]['time_vs_cgmres_same_flight']:.1f}x"
            for o in ("newton", "newton-plain")
            if (s, k, n, o) in by
        ]
        if parts:
            ratios.append(f"  {s:8} k_max={k} N_t={n:2d}: " + ", ".join(parts))
    if shipped:
        k, n = shipped
        lines += ["", f"* the shipped default, k_max = {k}, N_t = {n} (the default scenario's controller)"]
    if ratios:
        lines += ["", "median time per update relative to C/GMRES, both timed in the same flight:", *ratios]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    parser.add_argument(
        "--duration", type=float, default=10.0, metavar="S", help="simulated seconds per flight (default 10)"
    )
    parser.add_argument(
        "--method",
        choices=(*METHODS, "all"),
        default="all",
        help="which controllers to time (default all: C/GMRES, Newton, Newton without preconditioner)",
    )
    args = parser.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0.05):
        parser.error(f"--duration must be > 0.05 s (got {args.duration})")
    methods = tuple(METHODS) if args.method == "all" else (args.method,)
    result = run(args.duration, methods=methods)
    if args.json:
        json.dump(result, sys.stdout, indent=1)
        print()
    else:
        print(format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
