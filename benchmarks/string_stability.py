"""String stability: row-by-row errors of meshes, V and line shapes in a
tight turn and a gust, with the leaders' shared horizons or constant velocity.

    python benchmarks/string_stability.py [--shapes mesh12,mesh24,mesh48,v9,line6]
        [--forecasts horizon,constant_velocity] [--duration 18] [--base-port 28000]
    python benchmarks/string_stability.py --paper [--forecasts ...]

Each flight is ``heliform-gcs fly`` of a generated scenario: the group leader
flies north, turns right on a 10 m corner radius at 2 m/s and goes east; a
0.7 N gust from the west blows on the followers from 8 s to 11 s (in the
turn); 20% parameter uncertainty and light turbulence as in the paper's
scenario. Shapes: ``meshN`` the triangular mesh of benchmarks/flight_scaling.py,
``vN`` a V of two arms (each helicopter an l-alpha follower of the one ahead
in its arm, 4 m at 135 deg), ``lineN`` a line astern (each 4 m behind the one
ahead). Reported per row (groundstation/rows.py): peak and RMS error after
convergence (t >= 5 s) and the amplification from the row ahead; and the
closest approach of any two helicopters.

``--paper`` flies the paper's scenario (configs/paper_triangle6.yaml) and
reports each follower's error in the turn (33-48 s), in the gust (20-31 s),
RMS after the gust, and max after the gust, from the state log at 100 Hz.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.flight_scaling import mesh  # noqa: E402
from companion.config.scenario import load_scenario  # noqa: E402
from companion.config.statelog import read_state_log  # noqa: E402
from groundstation.flight import EXIT_BREACH  # noqa: E402
from groundstation.formation import formation_of, parse_formation, slot_positions  # noqa: E402
from groundstation.rows import follower_errors  # noqa: E402

SPACING_M = 4.0
SETTLE_S = 5.0  # rows are measured after this (the start's transient)


def arms(n: int, alpha_deg: float) -> dict:
    """A V (``alpha_deg`` 135) or a line astern (180): helicopters 2, 3, ...
    each an l-alpha follower of the one ahead in its arm (a line has one arm)."""
    helis: dict = {1: {"role": "leader"}}
    two = alpha_deg != 180.0
    for s in range(2, n + 1):
        if two:
            ahead = 1 if s <= 3 else s - 2
            alpha = -alpha_deg if s % 2 == 0 else alpha_deg
        else:
            ahead, alpha = s - 1, 180.0
        helis[s] = {"scheme": "l-alpha", "leader": ahead, "l_m": SPACING_M, "alpha_deg": alpha}
    return helis


def shape(name: str) -> tuple[list[dict], dict]:
    """(vehicles, formation) of ``meshN``, ``vN`` or ``lineN``."""
    kind = name.rstrip("0123456789")
    n = int(name[len(kind) :] or 0)
    if kind == "mesh":
        return mesh(n, SPACING_M)
    if kind not in ("v", "line") or n < 2:
        raise SystemExit(f"unknown shape {name!r}: expected meshN, vN or lineN with N >= 2")
    formation = {
        "schema": "heliform/formation/1",
        "name": f"{kind} of {n}",
        "min_separation_m": 2.0,
        "helicopters": arms(n, 135.0 if kind == "v" else 180.0),
    }
    f = parse_formation(formation, name, tuple(range(1, n + 1)))
    slots = slot_positions(f)
    vehicles = [
        {
            "sysid": s,
            "north_m": float(p[0]) + 0.3,
            "east_m": float(p[1]) - 0.3,
            "down_m": -10.0 - 0.2 * (s % 2),
        }
        for s, p in sorted(slots.items())
    ]
    return vehicles, formation


def scenario(name: str, forecast: str, duration: float) -> dict:
    vehicles, formation = shape(name)
    return {
        "schema": "heliform/scenario/1",
        "name": f"{name}, {forecast}",
        "helicopter": str(ROOT / "configs/ikarus_eco.yaml"),
        "seed": 1,
        "duration_s": duration,
        "group_leader": 1,
        "formation": formation,
        "path": {
            "waypoints_m": [[0.3, -0.3, -10], [20.3, -0.3, -10], [20.3, 60, -10]],
            "speed_mps": 2.0,
            "corner_radius_m": 10.0,
            "ramp_s": 3.0,
        },
        "vehicles": vehicles,
        "uncertainty": {"followers_pct": 20},
        "wind": {
            "gust": {"start_s": 8.0, "end_s": 11.0, "force_n": [0.0, 0.7, 0.0], "ramp_s": 0.5, "targets": "followers"},
            "turbulence": {"std_n": 0.1, "time_constant_s": 2.0},
        },
        "controller": {"leader_forecast": forecast},
    }


def fly(path: Path, out: Path, base_port: int) -> dict:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation.cli",
            "fly",
            str(path),
            "--out",
            str(out),
            "--no-progress",
            "--base-port",
            str(base_port),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=7200,
    )
    # A separation breach (EXIT_BREACH) is a flight flown to its end, a result
    # to measure (its summary says so), not a failure to run.
    summary_path = out / "summary.json"
    if res.returncode not in (0, EXIT_BREACH) or not summary_path.exists():
        return {"error": (res.stderr or res.stdout)[-800:]}
    return json.loads(summary_path.read_text())


def rows_after(out: Path, scenario_path: Path, after_s: float) -> list[dict]:
    """The summary's rows, measured after ``after_s`` instead of its default."""
    from groundstation.rows import rows_of_flight

    sc = load_scenario(scenario_path)
    header, rec = read_state_log(out / "states.bin")
    return rows_of_flight(header, rec, formation_of(sc).roles, sc.params, after_s, stride=2)


def paper_windows(out: Path, scenario_path: Path) -> dict[int, dict]:
    """Each follower's errors in the paper scenario's windows, at 100 Hz."""
    sc = load_scenario(scenario_path)
    header, rec = read_state_log(out / "states.bin")
    ids = list(header["sysids"])
    states = np.stack([rec[:, 1 + 16 * k : 13 + 16 * k] for k in range(len(ids))], axis=1)
    t = rec[:, 0]
    errors = follower_errors(states, ids, formation_of(sc).roles, sc.params)
    g1 = sc.gust.end_s if sc.gust is not None else 30.0

    def stats(e: np.ndarray, a: float, b: float) -> tuple[float, float]:
        v = e[(t >= a) & (t < b)]
        return float(np.sqrt(np.mean(v * v))), float(np.max(v))

    out_rows = {}
    for s, e in errors.items():
        turn, gust, after = stats(e, 33.0, 48.0), stats(e, 20.0, g1 + 1.0), stats(e, g1, math.inf)
        out_rows[s] = {
            "turn_rms_m": turn[0],
            "turn_max_m": turn[1],
            "gust_rms_m": gust[0],
            "gust_max_m": gust[1],
            "after_rms_m": after[0],
            "after_max_m": after[1],
            "t_of_after_max_s": float(t[t >= g1][int(np.argmax(e[t >= g1]))]),
        }
    return out_rows


def paper(forecasts: list[str], folder: Path, base_port: int) -> list[dict]:
    results = []
    for fc in forecasts:
        doc = yaml.safe_load((ROOT / "configs/paper_triangle6.yaml").read_text())
        doc["helicopter"] = str(ROOT / "configs/ikarus_eco.yaml")
        doc["formation"] = str(ROOT / "configs/formations/triangle6.yaml")
        doc["controller"] = {**doc.get("controller", {}), "leader_forecast": fc}
        path = folder / f"paper_{fc}.yaml"
        path.write_text(yaml.safe_dump(doc))
        out = folder / f"paper_{fc}"
        summary = fly(path, out, base_port)
        if "error" in summary:
            results.append({"forecast": fc, **summary})
            continue
        row = {"forecast": fc, "followers": paper_windows(out, path)}
        results.append(row)
        print(json.dumps(row), flush=True)
    print(
        f"\n{'forecast':18} {'heli':>4} {'turn RMS':>8} {'turn max':>8} {'gust RMS':>8} {'gust max':>8} "
        f"{'RMS after':>9} {'max after':>9} {'at t':>6}"
    )
    for r in results:
        for s, v in r.get("followers", {}).items():
            print(
                f"{r['forecast']:18} {s:>4} {v['turn_rms_m']:8.3f} {v['turn_max_m']:8.3f} {v['gust_rms_m']:8.3f} "
                f"{v['gust_max_m']:8.3f} {v['after_rms_m']:9.3f} {v['after_max_m']:9.3f} {v['t_of_after_max_s']:6.1f}"
            )
    return results


def shapes(names: list[str], forecasts: list[str], duration: float, folder: Path, base_port: int) -> list[dict]:
    results = []
    for name in names:
        for fc in forecasts:
            path = folder / f"{name}_{fc}.yaml"
            path.write_text(yaml.safe_dump(scenario(name, fc, duration)))
            out = folder / f"{name}_{fc}"
            summary = fly(path, out, base_port)
            if "error" in summary:
                row = {"shape": name, "forecast": fc, **summary}
            else:
                md = summary.get("min_distance") or {}
                row = {
                    "shape": name,
                    "forecast": fc,
                    "rows": rows_after(out, path, SETTLE_S),
                    "closest_m": md.get("distance_m"),
                    "min_separation_m": summary["min_separation_m"],
                    "breach": bool(summary.get("breach")),
                    "lockstep_misses": summary["lockstep_misses"],
                    "wall_s": summary["wall_s"],
                }
            results.append(row)
            print(json.dumps(row), flush=True)
    print(f"\n{'shape':8} {'forecast':18} {'row':>3} {'n':>3} {'peak m':>7} {'RMS m':>7} {'amplif.':>7}")
    for r in results:
        if "error" in r:
            print(f"{r['shape']:8} {r['forecast']:18} failed: {r['error'][-200:]}")
            continue
        for w in r["rows"]:
            amp = "-" if w["amplification"] is None else f"{w['amplification']:.2f}"
            print(
                f"{r['shape']:8} {r['forecast']:18} {w['row']:3d} {len(w['helicopters']):3d} "
                f"{w['peak_m']:7.3f} {w['rms_m']:7.3f} {amp:>7}"
            )
        print(
            f"{r['shape']:8} {r['forecast']:18} closest approach {r['closest_m']:.2f} m "
            f"(limit {r['min_separation_m']:g} m){' BREACH' if r.get('breach') else ''}"
        )
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default="mesh12,mesh24,mesh48,v9,line6")
    ap.add_argument("--forecasts", default="horizon,constant_velocity")
    ap.add_argument("--duration", type=float, default=18.0)
    ap.add_argument("--paper", action="store_true", help="the paper's scenario instead of the shapes")
    ap.add_argument("--base-port", type=int, default=14560)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--keep", metavar="DIR", help="keep the flights' folders here")
    args = ap.parse_args()
    forecasts = [f for f in args.forecasts.split(",") if f]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        if args.paper:
            results = paper(forecasts, folder, args.base_port)
        else:
            results = shapes([s for s in args.shapes.split(",") if s], forecasts, args.duration, folder, args.base_port)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
