"""What a flight achieved: summary.json from the run folder's logs.

Formation errors come from the companions' own status (``ferr_m``, 5 Hz of
simulated time), which knows the role each was flying at every moment, also
after a live reconfiguration; distances between helicopters come from the
simulator's 100 Hz state log (the truth); loop timing from each companion's
summary; the clock from the simulator's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from companion.config.statelog import read_state_log


class TlogError(ValueError):
    """A file that is not a MAVLink telemetry log (with flight data)."""


def read_tlog(path: str | Path) -> list:
    """(unix time [s], message) of every decodable frame of a tlog, read with
    pymavlink's own tlog reader: it resynchronises after a damaged record
    instead of stopping there. TlogError for a file that does not even
    start like a tlog (an 8-byte time stamp, then a MAVLink frame)."""
    from pymavlink import mavutil

    path = Path(path)
    with path.open("rb") as f:
        head = f.read(9)
    if len(head) == 0:
        return []
    if len(head) < 9 or head[8] not in (0xFD, 0xFE):
        raise TlogError(f"{path}: not a MAVLink telemetry log (tlog): no MAVLink frame where its first one belongs")
    # mavlogfile, not mavlink_connection: that one would run a file whose path has /bin/ in it.
    log = mavutil.mavlogfile(str(path))
    out = []
    try:
        while (m := log.recv_match()) is not None:
            if m.get_type() != "BAD_DATA":
                out.append((m._timestamp, m))
    finally:
        log.close()
    return out


def flight_messages(path: str | Path) -> list:
    """``read_tlog``, refusing a log without flight data (no vehicle's
    LOCAL_POSITION_NED): there would be nothing to plot."""
    messages = read_tlog(path)
    if not any(m.get_type() == "LOCAL_POSITION_NED" and m.get_srcComponent() == 1 for _, m in messages):
        what = f"{len(messages)} MAVLink messages" if messages else "no MAVLink message"
        raise TlogError(f"{path}: no flight data to plot ({what}, no vehicle position)")
    return messages


def status_series(messages, name: str) -> dict[int, np.ndarray]:
    """sysid -> (k, 2) array of (simulated time s, value) of a companion's named value."""
    series: dict[int, list] = {}
    for _, m in messages:
        if m.get_type() in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT") and m.name == name:
            series.setdefault(m.get_srcSystem(), []).append((m.time_boot_ms / 1000.0, m.value))
    return {s: np.array(sorted(v)) for s, v in series.items()}


def _stats(values: np.ndarray) -> dict:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"rms_m": None, "max_m": None, "samples": 0}
    return {"rms_m": float(np.sqrt(np.mean(v * v))), "max_m": float(np.max(np.abs(v))), "samples": int(v.size)}


def summarize(out_dir: Path, scenario, formation, seed: int, wall_s: float, interrupted: bool = False) -> dict:
    out_dir = Path(out_dir)
    messages = read_tlog(out_dir / "flight.tlog") if (out_dir / "flight.tlog").exists() else []
    ferr = status_series(messages, "ferr_m")
    gust = scenario.gust
    g0, g1 = (gust.start_s, gust.end_s) if gust is not None else (math.inf, math.inf)
    per: dict[str, dict] = {}
    for s in scenario.sysids:
        entry: dict = {"role": _role_name(formation, s)}
        series = ferr.get(s)
        if series is not None and series.size:
            t, v = series[:, 0], series[:, 1]
            entry["formation_error"] = {
                "before_gust": _stats(v[t < g0]),
                "during_gust": _stats(v[(t >= g0) & (t <= g1)]),
                "after_gust": _stats(v[t > g1]),
                "last_m": float(v[-1]) if np.isfinite(v[-1]) else None,
            }
        comp = out_dir / f"companion{s}.json"
        if comp.exists():
            c = json.loads(comp.read_text())
            loop = c["loop"]
            entry["controller_update_us"] = {"median": loop["solve_median_us"], "p99": loop["solve_p99_us"]}
            entry["loop_latency_us"] = {"median": loop["latency_median_us"], "p99": loop["latency_p99_us"]}
            entry["deadline_misses"] = loop["deadline_misses"]
            entry["holds"] = c["counters"].get("holds", 0)
            entry["reinits"] = c["counters"].get("reinits", 0)
        per[str(s)] = entry
    min_dist = None
    rows: list = []
    states = out_dir / "states.bin"
    steps = 0
    if states.exists():
        header, rec = read_state_log(states)
        steps = rec.shape[0]
        if steps:
            ids = header["sysids"]
            pos = np.stack([rec[:, 1 + 16 * k : 4 + 16 * k] for k in range(len(ids))], axis=1)
            best = (math.inf, 0.0, 0, 0)
            for i in range(len(ids)):
                for j in range(i + 1, len(ids)):
                    d = np.linalg.norm(pos[:, i] - pos[:, j], axis=1)
                    k = int(np.argmin(d))
                    if d[k] < best[0]:
                        best = (float(d[k]), float(rec[k, 0]), ids[i], ids[j])
            min_dist = {"distance_m": best[0], "t_s": best[1], "pair": [best[2], best[3]]}
            rows = _rows(header, rec, scenario, formation, g1)
    sitl = json.loads((out_dir / "sitl.json").read_text()) if (out_dir / "sitl.json").exists() else {}
    misses = sum(v.get("lockstep_misses", 0) for v in sitl.get("vehicles", {}).values())
    sim_t = sitl.get("sim_time_s", steps / scenario.control_rate_hz if steps else 0.0)
    return {
        "scenario": scenario.file,
        "scenario_name": scenario.name,
        "formation": formation.file,
        "seed": seed,
        "duration_s": scenario.duration_s,
        "simulated_s": sim_t,
        "wall_s": wall_s,
        "sim_to_wall": sim_t / wall_s if wall_s > 0 else None,
        "simulator_sim_to_wall": sitl.get("sim_to_wall"),
        "clock": sitl.get("clock"),
        "interrupted": interrupted,
        "lockstep_misses": misses,
        "min_separation_m": formation.min_separation_m,
        "min_distance": min_dist,
        "gust_s": [g0, g1] if gust is not None else None,
        "helicopters": per,
        "rows": rows,
    }


def _rows(header: dict, rec: np.ndarray, scenario, formation, gust_end_s: float) -> list:
    """Row-by-row errors (groundstation/rows.py) after convergence: after the
    gust, or after the first third of a flight without one; at 50 Hz."""
    from groundstation.rows import rows_of_flight

    after = gust_end_s if math.isfinite(gust_end_s) else scenario.duration_s / 3.0
    stride = max(1, round(scenario.control_rate_hz / 50.0))
    return rows_of_flight(header, rec, formation.roles, scenario.params, after, stride)


def _role_name(formation, s: int) -> str:
    r = formation.roles.get(s)
    if r is None:
        return "none"
    if r.scheme == 0:
        return "leader (path)"
    name = "l-alpha" if r.scheme == 1 else "l-l"
    return f"{name} of {', '.join(map(str, r.leaders))}"


def print_table(summary: dict) -> str:
    lines = [
        f"{summary['scenario_name']}: {summary['simulated_s']:.1f} s simulated in {summary['wall_s']:.1f} s "
        f"({summary['sim_to_wall']:.1f}x), seed {summary['seed']}, {summary['clock']}"
    ]
    lines.append(
        f"{'heli':>4} {'role':16} {'RMS before':>10} {'RMS gust':>9} {'RMS after':>9} {'max after':>9} "
        f"{'update us':>10} {'p99 us':>7} {'misses':>6}"
    )

    def fmt(fe: dict, phase: str, key: str) -> str:
        v = fe.get(phase, {}).get(key)
        return f"{v:.3f}" if v is not None else "-"

    for s, h in summary["helicopters"].items():
        fe = h.get("formation_error", {})

        def f(phase, key, fe=fe):
            return fmt(fe, phase, key)

        cu = h.get("controller_update_us", {})
        lines.append(
            f"{s:>4} {h['role']:16} {f('before_gust', 'rms_m'):>10} {f('during_gust', 'rms_m'):>9} "
            f"{f('after_gust', 'rms_m'):>9} {f('after_gust', 'max_m'):>9} "
            f"{cu.get('median', math.nan):10.0f} {cu.get('p99', math.nan):7.0f} "
            f"{h.get('deadline_misses', 0):6d}"
        )
    for row in summary.get("rows", []):
        amp = row["amplification"]
        peak = "-" if row["peak_m"] is None else f"{row['peak_m']:.3f}"
        rms = "-" if row["rms_m"] is None else f"{row['rms_m']:.3f}"
        lines.append(
            f"row {row['row']} ({len(row['helicopters'])} helicopters): peak {peak} m, RMS {rms} m after convergence"
            + ("" if amp is None else f", {amp:.2f}x the row ahead")
        )
    md = summary.get("min_distance")
    if md:
        lines.append(
            f"closest approach {md['distance_m']:.2f} m ({md['pair'][0]} and {md['pair'][1]} at "
            f"t = {md['t_s']:.1f} s); minimum separation {summary['min_separation_m']:g} m; "
            f"lockstep misses {summary['lockstep_misses']}"
        )
    return "\n".join(lines)
