"""``heliform-gcs campaign``: many seeded flights of one scenario.

Each flight is a whole ``heliform-gcs fly`` (the simulator and one companion
per helicopter as processes, real UDP MAVLink between them) with its own
seed. The seed draws what the scenario leaves to chance: the simulator's
parameter-uncertainty draws and its turbulence (``--seed``), and, from a
stream of its own, each helicopter's start offset within the scenario's
``campaign:`` bounds (``start_offset_m``, ``start_yaw_deg``). A flight's
folder holds the scenario it flew (``scenario.yaml``, with the files it
names beside it), so any row can be flown again on its own.

One row per flight goes to ``rows.jsonl`` as soon as the flight ends, and
``rows.csv``, ``summary.txt``/``summary.md`` and ``distributions.png`` are
written from the rows at the end. Seeds with a row are not flown again: an
interrupted campaign goes on where it stopped. Flights run side by side on
this machine (``--jobs``), each in its own block of UDP ports, or on a
dask.distributed cluster (``--scheduler``), where each flight is a whole
multi-process SITL flight on the worker that runs it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.config.loader import load_yaml
from companion.config.scenario import Scenario, load_scenario
from companion.mav.protocol import COMPANION_PORT_OFFSET
from groundstation.flight import EXIT_BREACH, TEXT_KINDS
from groundstation.formation import formation_of

# The start offsets' own random stream: apart from the simulator's, whose
# SeedSequence(seed) draws the uncertainty and the turbulence, so adding
# offsets leaves a seed's draws there as they were.
START_STREAM = 0x68656C69
GUST_TAIL_S = 5.0  # the gust peak counts this long after the gust ends: the error lags the force
MAX_SEEDS = 100_000
# A row's status for a flight flown to its end: "breach" (it came closer than
# min_separation_m) is a result, in the tables with the others.
FLOWN = ("ok", "breach")
PORT_RETRIES = 3  # a port block taken meanwhile (another program): another block, this many times


class CampaignError(ValueError):
    """A campaign that cannot start; the message says why."""


FAULT_KINDS = ("exited", "silent", "simulator", "stalled", "fault")
WARNING_KINDS = (*(kind for kind, _ in TEXT_KINDS), "warning")  # the kinds of a process's warnings


def parse_seeds(text: str) -> list[int]:
    """``1-100``, ``7``, ``1,5,10-12``: the seeds, in order, each once."""
    seeds: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise CampaignError(f"--seeds {text}: {part!r} is not a seed or a range A-B of seeds") from None
        if a < 0 or b < a:
            raise CampaignError(f"--seeds {text}: {part!r}: seeds are integers >= 0, ranges A-B with A <= B")
        if len(seeds) + b - a + 1 > MAX_SEEDS:
            raise CampaignError(f"--seeds {text}: more than {MAX_SEEDS} flights")
        seeds.extend(range(a, b + 1))
    return list(dict.fromkeys(seeds))


# ---------------------------------------------------------------- one flight


@dataclass(frozen=True)
class FlightSpec:
    """Everything one flight needs, to run here or on a dask worker: the
    files of its scenario as text (no shared file system needed)."""

    seed: int
    out_dir: str
    files: dict[str, str]  # name in the flight folder -> text; "scenario.yaml" is the one flown
    settle_s: float
    gust_s: tuple[float, float] | None
    leader: int
    sysids: tuple[int, ...]
    duration: float | None = None
    base_port: int | None = None  # None: a free block, found where the flight runs
    start_offset_max_m: float = 0.0


def start_offsets(scenario: Scenario, seed: int) -> dict[int, tuple[float, float, float, float]]:
    """sysid -> (north, east, down [m], yaw [deg]) added to its start for
    ``seed``: uniform within the scenario's campaign bounds, drawn in the
    vehicles' order; a ground start keeps its height."""
    spec = scenario.campaign
    rng = np.random.default_rng([START_STREAM, seed])
    out = {}
    for v in scenario.vehicles:
        d = rng.uniform(-1.0, 1.0, 4)
        dn, de, dd = (float(x) * spec.start_offset_m for x in d[:3])
        out[v.sysid] = (dn, de, dd if v.start == "air" else 0.0, float(d[3]) * spec.start_yaw_deg)
    return out


def flight_files(scenario: Scenario, seed: int) -> tuple[dict[str, str], float]:
    """The scenario as flown with ``seed`` (its starts moved), with the files
    it names, as texts; and the largest start offset [m]. JSON is YAML, so
    the scenario is written as JSON (exact floats, no dumper needed)."""
    doc = load_yaml(scenario.file)
    files: dict[str, str] = {}
    helicopter = Path(scenario.params_file)
    files["helicopter.yaml"] = helicopter.read_text(encoding="utf-8")
    doc["helicopter"] = "helicopter.yaml"
    if isinstance(scenario.formation, str):
        fp = Path(scenario.formation)
        fp = fp if fp.is_absolute() or fp.exists() else Path(scenario.file).parent / fp
        files["formation.yaml"] = fp.read_text(encoding="utf-8")
        doc["formation"] = "formation.yaml"
    doc["seed"] = seed
    offsets = start_offsets(scenario, seed)
    largest = 0.0
    for raw, v in zip(doc["vehicles"], scenario.vehicles, strict=True):
        dn, de, dd, dy = offsets[v.sysid]
        raw["north_m"] = v.north_m + dn
        raw["east_m"] = v.east_m + de
        if v.start == "air":
            raw["down_m"] = v.down_m + dd
        raw["yaw_deg"] = v.yaw_deg + dy
        largest = max(largest, math.sqrt(dn * dn + de * de + dd * dd))
    files["scenario.yaml"] = (
        f"# {Path(scenario.file).name} as a campaign flies it with seed {seed} (start offsets drawn)\n"
        + json.dumps(doc, indent=1)
        + "\n"
    )
    return files, largest


def _free_block(sysids: tuple[int, ...]) -> int:
    from groundstation.flight import ports_in_use

    for _ in range(200):
        base = random.randrange(20000, 32000, 10)  # below Linux's ephemeral ports (32768 on)
        if not ports_in_use(base, sysids):
            return base
    raise CampaignError("no free block of UDP ports on 127.0.0.1 for a flight")


def fly_one(spec: FlightSpec, register: Callable[[subprocess.Popen | None], None] | None = None) -> dict:
    """Fly one seed with ``heliform-gcs fly`` in a process of its own and
    return its row. Never raises: a flight that fails is a row that says
    why. ``register`` gets the running process (None when it ended), so
    that a campaign stopped meanwhile can stop it."""
    t0 = time.monotonic()
    out = Path(spec.out_dir)
    row: dict = {"seed": spec.seed, "status": "failed", "failure": None, "host": socket.gethostname()}
    try:
        if out.exists():  # a flight that was interrupted: fly it anew, from an empty folder
            shutil.rmtree(out)
        out.mkdir(parents=True)
        for name, text in spec.files.items():
            (out / name).write_text(text, encoding="utf-8")
        base = spec.base_port
        for attempt in range(PORT_RETRIES + 1):
            if base is None or attempt > 0:
                base = _free_block(spec.sysids)
            code = _run_fly(spec, out, base, register)
            if code == 2 and "already in use" in _tail(out / "fly.log"):
                continue  # someone took a port of the block meanwhile: another block
            break
        row["base_port"] = base
        if code == 130 or code < 0:  # stopped by the campaign: no row, a later run flies it again
            row["status"] = "interrupted"
            row["failure"] = "interrupted"
            return row
        # fly's 3 is a flight that flew to its end and breached separation:
        # a result of the seed, counted in its own column, not a failure.
        if code not in (0, EXIT_BREACH):
            row["failure"] = f"heliform-gcs fly exited with code {code}: {_tail(out / 'fly.log')}"
        row.update(flight_metrics(spec, out))
        if code in (0, EXIT_BREACH) and row.get("failure") is None:
            row["status"] = "ok" if code == 0 else "breach"
    except Exception as exc:  # a row, never a crashed campaign
        row["failure"] = row.get("failure") or f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.monotonic() - t0
    row["start_offset_max_m"] = spec.start_offset_max_m
    row["flight_dir"] = str(out)
    return row


def _run_fly(spec: FlightSpec, out: Path, base: int, register) -> int:
    args = [
        sys.executable,
        "-m",
        "groundstation.cli",
        "fly",
        str(out / "scenario.yaml"),
        "--out",
        str(out),
        "--seed",
        str(spec.seed),
        "--base-port",
        str(base),
        "--no-progress",
        "--no-plots",
        "--gcs-out",
        "none",  # side by side, flights would mix in a watcher's ground station
    ]
    if spec.duration is not None:
        args += ["--duration", repr(float(spec.duration))]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    with (out / "fly.log").open("w") as log:
        # Its own session: a Ctrl-C at the terminal reaches the campaign,
        # which stops the flight in order (SIGTERM: it stops its children).
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, cwd=out, env=env, start_new_session=True)
        if register is not None:
            register(proc)
        try:
            return proc.wait()
        finally:
            if register is not None:
                register(None)


def _tail(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except OSError:
        return ""
    errors = [ln for ln in lines if ln.startswith("heliform-gcs:")]
    return (errors or lines or [""])[-1]


def _err_stats(series: np.ndarray | None, t_from: float, t_to: float = math.inf) -> tuple[float | None, float | None]:
    if series is None or series.size == 0:
        return None, None
    t, v = series[:, 0], series[:, 1]
    v = v[(t >= t_from) & (t <= t_to) & np.isfinite(v)]
    if v.size == 0:
        return None, None
    return float(np.sqrt(np.mean(v * v))), float(np.max(np.abs(v)))


def flight_metrics(spec: FlightSpec, out: Path) -> dict:
    """The row's numbers from a flight folder: formation errors after
    ``settle_s`` per follower and the worst, the gust peak, the closest
    approach, holds and what went wrong (from summary.json and the tlog)."""
    from groundstation.analysis import read_tlog, status_series

    row: dict = {}
    summary_path = out / "summary.json"
    if not summary_path.exists():
        return row
    summary = json.loads(summary_path.read_text())
    ferr = status_series(read_tlog(out / "flight.tlog"), "ferr_m") if (out / "flight.tlog").exists() else {}
    followers = {}
    for key in summary.get("helicopters", {}):
        s = int(key)
        if s == spec.leader:
            continue
        rms, peak = _err_stats(ferr.get(s), spec.settle_s)
        gust = _err_stats(ferr.get(s), spec.gust_s[0], spec.gust_s[1] + GUST_TAIL_S)[1] if spec.gust_s else None
        followers[str(s)] = {"rms_m": rms, "max_m": peak, "gust_peak_m": gust}

    def worst(key: str) -> float | None:
        vals = [f[key] for f in followers.values() if f[key] is not None]
        return max(vals) if vals and len(vals) == len(followers) else None

    md = summary.get("min_distance") or {}
    events = summary.get("events", [])
    # Faults of the processes (an exit, a silence, the simulator's end), and
    # the warnings they sent (holds, failsafes, re-inits, lost links,
    # refusals); a companion's return, a command and a scheduled change are
    # neither. A summary of an older flight has no kinds: its lines as before.
    problems = [
        e["what"] for e in events if e.get("kind") in FAULT_KINDS or ("kind" not in e and " is back" not in e["what"])
    ]
    warnings = [e for e in events if e.get("kind") in WARNING_KINDS]
    helis = summary.get("helicopters", {}).values()
    row.update(
        {
            "simulated_s": summary.get("simulated_s"),
            "sim_to_wall": summary.get("sim_to_wall"),
            "rms_m": worst("rms_m"),
            "max_m": worst("max_m"),
            "gust_peak_m": worst("gust_peak_m"),
            "min_distance_m": md.get("distance_m"),
            "min_separation_m": summary.get("min_separation_m"),
            "holds": sum(int(h.get("holds", 0)) for h in helis),
            "lockstep_misses": summary.get("lockstep_misses", 0),
            "breaches": len(summary.get("breaches") or []),
            "failures": len(problems),
            "warnings": len(warnings),
            "events": problems + [e["what"] for e in warnings],
            "followers": followers,
        }
    )
    if summary.get("interrupted"):
        row["failure"] = row.get("failure") or "interrupted"
    return row


# ---------------------------------------------------------------- the campaign


ROW_COLUMNS = (
    "seed",
    "status",
    "rms_m",
    "max_m",
    "gust_peak_m",
    "min_distance_m",
    "holds",
    "breaches",
    "failures",
    "warnings",
    "lockstep_misses",
    "wall_s",
    "sim_to_wall",
    "simulated_s",
    "start_offset_max_m",
    "failure",
    "base_port",
    "host",
    "flight_dir",
)
# The distribution table: (row key, heading, format).
TABLE = (
    ("rms_m", "RMS error after settling, worst follower [m]", "{:.3f}"),
    ("max_m", "max error after settling, worst follower [m]", "{:.3f}"),
    ("gust_peak_m", "gust peak error, worst follower [m]", "{:.3f}"),
    ("min_distance_m", "closest approach [m]", "{:.2f}"),
    ("holds", "holds", "{:.0f}"),
    ("breaches", "separation breaches", "{:.0f}"),
    ("failures", "failures (companion exits, silences, simulator exit)", "{:.0f}"),
    ("warnings", "warnings (holds, failsafes, re-inits, lost links, refusals)", "{:.0f}"),
    ("wall_s", "wall time per flight [s]", "{:.1f}"),
)


@dataclass
class Campaign:
    scenario: Scenario
    seeds: list[int]
    out: Path
    jobs: int = 1
    duration: float | None = None
    base_port: int | None = None
    scheduler: str | None = None
    retry_failed: bool = False
    progress: bool = True
    say: Callable[[str], None] = field(default=lambda text: print(f"heliform-gcs: {text}", flush=True))

    def __post_init__(self) -> None:
        self.leader = self.scenario.group_leader
        self.formation = formation_of(self.scenario)  # a bad formation fails before any flight
        duration = self.duration if self.duration is not None else self.scenario.duration_s
        self.settle_s = self.scenario.campaign.settle_for(duration)
        if self.settle_s >= duration:
            raise CampaignError(
                f"campaign.settle_s ({self.settle_s:g} s) must be before the end of the flight "
                f"({duration:g} s): a shorter settle_s, or a longer --duration"
            )
        if self.jobs < 1:
            raise CampaignError(f"--jobs must be >= 1 (got {self.jobs})")
        self.rows_path = self.out / "rows.jsonl"
        self._procs: set[subprocess.Popen] = set()
        self._lock = threading.Lock()
        self._stopping = False

    # -------------------------------------------------- files

    def manifest(self) -> dict:
        text = Path(self.scenario.file).read_bytes()
        return {
            "scenario": str(Path(self.scenario.file).resolve()),
            "scenario_sha256": hashlib.sha256(text).hexdigest(),
            "duration_s": self.duration if self.duration is not None else self.scenario.duration_s,
        }

    def _check_manifest(self) -> None:
        path = self.out / "campaign.json"
        mine = self.manifest()
        if path.exists():
            try:
                theirs = json.loads(path.read_text())
            except ValueError:
                theirs = None
            if not isinstance(theirs, dict) or {k: theirs.get(k) for k in mine} != mine:
                raise CampaignError(
                    f"{self.out} holds a campaign of another scenario or duration "
                    f"({path}); choose another --out, or remove that folder"
                )
        self.out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(mine, indent=1))

    def read_rows(self) -> dict[int, dict]:
        """The rows already written, by seed; a line cut short by a stop is dropped."""
        rows: dict[int, dict] = {}
        if not self.rows_path.exists():
            return rows
        broken = 0
        for line in self.rows_path.read_text().splitlines():
            try:
                row = json.loads(line)
                rows[int(row["seed"])] = row
            except (ValueError, KeyError, TypeError):
                broken += 1
        if broken:
            self.say(f"{self.rows_path}: {broken} unreadable line(s) dropped (a campaign stopped mid-write)")
            self._rewrite(rows)
        return rows

    def _rewrite(self, rows: dict[int, dict]) -> None:
        tmp = self.rows_path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(_json_line(rows[s]) for s in sorted(rows)))
        tmp.replace(self.rows_path)

    def _append(self, row: dict) -> None:
        with self.rows_path.open("a") as f:
            f.write(_json_line(row))
            f.flush()
            os.fsync(f.fileno())

    def spec(self, seed: int, base_port: int | None) -> FlightSpec:
        files, largest = flight_files(self.scenario, seed)
        gust = self.scenario.gust
        return FlightSpec(
            seed=seed,
            out_dir=str((self.out / "flights" / f"seed-{seed}").resolve()),
            files=files,
            settle_s=self.settle_s,
            gust_s=(gust.start_s, gust.end_s) if gust is not None else None,
            leader=self.leader,
            sysids=self.scenario.sysids,
            duration=self.duration,
            base_port=base_port,
            start_offset_max_m=largest,
        )

    # -------------------------------------------------- running

    def run(self) -> int:
        """Fly every seed without a row; 0 when done, 130 when stopped."""
        self._check_manifest()
        rows = self.read_rows()
        if self.retry_failed:
            failed = [s for s, r in rows.items() if r.get("status") not in FLOWN and s in self.seeds]
            for s in failed:
                del rows[s]
            if failed:
                self._rewrite(rows)
        todo = [s for s in self.seeds if s not in rows]
        done_before = len(self.seeds) - len(todo)
        where = f"on {self.scheduler}" if self.scheduler else f"{self.jobs} at a time"
        self.say(
            f"campaign of {self.scenario.name}: {len(self.seeds)} seeds, {done_before} already flown, "
            f"{len(todo)} to fly ({where}); rows in {self.rows_path}"
        )
        bar = CampaignProgress(len(self.seeds), done_before, self.jobs) if self.progress else None
        stopped = False
        started, t0 = time.time(), time.monotonic()
        if todo:
            # Every flight's scenario is checked here, before any flies.
            for s in todo[:1]:
                load_scenario_text(self.spec(s, None).files, self.out / ".check")
            try:
                if self.scheduler:
                    self._run_dask(todo, rows, bar)
                else:
                    self._run_local(todo, rows, bar)
            except KeyboardInterrupt:
                stopped = True
                self._stop_all()
        if bar is not None:
            bar.close()
        flown = len(rows) - done_before
        if flown > 0:
            self._record_session(started, time.monotonic() - t0, flown)
        self.write_reports(rows)
        if stopped:
            self.say(f"stopped; {len(rows)} of {len(self.seeds)} flights have rows; the same command goes on")
            return 130
        return 0

    def _on_row(self, row: dict, rows: dict[int, dict], bar) -> None:
        if row.get("status") == "interrupted":
            return  # no row: a later run flies it again
        rows[row["seed"]] = row
        self._append(row)
        if bar is not None:
            bar.update(row)
        if row["status"] == "breach":
            self.say(f"seed {row['seed']}: SEPARATION BREACH (closest {row.get('min_distance_m')} m)")
        elif row["status"] != "ok":
            self.say(f"seed {row['seed']}: failed: {row.get('failure')}")

    def _register(self, proc: subprocess.Popen | None, holder: list) -> None:
        with self._lock:
            if proc is None:
                if holder:
                    self._procs.discard(holder.pop())
                return
            holder.append(proc)
            self._procs.add(proc)
            if self._stopping:
                _terminate(proc)

    def _stop_all(self) -> None:
        with self._lock:
            self._stopping = True
            procs = list(self._procs)
        for p in procs:
            _terminate(p)

    def _slot_bases(self) -> list[int]:
        """One block of ports per parallel flight, kept apart."""
        from groundstation.flight import ports_in_use

        sysids = self.scenario.sysids
        stride = ((COMPANION_PORT_OFFSET + max(sysids) + 10) // 10) * 10
        if self.base_port is not None:
            bases = [self.base_port + k * stride for k in range(self.jobs)]
            top = bases[-1] + COMPANION_PORT_OFFSET + max(sysids)
            if bases[0] + min(sysids) < 1 or top > 65535:
                raise CampaignError(
                    f"--base-port {self.base_port}: the ports up to {top} it needs are outside 1..65535"
                )
            for b in bases:
                busy = ports_in_use(b, sysids)
                if busy:
                    raise CampaignError(
                        f"--base-port {self.base_port}: UDP port {busy[0]} of the block at {b} is already in use "
                        "on 127.0.0.1; choose another base port, or leave --base-port out to take free blocks"
                    )
            return bases
        for _ in range(200):
            first = random.randrange(20000, 32000 - self.jobs * stride, 10)
            bases = [first + k * stride for k in range(self.jobs)]
            if all(not ports_in_use(b, sysids) for b in bases):
                return bases
        raise CampaignError("no free blocks of UDP ports on 127.0.0.1 for the flights; try --base-port")

    def _run_local(self, todo: list[int], rows: dict[int, dict], bar) -> None:
        from groundstation.flight import prepare_kernels

        bases = self._slot_bases()
        # Once, here: side-by-side flights would otherwise compile the same kernels at once.
        prepare_kernels(self.scenario, self.say)
        free = list(bases)
        pending = list(todo)
        running: dict = {}
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            with ThreadPoolExecutor(max_workers=self.jobs) as pool:
                try:
                    while pending or running:
                        while pending and free:
                            seed, base = pending.pop(0), free.pop(0)
                            holder: list = []
                            fut = pool.submit(fly_one, self.spec(seed, base), lambda p, h=holder: self._register(p, h))
                            running[fut] = base
                        done, _ = wait(list(running), timeout=0.5, return_when=FIRST_COMPLETED)
                        for fut in done:
                            free.append(running.pop(fut))
                            self._on_row(fut.result(), rows, bar)
                        if bar is not None:
                            bar.tick()
                except KeyboardInterrupt:
                    pending.clear()
                    self._stop_all()
                    for fut in list(running):
                        with contextlib.suppress(Exception):
                            self._on_row(fut.result(), rows, bar)  # finished before the stop reached it
                    raise
        finally:
            signal.signal(signal.SIGTERM, old_term)

    def _run_dask(self, todo: list[int], rows: dict[int, dict], bar) -> None:
        client = dask_client(self.scheduler)
        try:
            futures = {}
            for seed in todo:
                fut = client.submit(fly_one, self.spec(seed, None), key=f"heliform-flight-{seed}-{os.urandom(4).hex()}")
                futures[fut] = seed
            from distributed import as_completed

            try:
                for fut in as_completed(list(futures)):
                    seed = futures[fut]
                    try:
                        row = fut.result()
                    except Exception as exc:  # the worker died under it, or could not run it
                        row = {"seed": seed, "status": "failed", "failure": f"dask: {type(exc).__name__}: {exc}"}
                    self._on_row(row, rows, bar)
            except KeyboardInterrupt:
                client.cancel(list(futures))
                raise
        finally:
            client.close()

    # -------------------------------------------------- reports

    @property
    def sessions_path(self) -> Path:
        return self.out / "sessions.jsonl"

    def _record_session(self, started_unix_s: float, wall_s: float, flights: int) -> None:
        """One line per run of the command that flew something: when, how
        many flights, how they ran and the wall time (a resumed campaign's
        wall time is the sum of its sessions')."""
        where = self.scheduler or f"{self.jobs} at a time"
        entry = {"started_unix_s": started_unix_s, "flights": flights, "ran": where, "wall_s": wall_s}
        with self.sessions_path.open("a") as f:
            f.write(json.dumps(entry) + "\n")
        self.say(f"{flights} flights in {wall_s:.0f} s wall ({wall_s / flights:.1f} s a flight, {where})")

    def read_sessions(self) -> list[dict]:
        if not self.sessions_path.exists():
            return []
        out = []
        for line in self.sessions_path.read_text().splitlines():
            with contextlib.suppress(ValueError):
                entry = json.loads(line)
                if isinstance(entry, dict) and isinstance(entry.get("wall_s"), int | float):
                    out.append(entry)
        return out

    def write_reports(self, rows: dict[int, dict]) -> list[Path]:
        ordered = [rows[s] for s in sorted(rows)]
        paths = [write_csv(self.out / "rows.csv", ordered)]
        stats = distribution(ordered)
        sessions = self.read_sessions()
        if sessions:
            stats["wall_s"] = sum(e["wall_s"] for e in sessions)
            stats["sessions"] = len(sessions)
        table = format_table(stats, self.scenario.name)
        (self.out / "summary.txt").write_text(table + "\n")
        (self.out / "summary.md").write_text(markdown_table(stats) + "\n")
        (self.out / "summary.json").write_text(json.dumps(_finite(stats), indent=1))
        paths += [self.out / "summary.txt", self.out / "summary.md", self.out / "summary.json"]
        print(table, flush=True)
        try:
            paths.append(plot_distributions(ordered, self.out / "distributions.png", self.scenario.name))
        except ImportError:
            self.say("plots of the distributions need matplotlib: pip install 'heliform[plot]' (tables written)")
        except ValueError as exc:  # nothing to plot yet
            self.say(f"no plots: {exc}")
        return paths


def load_scenario_text(files: dict[str, str], where: Path) -> Scenario:
    """The scenario of a flight's files, validated as ``fly`` will read it."""
    where.mkdir(parents=True, exist_ok=True)
    try:
        for name, text in files.items():
            (where / name).write_text(text, encoding="utf-8")
        scenario = load_scenario(where / "scenario.yaml")
        formation_of(scenario)
        return scenario
    finally:
        shutil.rmtree(where, ignore_errors=True)


def _terminate(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGTERM)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def dask_client(address: str, timeout: str = "20s"):
    """A dask.distributed client of ``address``, or a CampaignError that says
    what is missing (the optional extra, or a scheduler that answers)."""
    try:
        from distributed import Client
    except ImportError:
        raise CampaignError(
            "--scheduler needs dask.distributed, which is not installed: pip install 'heliform[campaign]'"
        ) from None
    try:
        return Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise CampaignError(f"--scheduler {address}: no dask scheduler answers there ({exc})") from None


def _json_line(row: dict) -> str:
    return json.dumps(_finite(row), allow_nan=False, sort_keys=False) + "\n"


def _finite(data):
    from groundstation.flight import finite_or_none

    return finite_or_none(data)


def write_csv(path: Path, rows: list[dict]) -> Path:
    """One line per flight: the row's columns, then each follower's RMS, max
    and gust peak (``rms_m.2``, ...)."""
    import csv

    followers = sorted({k for r in rows for k in (r.get("followers") or {})}, key=int)
    extra = [f"{m}.{s}" for s in followers for m in ("rms_m", "max_m", "gust_peak_m")]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*ROW_COLUMNS, *extra])
        for r in rows:
            per = r.get("followers") or {}
            values = [r.get(c) for c in ROW_COLUMNS]
            values += [per.get(s, {}).get(m) for s in followers for m in ("rms_m", "max_m", "gust_peak_m")]
            w.writerow(["" if v is None else v for v in values])
    return path


def table_rows(rows: list[dict]) -> list[tuple[str, str, str]]:
    """The distribution table's lines: the worst follower's quantities, then
    each follower's RMS error after settling (``rms_m.N``)."""
    followers = sorted({k for r in rows for k in (r.get("followers") or {})}, key=int)
    per = [(f"rms_m.{s}", f"RMS error after settling, follower {s} [m]", "{:.3f}") for s in followers]
    return [*TABLE[:1], *per, *TABLE[1:]]


def _value(row: dict, key: str):
    if "." in key:
        name, s = key.split(".")
        return ((row.get("followers") or {}).get(s) or {}).get(name)
    return row.get(key)


def distribution(rows: list[dict]) -> dict:
    """Per table quantity over the flights that ended well: count, mean,
    standard deviation, min, median, 95th percentile, max; and the counts."""
    ok = [r for r in rows if r.get("status") in FLOWN]
    out: dict = {"flights": len(rows), "ok": len(ok), "failed": len(rows) - len(ok), "quantities": {}}
    for key, _, _ in table_rows(rows):
        v = np.array([_value(r, key) for r in ok if _value(r, key) is not None], dtype=float)
        if v.size == 0:
            out["quantities"][key] = {"n": 0}
            continue
        out["quantities"][key] = {
            "n": int(v.size),
            "mean": float(v.mean()),
            "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()),
            "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)),
            "max": float(v.max()),
        }
    sep = [r for r in ok if r.get("min_distance_m") is not None and r.get("min_separation_m") is not None]
    out["below_min_separation"] = sum(1 for r in sep if r["min_distance_m"] < r["min_separation_m"])
    out["with_holds"] = sum(1 for r in ok if (r.get("holds") or 0) > 0)
    return out


STAT_COLUMNS = ("mean", "std", "min", "median", "p95", "max")


def _cells(stats: dict, key: str, fmt: str) -> list[str]:
    q = stats["quantities"].get(key, {})
    return [fmt.format(q[c]) if q.get("n") else "-" for c in STAT_COLUMNS]


def _table_of(stats: dict) -> list[tuple[str, str, str]]:
    followers = sorted((k.split(".")[1] for k in stats["quantities"] if k.startswith("rms_m.")), key=int)
    return table_rows([{"followers": {s: {} for s in followers}}])


def format_table(stats: dict, name: str) -> str:
    lines = [
        f"campaign of {name}: {stats['flights']} flights, {stats['ok']} ended well, {stats['failed']} failed; "
        f"{stats['with_holds']} with holds, {stats['below_min_separation']} closer than the minimum separation"
    ]
    table = _table_of(stats)
    width = max(len(h) for _, h, _ in table)
    lines.append(f"{'':{width}} " + " ".join(f"{c:>8}" for c in STAT_COLUMNS))
    for key, heading, fmt in table:
        lines.append(f"{heading:{width}} " + " ".join(f"{c:>8}" for c in _cells(stats, key, fmt)))
    if "wall_s" in stats:
        lines.append(_wall_line(stats))
    return "\n".join(lines)


def _wall_line(stats: dict) -> str:
    s = stats["wall_s"]
    return f"campaign wall time {s:.0f} s ({s / 60:.1f} min) in {stats['sessions']} session(s)"


def markdown_table(stats: dict) -> str:
    lines = [
        "| quantity | " + " | ".join(STAT_COLUMNS) + " |",
        "| --- |" + " ---: |" * len(STAT_COLUMNS),
    ]
    for key, heading, fmt in _table_of(stats):
        lines.append(f"| {heading} | " + " | ".join(_cells(stats, key, fmt)) + " |")
    lines.append("")
    lines.append(
        f"{stats['flights']} flights, {stats['ok']} ended well, {stats['failed']} failed; "
        f"{stats['with_holds']} with holds; {stats['below_min_separation']} closer than the minimum separation."
    )
    if "wall_s" in stats:
        lines.append(_wall_line(stats) + ".")
    return "\n".join(lines)


def plot_distributions(rows: list[dict], path: Path, name: str) -> Path:
    """Histograms of the worst follower's RMS and max error after settling,
    the gust peak and the closest approach, and each follower's RMS as a box
    plot. ImportError without matplotlib; ValueError with no flight to show."""
    ok = [r for r in rows if r.get("status") in FLOWN]
    if not ok:
        raise ValueError("no flight ended well")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    panels = [
        ("rms_m", "RMS error after settling, worst follower [m]"),
        ("max_m", "max error after settling, worst follower [m]"),
        ("gust_peak_m", "gust peak error, worst follower [m]"),
        ("min_distance_m", "closest approach [m]"),
        ("wall_s", "wall time per flight [s]"),
    ]
    for ax, (key, label) in zip(axes.flat, panels, strict=False):
        v = [r[key] for r in ok if r.get(key) is not None]
        if v:
            ax.hist(v, bins=min(30, max(5, len(v) // 3)), color="tab:blue", alpha=0.8)
        else:
            ax.text(
                0.5,
                0.5,
                "no gust in this scenario" if key == "gust_peak_m" else "no values",
                ha="center",
                transform=ax.transAxes,
            )
        if key == "min_distance_m" and ok[0].get("min_separation_m") is not None:
            ax.axvline(ok[0]["min_separation_m"], color="tab:red", ls="--", label="minimum separation")
            ax.legend(fontsize=8)
        ax.set_xlabel(label, fontsize=9)
        ax.set_ylabel("flights")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax = axes.flat[5]
    followers = sorted({k for r in ok for k in (r.get("followers") or {})}, key=int)
    data = [
        [r["followers"][s]["rms_m"] for r in ok if (r["followers"].get(s) or {}).get("rms_m") is not None]
        for s in followers
    ]
    if followers:
        ax.boxplot(data)
        ax.set_xticks(range(1, len(followers) + 1), followers)
    ax.set_xlabel("follower")
    ax.set_ylabel("RMS error after settling [m]")
    fig.suptitle(f"{name}: {len(ok)} flights")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


class CampaignProgress:
    """One line: flights done of all, failures, and the time left at the
    pace so far (no dependency: a carriage return on a terminal, a line
    per flight elsewhere)."""

    def __init__(self, total: int, done: int, jobs: int, stream=sys.stderr) -> None:
        self.total, self.done, self.jobs, self.stream = total, done, jobs, stream
        self.start_done = done
        self.failed = 0
        self.t0 = time.monotonic()
        self.tty = stream.isatty()
        self.last = -math.inf
        self.show(force=True)

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row.get("status") not in FLOWN
        self.show(force=True)

    def tick(self) -> None:
        if self.tty and time.monotonic() - self.last >= 1.0:
            self.show()

    def show(self, force: bool = False) -> None:
        now = time.monotonic()
        self.last = now
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        elapsed = now - self.t0
        flown = self.done - self.start_done
        eta = f"{_hms(elapsed / flown * (self.total - self.done))} left" if flown else "-- left"
        line = f"[{bar}] {self.done}/{self.total} flights, {self.failed} failed, {_hms(elapsed)} so far, {eta}"
        if self.tty:
            self.stream.write("\r" + line)
        elif force:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    s = round(s)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def run_campaign(
    scenario_path: str,
    seeds: str,
    out: str | None = None,
    jobs: int = 1,
    duration: float | None = None,
    base_port: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    progress: bool = True,
) -> int:
    """``heliform-gcs campaign``: 0 when every seed has its row, 130 when stopped."""
    scenario = load_scenario(scenario_path)
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise CampaignError(f"--duration must be > 0 (got {duration})")
    folder = Path(out) if out else Path("campaigns") / Path(scenario.file).stem
    campaign = Campaign(
        scenario,
        parse_seeds(seeds),
        folder,
        jobs=jobs,
        duration=duration,
        base_port=base_port,
        scheduler=scheduler,
        retry_failed=retry_failed,
        progress=progress,
    )
    return campaign.run()


__all__ = [
    "Campaign",
    "CampaignError",
    "FlightSpec",
    "flight_files",
    "fly_one",
    "parse_seeds",
    "run_campaign",
    "start_offsets",
]
