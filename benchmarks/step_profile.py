"""Where a simulated step's time goes, per process, in a real lockstep flight.

    python benchmarks/step_profile.py [SCENARIO] [--duration 20] [--rate 250] [--tree DIR]

``--tree DIR`` flies the code of another checkout (e.g. an older commit from
``git worktree add --detach DIR COMMIT``), for a before-and-after profile
with the same profiler in the same window.

Flies the scenario with ``heliform-gcs fly`` as a user would, and once it is
flying attaches the sampling profiler py-spy (the ``profile`` extra) to the
simulator, to every companion and to the ground station, each sampled with
its idle time included. Every sample is put in one category by the innermost
frame that names one (the controller's numerics, MAVLink decode and encode,
socket sends and receives, status traffic, the simulated world, waiting in
select/sleep), and the first table gives, per process kind, the wall time per
simulated 10 ms step that each category takes.

Sampling sees Python frames only: a socket call is charged to the Python
function that makes it, and a numba kernel to the function that calls it.
The ground station's receive waits in its socket's time-out, so it is
counted as waiting. The fractions are what a sampling profiler measures; the absolute figures
scale with the machine's load, the fractions much less.

A sampler's busy time is not CPU time: a process that is runnable but
preempted (on two cores, every datagram that wakes one of seven processes
preempts another) is sampled as busy where it stands, most often in the
socket call whose wake-up preempted it. So the second table is CPU time:
each process's own from /proc over the same window, split in the shares
of the phases of its loop that the companion and the simulator count
themselves when ``HELIFORM_CPU_PHASES=1`` (their thread's CPU clock read
at every switch of phase, ``companion.core.perf``), set here for the
flight; those shares are over the whole loop, the start gate's couple of
seconds included. A tree from before that count has the /proc totals only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCENARIO = ROOT / "configs" / "paper_triangle6.yaml"

# (category, pattern on "function (file:line)"), innermost match wins. The
# order only matters within one frame; most frames match at most one.
CATEGORIES: tuple[tuple[str, re.Pattern], ...] = (
    ("wait", re.compile(r"^(EpollSelector\.select|select|poll|sleep|wait) |selectors\.py|^GroundLink\.drain ")),
    ("controller", re.compile(r"companion/core/|companion/node/control_step|_update \(companion/node/process")),
    (
        "decode",
        re.compile(r"decode|parse_char|parse_buffer|StreamDecoder|_part |receive \(companion/node/vehicle_link"),
    ),
    ("encode", re.compile(r"encode|pack|_frame |_build |sign|input_to_controls|_message\.__init__")),
    ("status", re.compile(r"status|_report|_heartbeat|_texts|_housekeeping|_timing")),
    # The simulator's telemetry builds its frames (encode, above) and sends
    # them in one function: what is left of it is its sends.
    ("send", re.compile(r"send|sendto|publish|broadcast|telemetry |repeat_state")),
    ("receive", re.compile(r"recv|drain|_pump")),
    ("world", re.compile(r"sim_backend/(world|plant|wind|hoverhold|checks)\.py|World\.")),
    ("log", re.compile(r"write|TlogWriter|statelog")),
)
ORDER = ("controller", "decode", "encode", "send", "receive", "status", "world", "log", "other", "wait")


def categorize(frames: list[str]) -> str:
    for frame in reversed(frames):
        for name, pattern in CATEGORIES:
            if pattern.search(frame):
                return name
    return "other"


def kind(name: str) -> str:
    return "companion" if name.startswith("companion") else name


def usage(pid: int) -> tuple[float, int, int] | None:
    """A live process's CPU seconds (user and system, all its threads), and
    its threads' voluntary (they waited: each one a wake-up to come) and
    involuntary (preempted) context switches, from /proc; None once it is
    gone or a zombie (it has ended; its parent has not reaped it yet)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        if fields[0] == "Z":
            return None
        woke = preempted = 0
        for task in Path(f"/proc/{pid}/task").iterdir():
            for line in (task / "status").read_text().splitlines():
                if line.startswith("voluntary_ctxt_switches:"):
                    woke += int(line.split()[1])
                elif line.startswith("nonvoluntary_ctxt_switches:"):
                    preempted += int(line.split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), woke, preempted


def profile(scenario: Path, duration: float, rate: int, folder: Path, base_port: int, tree: Path = ROOT) -> dict:
    spy = shutil.which("py-spy")
    if spy is None:
        raise SystemExit("step_profile: py-spy is not installed (pip install -e '.[profile]')")
    out = folder / "flight"
    cmd = [sys.executable, "-m", "groundstation.cli", "fly", str(scenario), "--out", str(out)]
    cmd += ["--no-progress", "--duration", str(duration), "--base-port", str(base_port)]
    # ``python -m`` imports from its working folder first, and the children
    # inherit it: the flight runs the tree's code.
    env = dict(os.environ, HELIFORM_CPU_PHASES="1")
    log_path = folder / "fly.log"
    with open(log_path, "w") as log_file:
        fly = subprocess.Popen(cmd, cwd=tree, stdout=log_file, stderr=subprocess.STDOUT, env=env)
    info_path = out / "flight.json"
    info: dict = {}
    # Attach once the flight flies: the kernels' load and the role handshake
    # are start-up, not steps.
    while fly.poll() is None:
        try:
            info = json.loads(info_path.read_text())
        except (OSError, ValueError):
            info = {}
        if info.get("state") == "flying":
            break
        time.sleep(0.1)
    spies = {}
    for name, pid in info.get("pids", {}).items():
        raw = folder / f"{name}.txt"
        raw_out = ("--format", "raw", "--output", str(raw))
        spies[name] = (
            subprocess.Popen(
                [spy, "record", "--pid", str(pid), "--idle", "--nonblocking", "--rate", str(rate), *raw_out],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            ),
            raw,
        )
    # CPU of every process over the window the profiler sees: from attaching
    # until the simulator's last step (its process ends then).
    pids = info.get("pids", {})
    first = {name: usage(pid) for name, pid in pids.items()}
    last = dict(first)
    while fly.poll() is None:
        if "sitl" in pids and usage(pids["sitl"]) is not None:
            for name, pid in pids.items():
                now = usage(pid)
                if now is not None:
                    last[name] = now
        time.sleep(0.1)
    log = log_path.read_text()
    for p, _raw in spies.values():
        p.wait(timeout=60)
    if fly.returncode != 0:
        raise SystemExit(f"step_profile: the flight failed:\n{log[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    sitl = json.loads((out / "sitl.json").read_text())
    steps = round(summary["simulated_s"] * 100.0)
    flying_wall = summary["simulated_s"] / sitl["sim_to_wall"]
    cpu = {"sitl": sitl.get("cpu_s", 0.0)}
    phases: dict[str, Counter] = defaultdict(Counter)
    phases["sitl"].update(sitl.get("cpu_phases_s", {}))
    for s in summary["helicopters"]:
        comp = json.loads((out / f"companion{s}.json").read_text())
        cpu[f"companion{s}"] = comp.get("cpu_s", 0.0)
        phases["companion"].update(comp.get("cpu_phases_s", {}))
    # (CPU s, wake-ups, preemptions) of each process over the window.
    window = {
        name: tuple(b - a for a, b in zip(first[name], last[name], strict=True))
        for name in pids
        if first.get(name) is not None
    }
    samples: dict[str, Counter] = defaultdict(Counter)
    processes: Counter = Counter()
    for name, (_p, raw) in spies.items():
        if not raw.exists():
            continue
        processes[kind(name)] += 1
        for line in raw.read_text().splitlines():
            stack, _, n = line.rpartition(" ")
            if not n.isdigit():
                continue
            frames = stack.split(";")
            # The main thread only (its stacks start at the module's entry;
            # an idle helper thread would count its waits a second time),
            # and the flight only (not the ground station's plots after it).
            if not frames[0].startswith("_run_module_as_main") or any("_plot " in f for f in frames):
                continue
            samples[kind(name)][categorize(frames)] += int(n)
    return {
        "steps": steps,
        "flying_wall_s": flying_wall,
        "rate_hz": rate,
        "processes": dict(processes),
        "samples": {k: dict(v) for k, v in samples.items()},
        "cpu_s": cpu,
        "window_usage": window,
        "cpu_phases_s": {k: dict(v) for k, v in phases.items() if v},
    }


def table(result: dict) -> str:
    """Per process kind: µs of wall per step in each category (a process's
    samples over its sampling rate, averaged over processes of the kind,
    divided by the steps), and its share of that process's non-waiting time."""
    steps, rate = result["steps"], result["rate_hz"]
    lines = []
    head = f"{'process':<10} {'category':<11} {'µs/step':>8} {'share of busy':>13}"
    lines.append(head)
    for k in ("sitl", "companion", "gcs"):
        counts = result["samples"].get(k)
        if not counts:
            continue
        n = result["processes"][k]
        busy = sum(v for c, v in counts.items() if c != "wait")
        for c in ORDER:
            if c not in counts:
                continue
            us = counts[c] / rate / n / steps * 1e6
            share = "" if c == "wait" else f"{100.0 * counts[c] / busy:12.1f}%"
            lines.append(f"{k:<10} {c:<11} {us:8.1f} {share:>13}")
        total = sum(counts.values()) / rate / n / steps * 1e6
        lines.append(f"{k:<10} {'(all)':<11} {total:8.1f}")
    lines += ["", cpu_table(result)]
    cpu = result["cpu_s"]
    comp = [v for s, v in cpu.items() if s.startswith("companion")]
    per_heli_ms = (sum(comp) + cpu["sitl"]) / max(len(comp), 1) / (steps / 100.0) * 1e3
    lines.append("")
    lines.append(
        f"{steps} steps in {result['flying_wall_s']:.1f} s of flying wall time "
        f"({1e6 * result['flying_wall_s'] / steps:.0f} µs per step); "
        f"CPU per helicopter per simulated second, its share of the simulator included: {per_heli_ms:.0f} ms"
    )
    return "\n".join(lines)


def cpu_table(result: dict) -> str:
    """Per process kind: CPU µs per step from /proc over the profiled window
    (averaged over the processes of the kind), and, where the processes
    counted their phases, that CPU split by phase in their shares; then
    each kind's wake-ups and preemptions per step."""
    steps = result["steps"]
    window = result.get("window_usage", {})
    phases = result.get("cpu_phases_s", {})
    lines = [f"{'process':<10} {'CPU phase':<13} {'µs/step':>8} {'share of CPU':>12}"]
    switches = []
    for k in ("sitl", "companion", "gcs"):
        own = [v for name, v in window.items() if kind(name) == k]
        if not own:
            continue
        per_step = sum(v[0] for v in own) / len(own) / steps * 1e6
        wakes = sum(v[1] for v in own) / len(own) / steps
        preempted = sum(v[2] for v in own) / len(own) / steps
        switches.append(f"{k:<10} {wakes:8.2f} wake-ups and {preempted:5.2f} preemptions per step")
        counted = phases.get(k, {})
        total = sum(counted.values())
        if total > 0:
            for name, v in sorted(counted.items(), key=lambda kv: -kv[1]):
                if v / total >= 0.0005:
                    lines.append(f"{k:<10} {name:<13} {per_step * v / total:8.1f} {100.0 * v / total:11.1f}%")
        lines.append(f"{k:<10} {'(all, /proc)':<13} {per_step:8.1f}")
    return "\n".join([*lines, "", *switches])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", help="scenario YAML (default: the tree's configs/paper_triangle6.yaml)")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    ap.add_argument("--rate", type=int, default=250, help="samples per second per process (default 250)")
    ap.add_argument("--base-port", type=int, default=31000, help="the flight's port block (default 31000)")
    ap.add_argument("--tree", metavar="DIR", default=str(ROOT), help="fly this checkout's code (default: this one)")
    ap.add_argument("--json", metavar="FILE", help="also write the raw counts here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(args.tree).resolve()
        scenario = Path(args.scenario).resolve() if args.scenario else tree / DEFAULT_SCENARIO.relative_to(ROOT)
        result = profile(scenario, args.duration, args.rate, Path(tmp), args.base_port, tree)
    print(table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
