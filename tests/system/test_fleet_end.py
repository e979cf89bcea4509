"""A flight ends quietly, however it is run.

A real fleet's states are stamped when the autopilot sampled them
(estimator latency) on each board's own GPS clock, so the last state a
companion sees falls a few milliseconds short of the flight's end; that
must read as the end, not as a lost vehicle link. Companions run without a
duration (by hand) end with their simulator, on its vehicles' power-off."""

from __future__ import annotations

import json

import pytest
from support.flight import Flight, fly_quietly, write_scenario

from companion.mav.protocol import FLYING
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


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_companions_without_a_duration_end_with_their_simulator(clock, tmp_path):
    """Flown by hand (README, "Flying by hand"): the simulator has the
    flight's duration, the companions none. When it ends, each companion
    ends on its vehicle's last HEARTBEAT (MAV_STATE_POWEROFF): exit code 0,
    no "vehicle link lost" in its log or in what it sent, its summary's
    "ended" the power-off."""
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -4.0, "east_m": 0.3, "down_m": -10.2, "yaw_deg": 10.0},
    ]
    f = Flight(write_scenario(tmp_path / "two.yaml", vehicles), tmp_path, lockstep=clock == "lockstep")
    try:
        f.start_sitl(duration=3.0)
        f.start_companion(1, [1, 2], "--role", "leader")
        f.start_companion(2, [1, 2], "--scheme", "l-alpha", "--leader", "1", "--params", "4,180,0,0")
        # The follower flying (after both loaded their kernels).
        flying = (FLYING, "cstate", 2, "NAMED_VALUE_INT")
        f.wait_for(
            lambda m: (getattr(m, "value", None), getattr(m, "name", None), m.get_srcSystem(), m.get_type()) == flying,
            240,
        )
        assert f.wait("sitl", timeout=300) == 0, f.log("sitl")
        codes = {s: f.wait(f"c{s}", timeout=60) for s in (1, 2)}  # on their own: no signal sent
        f.receive(0.5)
    finally:
        f.close()
    assert codes == {1: 0, 2: 0}, codes
    texts = [m.text for m in f.messages if m.get_type() == "STATUSTEXT"]
    assert not [t for t in texts if "link lost" in t], texts
    for s in (1, 2):
        log = f.log(f"companion{s}")
        assert "link lost" not in log and "the flight is over (vehicle powered off)" in log, log
        summary = json.loads((tmp_path / f"companion{s}.json").read_text())
        assert summary["ended"] == "vehicle powered off", summary
        assert summary["counters"].get("vehicle_lost", 0) == 0, summary["counters"]
