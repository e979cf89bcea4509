"""The measurements behind the controller's defaults (docs/tuning.md).

    python benchmarks/tuning_study.py [--quick] [--json FILE]

Every flight is the in-process closed loop of the tests: controllers
around the SITL's World (leaders on their hover-hold 10 m up, the follower
1 m and 30 deg off its slot, RK4 plant at 2 ms, control at 100 Hz). A
flight "converges" when, over its last two seconds, the formation error
stays under 5 cm (angles times their lever arm) and 1 deg.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
import time
from dataclasses import replace

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from companion.config.loader import load_heli_params
from companion.core.design import ControllerConfig
from companion.core.dynamics import hover_trim
from companion.core.formation import L_ALPHA, L_L
from companion.mav.protocol import Role
from sim_backend.inprocess import Vehicle, fly

ALTITUDE_M = 10.0  # above the World's ground


def group(params, scheme: str, scale: float = 1.0):
    trim = hover_trim(params).state
    trim[2] = -ALTITUDE_M
    off = np.array([math.sqrt(0.5), math.sqrt(0.5)])
    truth = params.perturbed(scale, scale)
    x = trim.copy()
    x[8] = math.radians(30)
    if scheme == "l-alpha":
        x[:2] = np.array([-3.0, 0.0]) + off
        return [Vehicle(params, params, trim), Vehicle(truth, params, x, Role(L_ALPHA, (1,), (3.0, math.pi, 0, 0)))]
    lead2 = trim.copy()
    lead2[1] = 3.0
    x[:2] = np.array([-1.5 * math.sqrt(3), 1.5]) + off
    return [
        Vehicle(params, params, trim),
        Vehicle(params, params, lead2),
        Vehicle(truth, params, x, Role(L_L, (1, 2), (3.0, 3.0, math.pi / 2, 0))),
    ]


def outcome(scheme: str, log) -> dict:
    e = log.error[:, -1]
    lever = 3.0 if scheme == "l-alpha" else 1.5 * math.sqrt(3)
    if scheme == "l-alpha":
        pos = np.sqrt(e[:, 0] ** 2 + (lever * e[:, 1]) ** 2 + e[:, 2] ** 2)
    else:
        pos = np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2 + (lever * e[:, 2]) ** 2)
    tail = log.t >= log.t[-1] - 2.0
    finite = bool(np.all(np.isfinite(pos)))
    tail_pos = float(np.max(pos[tail])) if finite else math.inf
    tail_yaw = float(np.degrees(np.max(np.abs(e[tail, 3])))) if finite else math.inf
    return {
        "converged": finite and tail_pos < 0.05 and tail_yaw < 1.0,
        "tail_error_m": tail_pos,
        "tail_yaw_deg": tail_yaw,
        "max_error_m": float(np.max(pos)) if finite else math.inf,
        "max_f_norm": float(np.nanmax(log.f_norm[:, -1])),
    }


def run(config: ControllerConfig, scheme: str, scale: float, duration: float) -> dict:
    params = load_heli_params()
    t0 = time.perf_counter()
    try:
        log = fly(group(params, scheme, scale), duration, config)
        out = outcome(scheme, log)
    except FloatingPointError:
        out = {"converged": False, "tail_error_m": math.inf}
    out["wall_s"] = time.perf_counter() - t0
    return out


def fmt(o: dict) -> str:
    return (
        "yes"
        if o["converged"]
        else ("diverged" if not math.isfinite(o["tail_error_m"]) else f"no ({o['tail_error_m']:.2f} m)")
    )


def paper_setting(quick: bool) -> list[dict]:
    """N_t = 20, dtau = dt = 0.01 s (a 0.2 s horizon), k_max = 2, as printed."""
    rows = []
    base = replace(ControllerConfig(), horizon_steps=20, horizon_dt_s=0.01, k_max=2)
    qs = (1.0, 10.0, 100.0)
    rs = ((1.0, 1.0, 1.0, 1.0), (30.0, 30.0, 0.1, 3.0), (300.0, 300.0, 1.0, 30.0))
    ps = (0.1, 1.0, 10.0)
    grid = list(itertools.product(qs, rs, ps, (False, True)))
    if quick:
        grid = grid[::5]
    for q, r, p, shift in grid:
        cfg = replace(base, q_position=q, q_yaw=q, r_input=r, terminal_scale=p, shift=shift)
        for scheme in ("l-alpha", "l-l"):
            o = run(cfg, scheme, 1.0, 10.0)
            rows.append({"study": "paper", "q": q, "r": r, "terminal_scale": p, "shift": shift, "scheme": scheme, **o})
            print(f"paper setting q={q:g} r={r} P={p:g}Q shift={shift} {scheme}: {fmt(o)}", flush=True)
    return rows


def kmax_warm(quick: bool) -> list[dict]:
    rows = []
    ks = (2, 3) if quick else (2, 3, 4)
    warms = (0.0, 0.5, 1.0)
    for k, w in itertools.product(ks, warms):
        cfg = replace(ControllerConfig(), k_max=k, warm_start=w)
        ok = 0
        cases = []
        for scheme, scale in itertools.product(("l-alpha", "l-l"), (0.8, 1.0, 1.2)):
            o = run(cfg, scheme, scale, 20.0 if quick else 40.0)
            ok += o["converged"]
            cases.append(f"{scheme}/{scale:g}: {fmt(o)}")
            rows.append({"study": "kmax_warm", "k_max": k, "warm_start": w, "scheme": scheme, "scale": scale, **o})
        print(f"k_max={k} warm_start={w:g}: {ok}/6 converged  [{'; '.join(cases)}]", flush=True)
    return rows


def preconditioner(quick: bool) -> list[dict]:
    rows = []
    for pre, k in itertools.product((False, True), (3, 6) if not quick else (3,)):
        cfg = replace(ControllerConfig(), precondition=pre, k_max=k)
        for scheme in ("l-alpha", "l-l"):
            o = run(cfg, scheme, 1.0, 20.0)
            rows.append({"study": "precondition", "precondition": pre, "k_max": k, "scheme": scheme, **o})
            print(f"precondition={pre} k_max={k} {scheme}: {fmt(o)}", flush=True)
    return rows


def horizon(quick: bool) -> list[dict]:
    rows = []
    for n, dtau in ((20, 0.01), (20, 0.02), (20, 0.03), (20, 0.05), (10, 0.1), (40, 0.025)):
        cfg = replace(ControllerConfig(), horizon_steps=n, horizon_dt_s=dtau)
        for scheme in ("l-alpha", "l-l"):
            o = run(cfg, scheme, 1.0, 15.0)
            rows.append({"study": "horizon", "n_t": n, "dtau": dtau, "scheme": scheme, **o})
            print(f"N_t={n} dtau={dtau:g} (T={n * dtau:g} s) {scheme}: {fmt(o)}", flush=True)
    return rows


def _random_starts(n: int, seed: int = 7) -> list[tuple]:
    """n draws of (direction, offset 0.5-1.5 m, -1..1 m vertically, yaw off
    by up to 40 deg, plant mass and inertia scale 0.8-1.2)."""
    rng = np.random.default_rng(seed)
    return [
        (
            rng.uniform(0, 2 * math.pi),
            rng.uniform(0.5, 1.5),
            rng.uniform(-1, 1),
            rng.uniform(-40, 40),
            rng.uniform(0.8, 1.2),
        )
        for _ in range(n)
    ]


def _fly_start(params, cfg: ControllerConfig, j: int, draw: tuple) -> tuple[str, float, dict]:
    """(scheme, plant scale, outcome) of random start ``j`` (even: l-alpha, odd: l-l), 20 s."""
    from companion.core.dynamics import hover_trim as trim_of

    ang, dist, dz, dyaw, scale = draw
    scheme = ("l-alpha", "l-l")[j % 2]
    vehicles = group(params, scheme, scale)
    x = vehicles[-1].x0
    slot = np.array([-3.0, 0.0]) if scheme == "l-alpha" else np.array([-1.5 * math.sqrt(3), 1.5])
    x[:2] = slot + dist * np.array([math.cos(ang), math.sin(ang)])
    x[2] = trim_of(params).state[2] - ALTITUDE_M + dz
    x[8] = math.radians(dyaw)
    return scheme, scale, outcome(scheme, fly(vehicles, 20.0, cfg))


def robustness(quick: bool) -> list[dict]:
    """Random starts (``_random_starts``), both schemes; the same draws for every configuration."""
    params = load_heli_params()
    n = 6 if quick else 16
    draws = _random_starts(n)
    configs = [(3, 0.5, 2.0), (4, 0.5, 2.0), (4, 1.0, 2.0), (4, 0.5, 0.2), (4, 0.5, 0.0)]
    rows = []
    for k, w, tct in configs:
        cfg = replace(ControllerConfig(), k_max=k, warm_start=w, observer_torque_time_constant_s=tct)
        ok = 0
        for j, draw in enumerate(draws):
            scheme, scale, o = _fly_start(params, cfg, j, draw)
            ok += o["converged"]
            rows.append(
                {"study": "robust", "k_max": k, "warm_start": w, "draw": j, "scheme": scheme, "scale": scale, **o}
            )
        print(f"random starts k_max={k} warm_start={w:g} torque observer tau={tct:g} s: {ok}/{n} converged", flush=True)
    return rows


def terminal(quick: bool) -> list[dict]:
    """The terminal weight P against k_max, on 48 random starts (16 of the
    robustness study's draws and 32 more): what P = Q costs and what buys it back."""
    params = load_heli_params()
    draws = _random_starts(16) + _random_starts(32, seed=8)
    if quick:
        draws = draws[:8]
    rows = []
    for p, k in itertools.product((0.1, 1.0), (3, 4)):
        cfg = replace(ControllerConfig(), terminal_scale=p, k_max=k)
        failed = []
        for j, draw in enumerate(draws):
            scheme, scale, o = _fly_start(params, cfg, j, draw)
            if not o["converged"]:
                failed.append(f"{j} {scheme}: {fmt(o)}")
            rows.append(
                {"study": "terminal", "terminal_scale": p, "k_max": k, "draw": j, "scheme": scheme, "scale": scale, **o}
            )
        print(
            f"P={p:g}Q k_max={k}: {len(draws) - len(failed)}/{len(draws)} converged"
            + (f"  [{'; '.join(failed)}]" if failed else ""),
            flush=True,
        )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a subset (minutes instead of tens of minutes)")
    ap.add_argument("--json", metavar="FILE", help="also write every row as JSON")
    ap.add_argument(
        "--study", choices=("paper", "kmax", "precondition", "horizon", "robust", "terminal", "all"), default="all"
    )
    args = ap.parse_args()
    rows = []
    studies = {
        "paper": paper_setting,
        "kmax": kmax_warm,
        "precondition": preconditioner,
        "horizon": horizon,
        "robust": robustness,
        "terminal": terminal,
    }
    for name, fn in studies.items():
        if args.study in (name, "all"):
            rows += fn(args.quick)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
