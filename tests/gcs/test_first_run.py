"""The first run on a fresh machine: ``heliform-gcs fly`` on an empty numba
cache compiles the kernels once, in a child of the ground station, says so in one
line, then flies; a clean flight reports no fault, and every JSON file it
leaves is strict JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from support.flight import free_block

from groundstation.analysis import read_tlog

ROOT = Path(__file__).resolve().parents[2]
COMPILE_LINE = "compiling controller kernels (first run only"


def strict_loads(text: str):
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def _fly(tmp: Path, cache: Path, name: str, duration: str) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp / name
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation.cli",
            "fly",
            str(ROOT / "configs" / "two_helicopters.yaml"),
            "--duration",
            duration,
            "--out",
            str(out),
            "--no-progress",
            "--base-port",
            str(free_block()),
        ],
        cwd=tmp,
        env={**os.environ, "NUMBA_CACHE_DIR": str(cache)},
        capture_output=True,
        text=True,
        timeout=3600,  # a cold compile on a loaded 2-core machine; the test asserts states, not time
    )
    return res, out


def _check_clean(res: subprocess.CompletedProcess, out: Path, duration: float) -> None:
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    summary = strict_loads((out / "summary.json").read_text())
    assert summary["simulated_s"] == pytest.approx(duration, abs=0.02)
    assert summary["events"] == [], summary["events"]  # no companion lost, silent, back, or restarted
    assert "silent" not in res.stderr and "is back" not in res.stderr
    info = strict_loads((out / "flight.json").read_text())
    assert info["state"] == "over"
    for s in (1, 2):
        strict_loads((out / f"companion{s}.json").read_text())
    strict_loads((out / "sitl.json").read_text())


@pytest.mark.slow
def test_fly_on_an_empty_numba_cache(tmp_path):
    cache = tmp_path / "numba-cache"  # empty: nothing compiled on this "machine" yet
    res, out = _fly(tmp_path, cache, "first", "6")
    both = res.stdout + res.stderr
    assert both.count(COMPILE_LINE) == 1, both[-3000:]
    _check_clean(res, out, 6.0)
    # The ground station compiled everything before the first child started:
    # no kernel was written into the cache after its first logged frame (a
    # child that compiles writes one), so no companion stalled compiling.
    first_frame = read_tlog(out / "flight.tlog")[0][0]
    late = [p.name for p in cache.rglob("*") if p.is_file() and p.stat().st_mtime > first_frame]
    assert late == []
    # The cache is warm now: the second run has no compile line.
    res, out = _fly(tmp_path, cache, "second", "3")
    assert COMPILE_LINE not in res.stdout + res.stderr
    _check_clean(res, out, 3.0)
    # And the finished flight is no running flight for 'status'.
    st = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "status", "--flight", str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert st.returncode == 2 and "no running flight" in st.stderr
