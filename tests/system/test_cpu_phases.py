"""``HELIFORM_CPU_PHASES=1``: the companion's and the simulator's summaries
split their loop's CPU time by phase, within the process's own CPU time."""

from __future__ import annotations

import json

from support.flight import fly_quietly, write_scenario

COMPANION_PHASES = {"loop", "wait", "vehicle in", "network in", "publish", "control", "controller", "command"}
SIM_PHASES = {"loop", "wait", "commands in", "world", "plant", "telemetry", "log"}


def test_a_flight_with_cpu_phases_reports_them_per_process(tmp_path):
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -4.0, "east_m": 0.3, "down_m": -10.2},
    ]
    formation = {
        "schema": "heliform/formation/1",
        "name": "pair",
        "min_separation_m": 2.0,
        "helicopters": {1: {"role": "leader"}, 2: {"scheme": "l-alpha", "leader": 1, "l_m": 4.0, "alpha_deg": 180}},
    }
    scenario = write_scenario(tmp_path / "s.yaml", vehicles, duration=2.0, formation=formation)
    out = tmp_path / "run"
    r = fly_quietly(scenario, out, HELIFORM_CPU_PHASES="1")
    assert r.returncode == 0, r.stdout + r.stderr
    for name, expected in (("companion1", COMPANION_PHASES - {"network in"}), ("companion2", COMPANION_PHASES)):
        summary = json.loads((out / f"{name}.json").read_text())
        phases = summary["cpu_phases_s"]
        assert expected <= set(phases), (name, phases)
        assert all(v >= 0.0 for v in phases.values()), phases
        # Counted from the loop's start: less than all the process's CPU (its imports, its kernels' load).
        assert 0.0 < sum(phases.values()) < summary["cpu_s"], (sum(phases.values()), summary["cpu_s"])
    sitl = json.loads((out / "sitl.json").read_text())
    assert set(sitl["cpu_phases_s"]) >= SIM_PHASES, sitl["cpu_phases_s"]
    assert 0.0 < sum(sitl["cpu_phases_s"].values()) < sitl["cpu_s"]
