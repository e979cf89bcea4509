"""Flight quality of the paper's scenario in a real fleet (docs/fleet.md).

    python benchmarks/fleet_quality.py [--base-port N] [--cases NAME,...] [--duration S] [--scenario FILE] [--json FILE]
    python benchmarks/fleet_quality.py --analyse RUN_DIR [SCENARIO]

Each case is ``heliform-gcs fly`` of configs/paper_triangle6.yaml with its
``fleet:`` section replaced (the scenario file is written next to the
run): separate board clocks and EKF origins in every case but ``ideal``,
under perfect, RTK and GNSS navigation noise and each scheduled fault.
The figures come from the truth (the SITL's state log), not from what the
companions believe: each follower's formation outputs (Eqs. (7)-(17)) from
the true states against its role's desired values.

* lengths: l and z of l-alpha, l1 and l2 of l-l [m]; angles: alpha and
  beta [deg]; yaw: the relative yaw [deg] -- RMS and max over the times
  after convergence (10 s to the gust's start, and from 5 s after its end);
* gust peak: the largest length error during the gust and the 5 s after;
* minimum separation: the closest two helicopters came (truth) [m];
* rotor-command smoothness: RMS of the step-to-step change of the applied
  inputs after convergence, pooled over the helicopters (moments [N m],
  main-rotor thrust [N]).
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

import numpy as np
import yaml

from companion.config.loader import CONFIG_DIR
from companion.config.scenario import load_scenario
from companion.config.statelog import read_state_log
from companion.core.formation import L_ALPHA, L_L, TRACK, error_into, formation_output, scheme_id
from groundstation.flight import EXIT_BREACH
from groundstation.formation import formation_of

PAPER = CONFIG_DIR / "paper_triangle6.yaml"
SETTLE_S = 10.0  # the initial errors are gone by then (docs/tuning.md)
AFTER_GUST_S = 5.0

# name -> the fleet section flown (None: the scenario's own).
CASES: dict[str, object] = {
    "ideal": "ideal",
    "perfect": {"nav": "perfect", "attitude_noise_deg": 0, "yaw_noise_deg": 0, "rate_noise_dps": 0},
    "rtk": {"nav": "rtk"},
    "gnss": {"nav": "gnss"},
    "glitch": {
        "nav": "rtk",
        "faults": [{"kind": "glitch", "sysid": 2, "at_s": 50, "duration_s": 5, "jump_m": [5, 0, 0]}],
    },
    "origin_reset": {"nav": "rtk", "faults": [{"kind": "origin_reset", "sysid": 3, "at_s": 50}]},
    "reboot": {"nav": "rtk", "faults": [{"kind": "reboot", "sysid": 2, "at_s": 50, "duration_s": 3}]},
    # The state filter's gains (docs/fleet.md): off, the default, slower.
    "rtk_nofilter": {"nav": "rtk", "companion": {"filter": "off"}},
    "rtk_filter_0.1": {"nav": "rtk", "companion": {"filter": {"position_gain": 0.1, "velocity_gain": 0.15}}},
    "rtk_filter_0.05": {"nav": "rtk", "companion": {"filter": {"position_gain": 0.05, "velocity_gain": 0.08}}},
    "rtk_no_attitude_noise": {"nav": "rtk", "attitude_noise_deg": 0, "yaw_noise_deg": 0, "rate_noise_dps": 0},
}


def write_case(fleet: object, folder: Path, base: Path = PAPER) -> Path:
    """The paper's scenario with ``fleet`` as its fleet section, in ``folder``."""
    data = yaml.safe_load(base.read_text())
    data["helicopter"] = str((base.parent / data["helicopter"]).resolve())
    if isinstance(data.get("formation"), str):
        data["formation"] = str((base.parent / data["formation"]).resolve())
    data["fleet"] = fleet
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "scenario.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def truth_errors(run: Path, scenario_file: Path) -> dict:
    """The figures of one flight from its state log (see the module's docstring)."""
    scenario = load_scenario(scenario_file)
    formation = formation_of(scenario)
    header, rec = read_state_log(run / "states.bin")
    ids = header["sysids"]
    col = {s: k for k, s in enumerate(ids)}
    t = rec[:, 0]
    gust = scenario.gust
    g0, g1 = (gust.start_s, gust.end_s + AFTER_GUST_S) if gust else (math.inf, math.inf)
    settled = (t >= SETTLE_S) & ((t < g0) | (t >= g1))
    in_gust = (t >= g0) & (t < g1)
    params, yaw_rel = scenario.params, scenario.controller.yaw_relative

    def x_of(s: int) -> np.ndarray:
        k = col[s]
        return rec[:, 1 + 16 * k : 13 + 16 * k]

    lengths, angles, yaws, gust_len = [], [], [], []
    e = np.empty(4)
    for s, role in formation.roles.items():
        if role.scheme == TRACK:
            continue
        xs, leaders = x_of(s), [x_of(ld) for ld in role.leaders]
        sid = scheme_id(role.scheme)
        yd = np.array(role.desired, dtype=float)
        errs = np.empty((len(t), 4))
        for k in range(len(t)):
            y, _ = formation_output(sid, xs[k], np.array([lx[k] for lx in leaders]), params, yaw_rel)
            error_into(sid, y, yd, e)
            errs[k] = e
        length_cols = [0, 2] if sid == L_ALPHA else [0, 1]
        angle_col = 1 if sid == L_ALPHA else 2
        assert sid in (L_ALPHA, L_L)
        lengths.append(errs[:, length_cols])
        angles.append(np.degrees(errs[:, angle_col]))
        yaws.append(np.degrees(errs[:, 3]))
        gust_len.append(np.abs(errs[:, length_cols]).max(axis=1))
    L, A, Y = np.concatenate(lengths, 1), np.stack(angles, 1), np.stack(yaws, 1)
    G = np.stack(gust_len, 1)

    def rms(v: np.ndarray) -> float:
        return float(np.sqrt(np.mean(v[settled] ** 2)))

    def peak(v: np.ndarray, mask: np.ndarray) -> float:
        return float(np.max(np.abs(v[mask]))) if mask.any() else math.nan

    pos = np.stack([x_of(s)[:, 0:3] for s in ids], 1)
    sep = math.inf
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            sep = min(sep, float(np.min(np.linalg.norm(pos[:, i] - pos[:, j], axis=1))))
    u = np.stack([rec[:, 13 + 16 * col[s] : 17 + 16 * col[s]] for s in ids], 1)
    du = np.diff(u, axis=0)[settled[1:]]
    return {
        "length_rms_m": rms(L),
        "length_max_m": peak(L, settled),
        "angle_rms_deg": rms(A),
        "angle_max_deg": peak(A, settled),
        "yaw_rms_deg": rms(Y),
        "gust_peak_m": peak(G, in_gust),
        "min_separation_m": sep,
        "du_moment_rms_nm": float(np.sqrt(np.mean(du[:, :, 0:2] ** 2))),
        "du_thrust_rms_n": float(np.sqrt(np.mean(du[:, :, 2] ** 2))),
    }


def fly_case(
    name: str, fleet: object, folder: Path, base_port: int, duration: float | None, base: Path = PAPER
) -> dict:
    scenario = write_case(fleet, folder / name, base)
    run = folder / name / "run"
    cmd = ["heliform-gcs", "fly", str(scenario), "--out", str(run), "--no-progress", "--base-port", str(base_port)]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    if name == "ideal":
        cmd.append("--ideal")  # the same as its fleet: ideal, as a user would ask for it
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    # A separation breach (EXIT_BREACH) is a flight flown to its end, and
    # its figures are the point (standalone GNSS breaches the 4 m formation).
    if proc.returncode not in (0, EXIT_BREACH):
        raise SystemExit(f"fleet_quality: case {name}: heliform-gcs fly failed:\n{proc.stdout}\n{proc.stderr}")
    out = truth_errors(run, scenario)
    out["wall_s"] = time.monotonic() - t0
    return out


COLUMNS = [
    ("length_rms_m", "len RMS", 100.0, "{:.1f} cm"),
    ("length_max_m", "len max", 100.0, "{:.1f} cm"),
    ("angle_rms_deg", "angle RMS", 1.0, "{:.2f}°"),
    ("angle_max_deg", "angle max", 1.0, "{:.2f}°"),
    ("yaw_rms_deg", "yaw RMS", 1.0, "{:.2f}°"),
    ("gust_peak_m", "gust peak", 100.0, "{:.1f} cm"),
    ("min_separation_m", "min sep", 1.0, "{:.2f} m"),
    ("du_moment_rms_nm", "Δu moment RMS", 1000.0, "{:.3f} mN m"),
    ("du_thrust_rms_n", "Δu thrust RMS", 1000.0, "{:.1f} mN"),
]


def table(results: dict[str, dict]) -> str:
    head = "| case | " + " | ".join(c[1] for c in COLUMNS) + " |"
    rows = [head, "|" + " --- |" * (len(COLUMNS) + 1)]
    for name, r in results.items():
        cells = ["—" if not math.isfinite(r[key]) else fmt.format(r[key] * scale) for key, _, scale, fmt in COLUMNS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base-port", type=int, default=22000, help="the flights' port block (default: 22000)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of: {', '.join(CASES)}")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    ap.add_argument("--scenario", metavar="FILE", help="another scenario than the paper's (its fleet: replaced)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    ap.add_argument("--keep", metavar="DIR", help="keep the runs in DIR (default: a temporary folder)")
    ap.add_argument("--analyse", nargs="+", metavar="PATH", help="RUN_DIR [SCENARIO]: the figures of a flown run")
    args = ap.parse_args(argv)
    if args.analyse:
        run = Path(args.analyse[0])
        scenario = Path(args.analyse[1]) if len(args.analyse) > 1 else PAPER
        print(json.dumps(truth_errors(run, scenario), indent=1))
        return 0
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        print(f"fleet_quality: unknown case {unknown[0]!r}; the cases are {', '.join(CASES)}", file=sys.stderr)
        return 2
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        for name in names:
            base = Path(args.scenario).resolve() if args.scenario else PAPER
            results[name] = fly_case(name, CASES[name], folder, args.base_port, args.duration, base)
            print(f"{name}: " + ", ".join(f"{k} {v:.4g}" for k, v in results[name].items()), flush=True)
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
