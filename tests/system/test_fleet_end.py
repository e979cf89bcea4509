"""A real fleet's flight ends as an ideal one does: quietly.

Its states are stamped when the autopilot sampled them (estimator latency)
on each board's own GPS clock, so the last state a companion sees falls a
few milliseconds short of the flight's end; that must read as the end, not
as a lost vehicle link."""

from __future__ import annotations

import json

from support.flight import fly_quietly, write_scenario

from groundstation.analysis import read_tlog


def test_a_real_fleet_flight_ends_without_a_lost_link(tmp_path):
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -4.0, "east_m": 0.3, "down_m": -10.2, "yaw_deg": 10.0},
    ]
    formation = {
        "schema": "heliform/formation/1",
        "name": "pair",
        "min_separation_m": 2.0,
        "helicopters": {1: {"role": "leader"}, 2: {"scheme": "l-alpha", "leader": 1, "l_m": 4.0, "alpha_deg": 180}},
    }
    # Every other departure at its default; both boards' GPS time 3 ms late,
    # so the last stamp falls short of the end beyond doubt.
    fleet = {"vehicles": {1: {"unix_error_ms": -3.0}, 2: {"unix_error_ms": -3.0}}}
    scenario = write_scenario(tmp_path / "s.yaml", vehicles, duration=3.0, fleet=fleet, formation=formation)
    out = tmp_path / "run"
    r = fly_quietly(scenario, out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "vehicle link lost" not in r.stdout + r.stderr
    texts = [m.text for _, m in read_tlog(out / "flight.tlog") if m.get_type() == "STATUSTEXT"]
    assert not [t for t in texts if "link lost" in t], texts
    for s in (1, 2):
        summary = json.loads((out / f"companion{s}.json").read_text())
        assert summary["state"] != "vehicle link lost", summary
        assert summary["ended"] == "vehicle powered off", summary
        assert "cpu_phases_s" not in summary  # counted only when HELIFORM_CPU_PHASES=1 asks for it
    assert json.loads((out / "summary.json").read_text())["events"] == []
