"""Paced lockstep (``--speedup X``, as ArduPilot's SIM_SPEEDUP): at least
the paced wall time, and the same numbers as an unpaced run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support.flight import free_block

from companion.config.scenario import load_scenario
from companion.config.statelog import read_state_log
from sim_backend.simulator import SimOptions, Simulator

ROOT = Path(__file__).resolve().parents[2]


def _run(tmp_path: Path, name: str, speedup: float | None) -> tuple[dict, np.ndarray]:
    scenario = load_scenario(ROOT / "configs" / "two_helicopters.yaml")
    log = tmp_path / f"{name}.bin"
    sim = Simulator(scenario, SimOptions(clock="lockstep", base_port=free_block(), speedup=speedup, state_log=str(log)))
    try:
        summary = sim.run(2.0)
    finally:
        sim.close()
    return summary, read_state_log(log)[1]


def test_a_paced_flight_takes_at_least_its_paced_time_and_changes_no_number(tmp_path):
    """2 simulated seconds at 4x: 200 steps, and at least 199 x 10 ms / 4 of
    wall time from the first step to the last (a lower bound only: it holds
    however busy the machine is). Vehicles without companions hover-hold,
    so nothing waits but the pacing."""
    paced, paced_log = _run(tmp_path, "paced", 4.0)
    assert paced["steps"] == 200
    assert paced["flying_wall_s"] >= 199 * 0.01 / 4
    assert paced["speedup"] == 4.0
    _, free_log = _run(tmp_path, "free", None)
    # Pacing only waits: the states are the unpaced run's, bit for bit.
    assert paced_log.tobytes() == free_log.tobytes()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--speedup", "2"], "heliform-sitl: --speedup paces a lockstep flight: add --clock lockstep"),
        (["--clock", "lockstep", "--speedup", "0"], "heliform-sitl: --speedup must be a number > 0 (got 0)"),
        (["--clock", "lockstep", "--speedup", "nan"], "heliform-sitl: --speedup must be a number > 0 (got nan)"),
    ],
)
def test_cli_refuses_a_bad_speedup_in_one_line(args, message):
    res = subprocess.run(
        [sys.executable, "-m", "sim_backend.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [message]


def test_options_refuse_a_paced_real_time_clock():
    with pytest.raises(ValueError, match="real-time clock runs at 1x"):
        SimOptions(clock="realtime", speedup=2.0)
