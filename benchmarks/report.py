"""Regenerate docs/benchmarks.md from the benchmarks themselves.

    python benchmarks/report.py                 # every benchmark (about 15 minutes on 2 cores)
    python benchmarks/report.py --skip acados   # the acados comparison kept as it is (its extra is not installed)
    python benchmarks/report.py --campaign campaigns/paper100   # the campaign section from a flown campaign

Each section runs the documented command in a subprocess, as a user would,
and pastes its output under a line that says when and on what machine it
ran. Nothing in the document is typed by hand except the prose around the
tables, which states no figure of its own: the figures are the tables.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"


def machine(load: bool = True) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import numba

        nb = f"numba {numba.__version__}"
    except ImportError:
        nb = "no numba"
    text = f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {nb}"
    if load:
        avg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        text += f", load average {avg:.1f} at the start"
    return text


def run(cmd: str, cwd: Path) -> tuple[str, float]:
    t0 = time.perf_counter()
    r = subprocess.run(shlex.split(cmd), cwd=cwd, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t0
    out = (r.stdout + ("\n" + r.stderr if r.returncode else "")).rstrip()
    if r.returncode:
        out += f"\n(exit code {r.returncode})"
    return out, wall


def cpu_ticks(stat: str | None = None) -> tuple[int, int] | None:
    """(steal, total) of the cpu line of /proc/stat (or of ``stat``, its
    text), in clock ticks; None where there is no such file. Steal is the
    time a virtual machine's CPUs wanted to run and the hypervisor ran
    another guest: on a shared VM it can halve a benchmark's speed for
    minutes, more than any change. Guest time is already in user time and
    is not counted twice."""
    if stat is None:
        try:
            stat = Path("/proc/stat").read_text()
        except OSError:
            return None
    # user nice system idle iowait irq softirq steal (proc(5)); then guest time.
    ticks = [int(f) for f in stat.split("\n", 1)[0].split()[1:9]]
    return (ticks[7] if len(ticks) > 7 else 0), sum(ticks)


def stolen(before: tuple[int, int] | None, after: tuple[int, int] | None = None) -> str:
    """The stamp's "N % of the CPU time stolen" between ``before`` and
    ``after`` (cpu_ticks(); default: now), or "" when either is unknown."""
    after = cpu_ticks() if after is None else after
    if before is None or after is None or after[1] <= before[1]:
        return ""
    return f", {100 * (after[0] - before[0]) / (after[1] - before[1]):.0f} % of the CPU time stolen by the hypervisor"


def stamp(wall_s: float, since: tuple[int, int] | None = None) -> str:
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return f"*Ran {now} on {machine()}; {wall_s:.0f} s wall{stolen(since)}.*"


def commit_of(tree: str | Path) -> str:
    """The short commit a checkout is at ("unknown" outside git)."""
    r = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() or "unknown"


def flying_s(sitl: dict) -> float:
    """The simulator's flying wall time from its sitl.json; a tree older
    than that field gives it as the ratio of simulated to flying time."""
    if "flying_wall_s" in sitl:
        return sitl["flying_wall_s"]
    return sitl["sim_time_s"] / sitl["sim_to_wall"]


def default_flight(work: Path, before: Path | None = None, before_work: dict | None = None) -> tuple[str, float]:
    """The README's main job, timed end to end, three times (warm cache);
    with ``before`` (another checkout) its flights take turns with that
    tree's, so that the machine's drift hits both alike; with
    ``before_work`` (the default scenario's top-level keys as that tree
    had them) this tree also flies that tree's work in the turns, so that
    the machinery alone is compared."""
    trees = [("this", ROOT, [])] + ([("before", Path(before).resolve(), [])] if before else [])
    if before and before_work:
        from companion.config.scenario import load_scenario, scenario_with

        as_before = scenario_with(load_scenario(), before_work, work / "before_work.yaml")
        trees.append(("this*", ROOT, [as_before.file]))
    rows: dict[str, list] = {name: [] for name, _, _ in trees}
    t_total = 0.0
    for k in range(3):
        for i, (name, tree, scenario) in enumerate(trees):
            out_dir = work / f"fly-{i}-{k}"
            t0 = time.perf_counter()
            # cwd: ``python -m`` imports the tree's own code first.
            r = subprocess.run(
                [sys.executable, "-m", "groundstation.cli", "fly", *scenario, "--no-progress", "--out", str(out_dir)],
                cwd=tree,
                capture_output=True,
                text=True,
                timeout=3600,
            )
            wall = time.perf_counter() - t0
            t_total += wall
            if r.returncode:
                return r.stdout + r.stderr, t_total
            s = json.loads((out_dir / "summary.json").read_text())
            cpu = sum(json.loads(p.read_text()).get("cpu_s", 0.0) for p in out_dir.glob("companion*.json"))
            sitl = json.loads((out_dir / "sitl.json").read_text())
            flying = flying_s(sitl)
            row = (wall, wall - flying, flying, s["simulated_s"] / flying, cpu, sitl["cpu_s"], len(s["events"]))
            rows[name].append(row)
    lines = [
        "run  tree    command-to-summary s  around s  flying s  sim/wall flying  companions CPU s  simulator CPU s"
        "  fault events",
    ]
    for k in range(3):
        for name, _, _ in trees:
            wall, around, flying, ratio, cpu, sim_cpu, ev = rows[name][k]
            lines.append(
                f"{k + 1:3d}  {name:6s}  {wall:20.1f}  {around:8.1f}  {flying:8.1f}  {ratio:15.2f}  {cpu:16.1f}"
                f"  {sim_cpu:15.1f}  {ev:12d}"
            )
    # Medians of the three runs: command-to-summary, around, flying, companions' and simulator's CPU.
    med = {name: [sorted(r[j] for r in rows[name])[1] for j in (0, 1, 2, 4, 5)] for name, _, _ in trees}
    for name, _, _ in trees:
        wall, around, flying = med[name][:3]
        lines.append(
            f"median ({name}): command-to-summary {wall:.1f} s, around the flight {around:.1f} s, flying {flying:.1f} s"
        )
    if before:
        lines.append(f"before: {before}, commit {commit_of(before)}")
        names = ("command-to-summary", "around the flight", "flying", "companions CPU", "simulator CPU")
        for this in [name for name, _, _ in trees if name != "before"]:
            a, b = med[this], med["before"]
            ratios = ", ".join(f"{n} {y / x:.2f}x" for n, x, y in zip(names, a, b, strict=True))
            lines.append(f"before/{this}: {ratios}")
        if before_work:
            work_keys = json.dumps(before_work)
            lines.append(f"this*: this tree flying the before tree's work, the default scenario with {work_keys}")
    return "\n".join(lines), t_total


SECTIONS = {
    "prepare": (
        "Kernels on this machine: `heliform-companion prepare`",
        "heliform-companion prepare",
        "What a board user runs first: where the cache is, how long the kernels took to be ready "
        "(a load from a warm cache here), and the wall time of a few hundred controller updates per scheme.",
    ),
    "controller": (
        "Controller: cost per update (`python benchmarks/controller.py`)",
        "python benchmarks/controller.py",
        "Each (scheme, k_max, N_t) cell flies the in-process closed loop on the simulator's World for 10 s "
        "(1000 updates): the follower 1 m and 30 deg off its slot, leaders on their autopilot's hover-hold. "
        "C/GMRES flies alone for its own times, then again with the Newton baselines solving the same problem "
        "at the same states in the same period (their times, and the ratios). Medians and p99 are over the "
        "flight after the first update; kernel compilation or loading is timed before and excluded. The row "
        "marked `*` is the shipped default (its k_max and N_t, the default scenario's controller). "
        "`Eq.30/31` is the paper's FLOP formula as "
        "printed and `Table I` the paper's table: they disagree by about 3.5x, and Table I's numbers fit "
        'roughly (3994 + 60 k_max) N_t + const. The paper\'s "14.5 times" is a ratio of iteration counts '
        "(29 Newton iterations against k_max = 2), not of times; a warm-started, preconditioned Newton needs "
        "3-4 iterations per step at 100 Hz, which is why the measured ratios are smaller.",
    ),
    "sitl": (
        "SITL: simulated seconds per wall second (`heliform-sitl --bench`)",
        "heliform-sitl --bench",
        "The lockstep simulator alone, against a minimal client in a second process that answers every "
        "vehicle's step at once: the simulator's own cost per vehicle.",
    ),
    "scaling": (
        "Flights of 6 to 48 helicopters (`python benchmarks/flight_scaling.py`)",
        "python benchmarks/flight_scaling.py --sizes 6,12,24,48 --duration 10",
        "Whole lockstep flights through `heliform-gcs fly` (simulator, one companion process per helicopter, "
        "the ground station) of generated meshes, 10 simulated seconds each: wall time, simulated-to-wall "
        "ratio and CPU seconds per helicopter per simulated second (start-up included). The targets they are held "
        "against: 48 helicopters at 1x real time or faster, and 20 ms of CPU per helicopter per simulated second "
        "(its share of the simulator included).",
    ),
    "flight": (
        "The default flight (`heliform-gcs fly`)",
        None,
        "The README's main job three times on a warm cache: the paper's six helicopters, 100 s in lockstep. "
        '"command-to-summary" is the wall time of the whole command (its plots included); "flying" the '
        'simulator\'s, from the start gate to the last step; "around" the rest (starting the processes, '
        "assigning the roles, the summary and the plots). With `--profile-before DIR` the flights of that "
        "checkout take turns with this tree's, and the last lines give the ratios of the medians. With "
        "`--before-work KEYS` as well (that tree's defaults, as top-level keys of the default scenario in JSON), "
        "this tree also flies the default scenario with those keys in each turn (rows `this*`): the same work "
        "as the older tree's default flight, so that its ratios compare the machinery alone. The "
        "targets: flying at 10x real time or faster (10 s), and 15 s from the command to the summary.",
    ),
    "profile": (
        "Where a step goes, per process (`python benchmarks/step_profile.py`)",
        "python benchmarks/step_profile.py --duration 20",
        "The default flight for 20 simulated seconds with the sampling profiler py-spy (the `profile` extra) "
        "attached to every process once it flies. The first table is the sampler's: per process kind, µs of "
        "wall time per simulated step in each category and its share of the process's busy time. Busy is not "
        "CPU: on two cores every datagram that wakes one of the seven processes preempts another, and a "
        "preempted process is sampled as busy where it stands, most often in the socket call whose wake-up "
        "preempted it. The second table is CPU time: each process's own from /proc over the same window, "
        "split in the shares of the phases of its loop that the companion and the simulator count with "
        "`HELIFORM_CPU_PHASES=1` (docs/groundstation.md) over the whole loop, the start gate's 2 s included; "
        "then each process's wake-ups (it waited) and preemptions per step, all its threads counted. "
        "With `--profile-before DIR` (a checkout of an "
        "older commit, e.g. from `git worktree add --detach DIR COMMIT`) the same profile of that code "
        "follows (its CPU by /proc only, if it predates the phase count). The profiler's own sampling "
        "slows the flight; the CPU shares are what to read. Each tree is profiled once, one after the "
        "other, so the two trees' totals differ by the machine's drift as much as by their code: the "
        "default flight's medians above, taking turns, are the before-and-after of the whole.",
    ),
    "campaign": (
        "A 100-seed campaign of the paper's scenario (`heliform-gcs campaign`)",
        "heliform-gcs campaign configs/paper_triangle6.yaml --seeds 1-100 --jobs 2 --out campaigns/paper100",
        "One hundred seeded flights of the default scenario, two at a time on this machine, each the whole 100 s "
        "lockstep flight of six helicopters as separate processes over UDP. Each seed draws the followers' "
        "parameter uncertainty, the turbulence and the start offsets within the scenario's `campaign:` bounds "
        "(docs/campaigns.md); the gust is the same in every flight. The table is the campaign's own "
        "`summary.txt`, over the flights that ended well, with its wall time on the last line; the figure is "
        "its `distributions.png`. `python benchmarks/report.py --campaign DIR` takes both from a flown "
        "campaign's folder (flying one takes well over an hour here); without it this section is kept as it was.",
    ),
    "acados": (
        "The same OCP solved by acados (`python -m benchmarks.acados.compare`)",
        "python -m benchmarks.acados.compare --quick",
        "acados (SQP-RTI with HPIPM; the `acados` extra) and heliform's C/GMRES on the same l-alpha and l-l "
        "OCPs (model, outputs, weights, horizon, bounds), in one closed-loop run with the controllers taking "
        "turns, so machine drift hits all alike. `--quick` tries the short grid of configurations; without it "
        "every QP solver, condensing and integrator option is tried (benchmarks/acados/README.md).",
    ),
}

HEADER = """# Benchmarks

Every table below is generated by `python benchmarks/report.py`, which runs
the command named in each section and pastes what it printed, with the date
and the machine. This project's machines are 2-core shared VMs whose timings
drift by up to ±30 % between runs minutes apart (same code, same inputs), so
ratios are taken within one run, and a figure is only compared with figures
of the same table. Part of that drift is other guests: each stamp says how
much of the CPU time the hypervisor gave to them while the section ran
(its steal time in /proc/stat), which on these machines has gone from
nothing to half, and back, within minutes.
"""


CAMPAIGN_FIGURE = DOC.parent / "campaign_paper100.png"


def campaign_section(folder: Path, note: str | None = None) -> tuple[str, str]:
    """(the table, the stamp) of a flown campaign's folder, with ``note``
    (what else ran on the machine meanwhile) after the stamp; its figure is
    copied beside this document."""
    import shutil

    table = (folder / "summary.txt").read_text().rstrip()
    sessions = [json.loads(line) for line in (folder / "sessions.jsonl").read_text().splitlines() if line.strip()]
    first = min(e["started_unix_s"] for e in sessions)
    when = dt.datetime.fromtimestamp(first, dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    ran = ", ".join(sorted({e["ran"] for e in sessions}))
    shutil.copyfile(folder / "distributions.png", CAMPAIGN_FIGURE)
    wall = sum(e["wall_s"] for e in sessions)
    stamp_text = f"*Flown from {when} ({ran}) on {machine(load=False)}; {wall:.0f} s wall.*"
    if note:
        stamp_text += f" {note}"
    return f"{table}", stamp_text


def old_sections(path: Path) -> dict[str, str]:
    """The sections of the document as it is, by title: a section left out
    of this run (``--skip``, or the campaign without ``--campaign``) is kept."""
    if not path.exists():
        return {}
    out = {}
    for part in re.split(r"^## ", path.read_text(), flags=re.M)[1:]:
        title = part.split("\n", 1)[0].strip()
        out[title] = "## " + part.rstrip() + "\n"
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python benchmarks/report.py", description=__doc__.splitlines()[0])
    ap.add_argument("--skip", action="append", default=[], choices=sorted(SECTIONS), help="leave a section out")
    ap.add_argument(
        "--profile-before",
        metavar="DIR",
        help="also profile, and fly the default flight of, the checkout in DIR (before-and-after)",
    )
    ap.add_argument(
        "--before-work",
        metavar="JSON",
        type=json.loads,
        help="with --profile-before: the default scenario's top-level keys as that tree had them "
        "(JSON); this tree also flies that work in the default flight's turns",
    )
    ap.add_argument("--out", default=str(DOC), help=f"the document to write (default {DOC.relative_to(ROOT)})")
    ap.add_argument("--campaign", metavar="DIR", help="a flown campaign's folder for the campaign section")
    ap.add_argument("--campaign-note", metavar="TEXT", help="said after the campaign's stamp (e.g. what else ran)")
    args = ap.parse_args(argv)
    parts = [HEADER]
    kept = old_sections(Path(args.out))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for key, (title, cmd, prose) in SECTIONS.items():
            if key in args.skip or (key == "campaign" and not args.campaign):
                if title in kept:
                    parts.append(kept[title])
                continue
            print(f"running: {title}", file=sys.stderr)
            if key == "campaign":
                out, when = campaign_section(Path(args.campaign), args.campaign_note)
                figure = f"![The distributions over the campaign's flights]({CAMPAIGN_FIGURE.name})"
                parts.append(
                    f"## {title}\n\n```sh\n{cmd}\n```\n\n{prose}\n\n{when}\n\n```text\n{out}\n```\n\n{figure}\n"
                )
                continue
            ticks = cpu_ticks()
            out, wall = default_flight(work, args.profile_before, args.before_work) if cmd is None else run(cmd, ROOT)
            if key == "profile" and args.profile_before:
                old, old_wall = run(f"{cmd} --tree {shlex.quote(args.profile_before)}", ROOT)
                before = f"{args.profile_before}, commit {commit_of(args.profile_before)}"
                out = f"after (this tree):\n{out}\n\nbefore ({before}):\n{old}"
                wall += old_wall
            shown = cmd or "heliform-gcs fly   # three times (with --profile-before: turn about with that tree's)"
            when = stamp(wall, ticks)
            parts.append(f"## {title}\n\n```sh\n{shown}\n```\n\n{prose}\n\n{when}\n\n```text\n{out}\n```\n")
    text = "\n".join(parts)
    text = re.sub(r"[ \t]+\n", "\n", text)
    Path(args.out).write_text(text)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
