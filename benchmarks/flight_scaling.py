"""Lockstep formation flights of 6, 12, 24 and 48 helicopters.

    python benchmarks/flight_scaling.py [--sizes 6,12,24,48] [--duration 10]

Each size is a generated triangular mesh (rows of 1, 2, 3, ... helicopters,
4 m apart, as ``heliform-gcs formation new --shape triangle`` writes it:
the first row on l-alpha links to the leader, every other helicopter on
an l-l link to two of the row ahead), flown by
``heliform-gcs fly`` exactly as a user would (one simulator process, one
companion process per helicopter). Reported: wall time, simulated over wall
time while flying, and CPU seconds per helicopter per simulated second
(companions and simulator, from their own summaries).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def mesh(n: int, spacing: float = 4.0) -> tuple[list[dict], dict]:
    """(vehicles, formation) of a triangular mesh of n helicopters: the
    formation ``heliform-gcs formation new --shape triangle`` writes, each
    helicopter starting 0.3 m behind and left of its slot, every other one
    of a row 0.2 m higher."""
    from groundstation.formation import generate_formation

    formation = generate_formation("triangle", n, spacing, min_separation_m=2.0)
    formation["name"] = f"mesh of {n}"
    h = spacing * math.cos(math.pi / 6)
    vehicles, r, j = [], 0, 0
    for s in range(1, n + 1):
        east = (j - r / 2) * spacing
        vehicles.append({"sysid": s, "north_m": -r * h + 0.3, "east_m": east - 0.3, "down_m": -10.0 - 0.2 * (j % 2)})
        j += 1
        if j > r:
            r, j = r + 1, 0
    return vehicles, formation


def run(n: int, duration: float, folder: Path) -> dict:
    vehicles, formation = mesh(n)
    scenario = {
        "schema": "heliform/scenario/1",
        "name": f"mesh of {n}",
        "helicopter": str(ROOT / "configs/ikarus_eco.yaml"),
        "seed": 1,
        "duration_s": duration,
        "group_leader": 1,
        "formation": formation,
        "path": {"waypoints_m": [[0.3, -0.3, -10], [200, -0.3, -10]], "speed_mps": 1.5},
        "vehicles": vehicles,
        "uncertainty": {"followers_pct": 20},
        "wind": {"turbulence": {"std_n": 0.1, "time_constant_s": 2.0}},
    }
    path = folder / f"mesh{n}.yaml"
    path.write_text(yaml.safe_dump(scenario))
    out = folder / f"run{n}"
    t0 = time.monotonic()
    res = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "fly", str(path), "--out", str(out), "--no-progress"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=3600,
    )
    wall = time.monotonic() - t0
    if res.returncode != 0:
        return {"helicopters": n, "error": res.stderr[-500:]}
    summary = json.loads((out / "summary.json").read_text())
    sitl = json.loads((out / "sitl.json").read_text())
    cpu = sitl.get("cpu_s", 0.0) + sum(
        json.loads((out / f"companion{s}.json").read_text()).get("cpu_s", 0.0) for s in range(1, n + 1)
    )
    worst = max((h.get("formation_error", {}).get("last_m") or 0.0) for h in summary["helicopters"].values())
    return {
        "helicopters": n,
        "wall_s": wall,
        "sim_s": summary["simulated_s"],
        "sim_to_wall_flying": sitl["sim_to_wall"],
        "cpu_s_per_heli_per_sim_s": cpu / n / summary["simulated_s"],
        "lockstep_misses": summary["lockstep_misses"],
        "worst_final_error_m": worst,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="6,12,24,48")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--keep", metavar="DIR", help="keep the flights' folders here")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for n in (int(v) for v in args.sizes.split(",")):
            row = run(n, args.duration, folder)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\n{'helis':>5} {'wall s':>7} {'sim/wall flying':>15} {'CPU s per heli per sim s':>25} {'misses':>6}")
    for r in rows:
        if "error" in r:
            print(f"{r['helicopters']:5d} failed: {r['error']}")
            continue
        print(
            f"{r['helicopters']:5d} {r['wall_s']:7.1f} {r['sim_to_wall_flying']:15.2f} "
            f"{r['cpu_s_per_heli_per_sim_s']:25.3f} {r['lockstep_misses']:6d}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
