"""The benchmark runs and reports every row (its numbers live in docs/)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from benchmarks.controller import TABLE_I, flops_eq30_31, shipped_cell

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "controller.py"


def test_eq30_reproduces_its_own_arithmetic_not_table_i():
    # Eq. (30) at k_max = 2, N_t = 20 as printed: 6063*20 + 4006*2*20 + 21*2 + 32
    # + sum_k (6k^2 + 60*20*k + 7k) = 121260 + 160240 + 74 + (1213 + 2438).
    assert flops_eq30_31("l-alpha", 2, 20) == 285225
    # ... which is 3.5x the 82,339 of Table I: the table is not Eq. (30).
    assert TABLE_I[("l-alpha", 2, 20)] == 82339


def test_bench_script_prints_json_rows_with_the_shipped_default(tmp_path):
    # Run as the docs say, from outside the package's folder: it needs no install step of its own.
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--json", "--duration", "0.3"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    rows = result["rows"]
    k, n = shipped_cell()
    assert (k, n) == (4, 20)  # the default scenario flies k_max = 4, N_t = 20 (configs/, ControllerConfig)
    cells = {(r["scheme"], r["k_max"], r["n_t"]) for r in rows}
    # scheme x (four Table I cells + the shipped default) x three methods
    assert len(rows) == 2 * 5 * 3
    assert cells == set(TABLE_I) | {("l-alpha", k, n), ("l-l", k, n)}
    assert result["shipped_cell"] == [k, n]
    for r in rows:
        assert r["median_us"] > 0 and r["p99_us"] >= r["median_us"]
        assert r["flops_table_i"] == TABLE_I.get((r["scheme"], r["k_max"], r["n_t"]))
    assert result["jit_or_cache_load_s"] > 0


def test_bench_rejects_a_bad_duration():
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--duration", "-1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert "--duration must be > 0.05 s" in out.stderr
    assert "usage: python benchmarks/controller.py" in out.stderr
    assert "Traceback" not in out.stderr
