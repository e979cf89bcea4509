"""The first run as a new user meets it: an empty numba cache, a read-only
package, a home that cannot be written.

The package is copied into a temporary folder and made read-only; HOME
points where nothing can be created (a service user's), and the temporary
folder is new, so the per-user cache the kernels fall back to starts empty.
Then the README's main job flies six companions from that cold start.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from support.flight import free_block
from support.readonly import read_only

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("companion", "sim_backend", "groundstation")


def strict_json(text: str):
    """RFC 8259 JSON: NaN and Infinity are refused."""

    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def files_under(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")}


@pytest.mark.slow
def test_first_flight_on_an_empty_cache_from_a_read_only_install(tmp_path):
    pkg = tmp_path / "site"
    for name in PACKAGES:
        shutil.copytree(ROOT / name, pkg / name, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    shutil.copytree(ROOT / "configs", pkg / "configs")
    for p in pkg.rglob("*"):
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    before = files_under(pkg)
    tmp, run = tmp_path / "tmp", tmp_path / "run"
    tmp.mkdir()
    run.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PYTHONPATH")}
    env |= {"HOME": "/proc/heliform-no-home", "TMPDIR": str(tmp), "PYTHONPATH": str(pkg)}
    try:
        r = subprocess.run(
            # Mounted read-only as well: the mode bits alone do not stop root.
            read_only(
                pkg,
                [
                    *(sys.executable, "-m", "groundstation.cli", "fly", "--duration", "5", "--out", str(run / "out")),
                    *("--base-port", str(free_block())),
                ],
            ),
            cwd=run,
            env=env,
            capture_output=True,
            text=True,
            timeout=1200,
        )
    finally:
        for p in pkg.rglob("*"):  # let pytest clean up
            p.chmod(p.stat().st_mode | stat.S_IWUSR)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    # The kernels were compiled once, by the ground station, and it said so.
    assert out.count("compiling controller kernels") == 1, out
    # It flew the copy, and wrote nothing into it.
    flight = strict_json((run / "out" / "flight.json").read_text())
    assert flight is not None
    assert files_under(pkg) == before
    # The cache went to the per-user folder in the (new) temporary directory.
    caches = list(tmp.glob("heliform-*/heliform-*"))
    assert len(caches) == 1 and any(caches[0].rglob("*.nbi")), list(tmp.rglob("*"))[:20]
    # A clean first flight: every helicopter flew and nothing was reported as a fault.
    summary = strict_json((run / "out" / "summary.json").read_text())
    assert len(summary["helicopters"]) == 6
    # Every warning a process printed is an event (with its kind: hold,
    # failsafe, re-init, link lost, refused), so none at all is a clean flight.
    assert summary["events"] == [], summary["events"]
    for word in ("silent", "no answer", "hold", "lost", "failsafe", "re-init", "refused"):
        assert word not in out, (word, out)
