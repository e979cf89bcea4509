"""The tables in docs/ that quote flights, flown again and written back.

    python benchmarks/doc_tables.py [--only NAME] [--duration S] [--base-port N] [--dry-run]

Each table is a section: it flies its flights with ``heliform-gcs fly`` (as
a user would, lockstep, seeded), keeps the figures it quotes with the
command, the time, the machine and the tree in ``docs/tables/NAME.json``,
and writes the table into its document between the markers
``<!-- table NAME -->`` and ``<!-- end table NAME -->``. Nothing between the
markers is written by hand: tests/test_doc_tables.py holds each table to
its JSON, and the paper flight's own test holds the JSON to the flight.

Sections:

* ``autopilots`` (docs/autopilots.md, "Formation errors, side by side"):
  the paper's scenario on each profile and output, and PX4's attitude
  output with the constant-velocity forecast; each helicopter's RMS
  formation error before, during and after the gust, and the largest after
  it, as the end-of-flight table prints them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script: the benchmarks' shared pieces, as string_stability.py has them

from benchmarks.report import machine  # noqa: E402

TABLES = ROOT / "docs" / "tables"
PAPER = ROOT / "configs" / "paper_triangle6.yaml"


@dataclass(frozen=True)
class Cell:
    """One column of the autopilots table: a profile, an output and the
    controller's leader forecast (None: the scenario's)."""

    autopilot: str
    output: str
    forecast: str | None = None

    @property
    def label(self) -> str:
        return f"{self.autopilot} / {self.output}" + (", constant velocity" if self.forecast else "")


AUTOPILOT_CELLS = (
    Cell("px4", "actuators"),
    Cell("px4", "attitude"),
    Cell("ardupilot", "attitude"),
    Cell("px4", "attitude", "constant_velocity"),
)
PHASES = (("before_gust", "rms_m"), ("during_gust", "rms_m"), ("after_gust", "rms_m"), ("after_gust", "max_m"))


def tree() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True)
        return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")
    except OSError:
        return "unknown"


def fly(scenario: Path, out: Path, args: list[str], base_port: int | None) -> dict:
    cmd = [sys.executable, "-m", "groundstation.cli", "fly", str(scenario), "--out", str(out)]
    cmd += ["--no-progress", "--no-plots", "--gcs-out", "none", *args]
    if base_port is not None:
        cmd += ["--base-port", str(base_port)]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    return json.loads((out / "summary.json").read_text())


def autopilots(duration: float | None, base_port: int | None, work: Path) -> dict:
    cells = {}
    for n, cell in enumerate(AUTOPILOT_CELLS):
        scenario = PAPER
        if cell.forecast is not None:
            doc = yaml.safe_load(PAPER.read_text())
            doc["helicopter"] = str((PAPER.parent / doc["helicopter"]).resolve())
            if isinstance(doc.get("formation"), str):
                doc["formation"] = str((PAPER.parent / doc["formation"]).resolve())
            doc["controller"] = {**(doc.get("controller") or {}), "leader_forecast": cell.forecast}
            scenario = work / f"forecast_{cell.forecast}.yaml"
            scenario.write_text(yaml.safe_dump(doc, sort_keys=False))
        args = ["--autopilot", cell.autopilot, "--output", cell.output]
        if duration is not None:
            args += ["--duration", repr(duration)]
        print(f"doc_tables: autopilots: {cell.label} ...", file=sys.stderr, flush=True)
        summary = fly(scenario, work / f"autopilots-{n}", args, base_port)
        helis = {}
        for s, h in summary["helicopters"].items():
            fe = h.get("formation_error", {})
            helis[s] = {"role": h["role"], "errors_m": [fe.get(p, {}).get(k) for p, k in PHASES]}
        cells[cell.label] = {"helicopters": helis, "simulated_s": summary["simulated_s"], "seed": summary["seed"]}
    return {"cells": cells}


def autopilots_table(data: dict) -> str:
    labels = list(data["cells"])
    first = data["cells"][labels[0]]["helicopters"]
    lines = ["| heli | role | " + " | ".join(labels) + " |", "| --- | --- |" + " --- |" * len(labels)]
    for s in sorted(first, key=int):
        cols = []
        for lb in labels:
            errs = data["cells"][lb]["helicopters"].get(s, {}).get("errors_m", [None] * 4)
            cols.append(" ".join("-" if v is None else f"{v:.3f}" for v in errs))
        lines.append(f"| {s} | {first[s]['role']} | " + " | ".join(cols) + " |")
    return "\n".join(lines)


SECTIONS = {"autopilots": (ROOT / "docs" / "autopilots.md", autopilots, autopilots_table)}


def block(name: str, table: str, data: dict) -> str:
    return (
        f"<!-- table {name} -->\n"
        f"Flown {data['flown']} on {data['machine']}, tree {data['tree']}"
        f" (`python benchmarks/doc_tables.py --only {name}`).\n\n{table}\n<!-- end table {name} -->"
    )


def replace_block(text: str, name: str, new: str) -> str:
    begin, end = f"<!-- table {name} -->", f"<!-- end table {name} -->"
    a, b = text.find(begin), text.find(end)
    if a < 0 or b < a:
        raise SystemExit(f"no '{begin}' ... '{end}' markers in the document")
    return text[:a] + new + text[b + len(end) :]


def render(name: str, data: dict) -> str:
    return block(name, SECTIONS[name][2](data), data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python benchmarks/doc_tables.py", description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", choices=sorted(SECTIONS), help="one section (repeatable)")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's; for trying only)")
    ap.add_argument("--base-port", type=int, help="the flights' base port (default: fly's)")
    ap.add_argument("--dry-run", action="store_true", help="print the tables instead of writing them")
    args = ap.parse_args(argv)
    for name in args.only or sorted(SECTIONS):
        doc, flown, _ = SECTIONS[name]
        with tempfile.TemporaryDirectory(prefix=f"doc-{name}-") as work:
            data = flown(args.duration, args.base_port, Path(work))
        data |= {"flown": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine(), "tree": tree()}
        if args.dry_run:
            print(render(name, data))
            continue
        TABLES.mkdir(parents=True, exist_ok=True)
        (TABLES / f"{name}.json").write_text(json.dumps(data, indent=1) + "\n")
        doc.write_text(replace_block(doc.read_text(), name, render(name, data)))
        print(f"doc_tables: {name}: {doc.relative_to(ROOT)} and docs/tables/{name}.json written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
