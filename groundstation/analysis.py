"""What a flight achieved: summary.json from the run folder's logs.

Formation errors come from the companions' own status (``ferr_m``, 5 Hz of
simulated time), which knows the role each was flying at every moment, also
after a live reconfiguration; distances between helicopters come from the
simulator's 100 Hz state log (the truth); loop timing from each companion's
summary; the clock from the simulator's.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np

from companion.config.statelog import read_state_log


class TlogError(ValueError):
    """A file that is not a MAVLink telemetry log (with flight data)."""


def read_tlog(path: str | Path) -> list:
    """(unix time [s], message) of every decodable frame of a tlog. A log of
    whole records (what ``fly`` writes) is read record by record with the
    codec's frame decoder; one with a damaged record anywhere is read with
    pymavlink's own tlog reader, which resynchronises after it instead of
    stopping there. TlogError for a file that does not even start like a
    tlog (an 8-byte time stamp, then a MAVLink frame). The summary and the
    plots of a flight both read its log: the second read of an unchanged
    file is the first one's list."""
    path = Path(path)
    st = path.stat()
    return _read_tlog(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=2)
def _read_tlog(path: str, size: int, mtime_ns: int) -> list:
    with open(path, "rb") as f:
        data = f.read()
    if len(data) == 0:
        return []
    if len(data) < 9 or data[8] not in (0xFD, 0xFE):
        raise TlogError(f"{path}: not a MAVLink telemetry log (tlog): no MAVLink frame where its first one belongs")
    out = _whole_records(data)
    return out if out is not None else _read_resync(path)


def _whole_records(data: bytes) -> list | None:
    """The records of a tlog of whole, valid records; None at the first
    that is not one (a final record cut short by a killed writer is left
    out, as pymavlink's reader leaves it)."""
    from companion.mav.codec import Codec, frame_end

    codec = Codec(255, 190)
    out = []
    pos, n = 0, len(data)
    while pos + 9 <= n:
        if data[pos + 8] not in (0xFD, 0xFE):
            return None
        end = frame_end(data, pos + 8)
        if end is None or end > n:
            break
        m = codec.decode_frame(data[pos + 8 : end])
        if m is None:
            return None
        t = int.from_bytes(data[pos : pos + 8], "big") * 1.0e-6
        m._timestamp = t
        out.append((t, m))
        pos = end
    return out


def _read_resync(path: str) -> list:
    from pymavlink import mavutil

    # mavlogfile, not mavlink_connection: that one would run a file whose path has /bin/ in it.
    log = mavutil.mavlogfile(path)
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


def closest_pairs(positions: np.ndarray, chunk: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Per time step of ``positions`` (T, n, 3): the smallest distance between
    two helicopters [m] and the pair's indices (T, 2); in chunks of time so
    48 helicopters need no gigabyte."""
    steps, n = positions.shape[:2]
    dist = np.full(steps, math.inf)
    pair = np.zeros((steps, 2), dtype=int)
    if n < 2:
        return dist, pair
    iu = np.triu_indices(n, 1)
    for a in range(0, steps, chunk):
        p = positions[a : a + chunk]
        d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)[:, iu[0], iu[1]]
        k = np.argmin(d, axis=1)
        dist[a : a + chunk] = d[np.arange(len(k)), k]
        pair[a : a + chunk] = np.stack([iu[0][k], iu[1][k]], axis=1)
    return dist, pair


def breaches(t: np.ndarray, dist: np.ndarray, pair: np.ndarray, limit: np.ndarray, ids: list[int]) -> list[dict]:
    """Every stretch of time with two helicopters closer than the limit then
    in force: its start and end [s], the closest distance in it, the pair."""
    below = dist < limit
    out = []
    k = 0
    while k < len(t):
        if not below[k]:
            k += 1
            continue
        j = k
        while j + 1 < len(t) and below[j + 1]:
            j += 1
        w = k + int(np.argmin(dist[k : j + 1]))
        out.append(
            {
                "from_s": float(t[k]),
                "to_s": float(t[j]),
                "distance_m": float(dist[w]),
                "t_s": float(t[w]),
                "pair": [ids[pair[w, 0]], ids[pair[w, 1]]],
                "limit_m": float(limit[w]),
            }
        )
        k = j + 1
    return out


def summarize(
    out_dir: Path,
    scenario,
    formation,
    seed: int,
    wall_s: float,
    interrupted: bool = False,
    record=None,
    duration_s: float | None = None,
) -> dict:
    """The flight's summary. ``record`` (a ``flight.FlightRecord``) gives the
    formations flown and the commands sent; without it, the scenario's
    formation throughout. ``duration_s``: the flight's own (``fly
    --duration``), else the scenario's."""
    out_dir = Path(out_dir)
    messages = read_tlog(out_dir / "flight.tlog") if (out_dir / "flight.tlog").exists() else []
    ferr = status_series(messages, "ferr_m")
    gust = scenario.gust
    g0, g1 = (gust.start_s, gust.end_s) if gust is not None else (math.inf, math.inf)
    sitl = json.loads((out_dir / "sitl.json").read_text()) if (out_dir / "sitl.json").exists() else {}
    flown = _formations(record, formation, sitl.get("sim_time_s"))
    last = flown[-1]
    per: dict[str, dict] = {}
    for s in scenario.sysids:
        entry: dict = {"role": last["role_names"].get(str(s), _role_name(formation, s))}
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
    breach_list: list[dict] = []
    rows: list = []
    states = out_dir / "states.bin"
    steps = 0
    if states.exists():
        header, rec = read_state_log(states)
        steps = rec.shape[0]
        if steps:
            ids = list(header["sysids"])
            pos = np.stack([rec[:, 1 + 16 * k : 4 + 16 * k] for k in range(len(ids))], axis=1)
            dist, pair = closest_pairs(pos)
            t = rec[:, 0]
            k = int(np.argmin(dist))
            min_dist = {"distance_m": float(dist[k]), "t_s": float(t[k]), "pair": [ids[pair[k, 0]], ids[pair[k, 1]]]}
            limit = np.full(steps, formation.min_separation_m)
            for f in flown:
                limit[t >= f["from_s"]] = f["min_separation_m"]
            breach_list = breaches(t, dist, pair, limit, ids)
            length = duration_s if duration_s is not None else scenario.duration_s
            for n, f in enumerate(flown):
                f["rows"] = _rows(header, rec, scenario, f, formation if n == 0 else None, g1, length)
            rows = flown[0]["rows"]
    for f in flown:  # each formation's errors and closest pass over its own span
        f["helicopters"] = {}
        for s in scenario.sysids:
            series = ferr.get(s)
            if series is not None and series.size:
                inside = (series[:, 0] >= f["from_s"]) & (series[:, 0] < f["to_s"])
                f["helicopters"][str(s)] = {"role": f["role_names"].get(str(s)), **_stats(series[inside, 1])}
        if steps:
            inside = (t >= f["from_s"]) & (t < f["to_s"])
            if inside.any():
                k = int(np.flatnonzero(inside)[np.argmin(dist[inside])])
                f["min_distance"] = {
                    "distance_m": float(dist[k]),
                    "t_s": float(t[k]),
                    "pair": [ids[pair[k, 0]], ids[pair[k, 1]]],
                }
    misses = sum(v.get("lockstep_misses", 0) for v in sitl.get("vehicles", {}).values())
    sim_t = sitl.get("sim_time_s", steps / scenario.control_rate_hz if steps else 0.0)
    return {
        "scenario": scenario.file,
        "scenario_name": scenario.name,
        "formation": last["formation"],
        "formations": flown,
        "commands": record.commands if record is not None else [],
        "seed": seed,
        "duration_s": duration_s if duration_s is not None else scenario.duration_s,
        "simulated_s": sim_t,
        "wall_s": wall_s,
        "sim_to_wall": sim_t / wall_s if wall_s > 0 else None,
        "simulator_sim_to_wall": sitl.get("sim_to_wall"),
        "clock": sitl.get("clock"),
        "interrupted": interrupted,
        "lockstep_misses": misses,
        "min_separation_m": formation.min_separation_m,
        "min_distance": min_dist,
        # Two helicopters closer than the formation's min_separation_m, at the
        # start or at any moment: a breach (heliform-gcs fly exits with 3).
        "breach": bool(breach_list),
        "breaches": breach_list,
        "gust_s": [g0, g1] if gust is not None else None,
        "helicopters": per,
        "rows": rows,
    }


def _formations(record, formation, sim_time_s: float | None) -> list[dict]:
    """The formations flown, each with its span [from_s, to_s)."""
    if record is not None and record.formations:
        flown = [dict(f) for f in record.formations]
    else:
        flown = [
            {
                "from_s": 0.0,
                "formation": formation.file,
                "name": formation.name,
                "source": "scenario",
                "min_separation_m": formation.min_separation_m,
                "role_names": {str(s): _role_name(formation, s) for s in formation.roles},
            }
        ]
    end = sim_time_s if sim_time_s is not None else math.inf
    flown = [f for f in flown if f["from_s"] <= end] or flown[:1]
    for a, b in zip(flown, [*flown[1:], None], strict=True):
        a["to_s"] = b["from_s"] if b is not None else end
    return flown


def _rows(
    header: dict, rec: np.ndarray, scenario, flown: dict, formation, gust_end_s: float, duration_s: float
) -> list:
    """Row-by-row errors (groundstation/rows.py) of one formation flown, over
    its own span, with its own roles, after convergence: for the scenario's
    formation, after the gust (or after the first third of a flight without
    one); for a later one, after its transition. At 50 Hz. Rows with nothing
    after convergence yet have no peak (None)."""
    from groundstation.rows import rows_of_flight

    roles = formation.roles if formation is not None else _roles_of(flown.get("roles"))
    if not roles:
        return []
    a, b = flown["from_s"], flown["to_s"]
    if flown.get("source") == "scenario":
        after = gust_end_s if math.isfinite(gust_end_s) else duration_s / 3.0
    else:
        after = a + float((flown.get("plan") or {}).get("duration_s") or 0.0)
    inside = (rec[:, 0] >= a) & (rec[:, 0] < b)
    stride = max(1, round(scenario.control_rate_hz / 50.0))
    rows = rows_of_flight(header, rec[inside], roles, scenario.params, after, stride)
    for row in rows:
        row["after_s"] = round(after, 2)
    return rows


def _roles_of(table) -> dict:
    """A flight record's role table back to roles (empty if it is not one)."""
    from companion.mav.protocol import Role

    try:
        return {
            int(s): Role(int(r["scheme"]), tuple(int(v) for v in r["leaders"]), tuple(float(v) for v in r["desired"]))
            for s, r in (table or {}).items()
        }
    except (KeyError, TypeError, ValueError):
        return {}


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
    flown = summary.get("formations", [])
    tables = [(f, f.get("rows") or []) for f in flown] if flown else [({}, summary.get("rows", []))]
    for f, rows in tables:
        if len(tables) > 1 and rows:
            lines.append(f"rows of {Path(str(f['formation'])).name} ({f['from_s']:.1f} - {f['to_s']:.1f} s):")
        for row in rows:
            amp = row["amplification"]
            peak = "-" if row["peak_m"] is None else f"{row['peak_m']:.3f}"
            rms = "-" if row["rms_m"] is None else f"{row['rms_m']:.3f}"
            when = "after convergence" if row["peak_m"] is not None else "(nothing after convergence yet)"
            lines.append(
                f"{'  ' if len(tables) > 1 else ''}row {row['row']} ({len(row['helicopters'])} helicopters): "
                f"peak {peak} m, RMS {rms} m {when}" + ("" if amp is None else f", {amp:.2f}x the row ahead")
            )
    md = summary.get("min_distance")
    if md:
        lines.append(
            f"closest approach {md['distance_m']:.2f} m ({md['pair'][0]} and {md['pair'][1]} at "
            f"t = {md['t_s']:.1f} s); minimum separation {summary['min_separation_m']:g} m; "
            f"lockstep misses {summary['lockstep_misses']}"
        )
    if len(flown) > 1:
        lines.append("formations flown:")
        for f in flown:
            errs = [h.get("max_m") for h in f.get("helicopters", {}).values() if h.get("max_m") is not None]
            close = f.get("min_distance", {}).get("distance_m")
            plan = f.get("plan", {}).get("kind")
            lines.append(
                f"  {f['from_s']:6.1f} - {f['to_s']:6.1f} s  {Path(str(f['formation'])).name:24} ({f['source']}"
                + (f", plan {plan}" if plan else "")
                + ")"
                + (f"  max error {max(errs):.3f} m" if errs else "")
                + (f", closest {close:.2f} m" if close is not None else "")
            )
    for b in summary.get("breaches", []):
        lines.append(
            f"BREACH: helicopters {b['pair'][0]} and {b['pair'][1]} {b['distance_m']:.2f} m apart at t = "
            f"{b['t_s']:.2f} s, closer than min_separation_m = {b['limit_m']:g} (from {b['from_s']:.2f} to "
            f"{b['to_s']:.2f} s)"
        )
    return "\n".join(lines)
