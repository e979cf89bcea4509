"""``heliform-companion bench``: the controller's cost per update, measured.

For each scheme (l-alpha, l-l), each (k_max, N_t) cell of the paper's
Table I and each method (C/GMRES, the Newton baseline) it flies the same
closed loop in process (a follower 1 m and 30 deg off its slot behind
hovering leaders, RK4 plant at 2 ms, control at 100 Hz) and times every
``update`` call: median and p99 over the whole flight, the first call (which
includes numba's JIT compilation or loading its cache) reported separately.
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

import numpy as np

from companion.core.design import ControllerConfig
from companion.core.dynamics import hover_trim
from companion.core.jit import backend
from companion.core.params import HeliParams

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
    first_call_ms: float
    f_after_median: float
    final_error_m: float
    newton_iterations_median: float
    flops_eq: int
    flops_table_i: int


def _scenario(params: HeliParams, scheme: str):
    from sim_backend.inprocess import Role, Vehicle

    trim = hover_trim(params).state
    lead1 = trim.copy()
    if scheme == "l-alpha":
        x = trim.copy()
        x[0], x[1], x[8] = -3.0 + 0.7071, 0.7071, math.radians(30)
        return [
            Vehicle(params, params, lead1),
            Vehicle(params, params, x, Role("l-alpha", (0,), (3.0, math.pi, 0.0, 0.0))),
        ]
    lead2 = trim.copy()
    lead2[1] = 3.0
    x = trim.copy()
    x[0], x[1], x[8] = -3.0 * math.sqrt(3) / 2 + 0.7071, 1.5 + 0.7071, math.radians(30)
    return [
        Vehicle(params, params, lead1),
        Vehicle(params, params, lead2),
        Vehicle(params, params, x, Role("l-l", (0, 1), (3.0, 3.0, math.pi / 2, 0.0))),
    ]


def run_cell(
    params: HeliParams, base: ControllerConfig, scheme: str, k_max: int, n_t: int, method: str, duration_s: float
) -> Row:
    from sim_backend.inprocess import fly

    config = replace(base, k_max=k_max, horizon_steps=n_t)
    log = fly(_scenario(params, scheme), duration_s, config, method=method)
    times = log.solve_time_s[:, -1] * 1e6
    steady = times[1:]
    f_after = log.f_norm[1:, -1] if method == "cgmres" else log.f_norm[:, -1]
    its = [st.newton_iterations for (_, i, st) in log.stats if i == len(log.x[0]) - 1]
    err = log.error[-1, -1]
    pos = float(np.hypot(err[0], err[2] if scheme == "l-alpha" else err[1]))
    med = float(np.median(steady))
    p99 = float(np.percentile(steady, 99))
    return Row(
        scheme=scheme,
        k_max=k_max,
        n_t=n_t,
        method=method,
        median_us=med,
        p99_us=p99,
        p99_over_median=p99 / med,
        first_call_ms=float(times[0] / 1e3),
        f_after_median=float(np.median(f_after)),
        final_error_m=pos,
        newton_iterations_median=float(np.median(its[1:])) if method == "newton" else 0.0,
        flops_eq=flops_eq30_31(scheme, k_max, n_t),
        flops_table_i=TABLE_I[(scheme, k_max, n_t)],
    )


def run(
    duration_s: float = 10.0,
    cells: tuple[tuple[int, int], ...] = CELLS,
    methods: tuple[str, ...] = ("cgmres", "newton"),
    schemes: tuple[str, ...] = ("l-alpha", "l-l"),
    config: ControllerConfig | None = None,
) -> dict:
    from companion.config import load_heli_params

    params = load_heli_params()
    base = config or ControllerConfig()
    t0 = time.perf_counter()
    rows = [run_cell(params, base, s, k, n, m, duration_s) for s in schemes for (k, n) in cells for m in methods]
    return {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
        "backend": backend(),
        "duration_s": duration_s,
        "config": asdict(base),
        "wall_s": time.perf_counter() - t0,
        "rows": [asdict(r) for r in rows],
    }


def format_table(result: dict) -> str:
    head = (
        f"{'scheme':8} {'k_max':>5} {'N_t':>4} {'method':7} {'median us':>10} {'p99 us':>8} {'p99/med':>7} "
        f"{'first ms':>9} {'|F| after':>10} {'err m':>7} {'Newton it':>9} {'Eq.30/31':>9} {'Table I':>8}"
    )
    lines = [
        f"heliform controller benchmark: {result['backend']}, Python {result['python']}, "
        f"{result['machine']}, {result['duration_s']:g} s flights",
        head,
        "-" * len(head),
    ]
    for r in result["rows"]:
        lines.append(
            f"{r['scheme']:8} {r['k_max']:5d} {r['n_t']:4d} {r['method']:7} {r['median_us']:10.1f} {r['p99_us']:8.1f} "
            f"{r['p99_over_median']:7.2f} {r['first_call_ms']:9.1f} {r['f_after_median']:10.2e} "
            f"{r['final_error_m']:7.3f} {r['newton_iterations_median']:9.1f} {r['flops_eq']:9d} {r['flops_table_i']:8d}"
        )
    by = {(r["scheme"], r["k_max"], r["n_t"], r["method"]): r for r in result["rows"]}
    ratios = []
    for (s, k, n, m), r in by.items():
        other = by.get((s, k, n, "newton"))
        if m == "cgmres" and other:
            ratios.append(f"{s} k_max={k} N_t={n}: Newton/C-GMRES = {other['median_us'] / r['median_us']:.1f}x")
    if ratios:
        lines.append("")
        lines.append("median time ratios in this run: " + "; ".join(ratios))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="heliform-companion bench", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    parser.add_argument(
        "--duration", type=float, default=10.0, metavar="S", help="simulated seconds per flight (default 10)"
    )
    parser.add_argument("--method", choices=("cgmres", "newton", "both"), default="both")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0.05):
        parser.error(f"--duration must be > 0.05 s (got {args.duration})")
    methods = ("cgmres", "newton") if args.method == "both" else (args.method,)
    result = run(args.duration, methods=methods)
    if args.json:
        json.dump(result, sys.stdout, indent=1)
        print()
    else:
        print(format_table(result))
    return 0
