"""Companions against each autopilot profile, all as processes: every
accepted profile and output flies the two-helicopter formation, the paper's
six start cleanly on attitude targets on both profiles, and a companion
neither arms nor takes control unless it is told to."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from pymavlink import mavutil
from support.flight import ROOT, Flight, free_block, write_scenario
from support.mavclient import MavClient

from companion.config.loader import load_heli_params
from companion.config.scenario import load_scenario
from companion.config.statelog import read_state_log
from companion.core.formation import formation_output
from companion.mav.codec import mav
from groundstation.formation import formation_of
from groundstation.rows import follower_errors

BEHIND = ["--scheme", "l-alpha", "--leader", "1", "--params", "4,180,0,0"]
SLOT = np.array([4.0, math.pi, 0.0, 0.0])
FLIGHT_S = 8.0


def _slot_error(x_leader: np.ndarray, x_follower: np.ndarray, params) -> float:
    """Distance [m] of the follower from its slot 4 m behind (l-alpha outputs, Eq. (8))."""
    y, _ = formation_output(1, x_follower, x_leader[None], params, True)
    e = y - SLOT
    e[1] = math.remainder(e[1], 2 * math.pi)
    return math.hypot(e[0], SLOT[0] * e[1], e[2])


@pytest.mark.parametrize(
    ("autopilot", "output"), [("px4", "actuators"), ("px4", "attitude"), ("ardupilot", "attitude")]
)
def test_each_profile_and_output_flies_the_pair(autopilot, output, tmp_path):
    """The follower starts 1 m and 20 degrees off its slot; after 8 s of
    lockstep flight it has closed at least 80 % of that (the actuator
    output's own flight closes ~97 %), with the set-points of its output
    only, and (attitude) the thrust scaled by the parameter it read."""
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -3.0, "east_m": 0.8, "down_m": -10.4, "yaw_deg": 20.0},
    ]
    scenario = write_scenario(tmp_path / "two.yaml", vehicles, autopilot=autopilot, output=output)
    f = Flight(scenario, tmp_path)
    try:
        f.start_sitl(state_log=tmp_path / "states.bin", duration=FLIGHT_S)
        f.start_companion(1, [1, 2], "--role", "leader")
        f.start_companion(2, [1, 2], *BEHIND)
        assert f.wait("sitl", timeout=240) == 0, f.log("sitl")
    finally:
        f.close()  # SIGTERM: each companion writes its summary
    params = load_heli_params()
    _header, rec = read_state_log(tmp_path / "states.bin")
    assert rec.shape[0] == round(FLIGHT_S * 100)
    start = _slot_error(rec[0, 1:13], rec[0, 17:29], params)
    end = _slot_error(rec[-1, 1:13], rec[-1, 17:29], params)
    assert start > 0.5 and end < 0.2 * start, (start, end)
    sitl = json.loads((tmp_path / "sitl.json").read_text())["vehicles"]["2"]
    companion = json.loads((tmp_path / "companion2.json").read_text())["counters"]
    steps = rec.shape[0]
    if output == "attitude":
        assert sitl.get("attitude_targets", 0) >= 0.9 * steps and sitl.get("actuator_commands", 0) == 0
        assert companion.get("hover_thrust_assumed", 0) < 0.1 * steps  # the parameter was read early
    else:
        assert sitl.get("actuator_commands", 0) >= 0.9 * steps and sitl.get("attitude_targets", 0) == 0
    assert sitl.get("lockstep_misses", 0) == 0


def _mode(c: MavClient, sysid: int) -> tuple[str, bool]:
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid, 10)
    return mavutil.mode_string_v10(hb), bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def test_a_companion_neither_arms_nor_takes_control_unless_told(tmp_path):
    """Helicopter 1 on the ground, its companion told --take-control but not
    --arm; helicopter 2 in the air, its companion told nothing. Neither arms
    nor switches its vehicle; once a ground station arms helicopter 1, its
    companion takes it (OFFBOARD) and helicopter 2 still holds (LOITER)."""
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "start": "ground"},
        {"sysid": 2, "north_m": -4.0, "east_m": 0.0, "down_m": -10.0},
    ]
    f = Flight(write_scenario(tmp_path / "two.yaml", vehicles), tmp_path, lockstep=False)
    gcs1 = gcs2 = None
    try:
        f.start_sitl(duration=120.0)
        f.start_companion(1, [1, 2], "--role", "leader", "--take-control", take_control=False)
        f.start_companion(2, [1, 2], *BEHIND, take_control=False)
        # Both companions flying their loops: status from each (after their kernels loaded).
        for s in (1, 2):
            f.wait_for(lambda m, s=s: m.get_type() == "NAMED_VALUE_FLOAT" and m.get_srcSystem() == s, 120)
        gcs1, gcs2 = MavClient(f.vehicle_base + 1, target=1), MavClient(f.vehicle_base + 2, target=2)
        for c in (gcs1, gcs2):
            c.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        f.receive(2.0)  # two more seconds of both loops
        assert _mode(gcs1, 1) == ("LOITER", False)  # PX4's AUTO.LOITER, disarmed on the ground
        assert _mode(gcs2, 2) == ("LOITER", True)
        # Armed by someone else: the companion told --take-control takes it.
        assert gcs1.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        gcs1.wait_for(lambda m: m.get_type() == "HEARTBEAT" and mavutil.mode_string_v10(m) == "OFFBOARD", 20)
        assert _mode(gcs2, 2) == ("LOITER", True)
    finally:
        for c in (gcs1, gcs2):
            if c is not None:
                c.close()
        f.close()  # SIGTERM: each companion writes its summary
    c1 = json.loads((tmp_path / "companion1.json").read_text())["counters"]
    c2 = json.loads((tmp_path / "companion2.json").read_text())["counters"]
    assert c1.get("arm_requests", 0) == 0 and c1.get("mode_requests", 0) >= 1
    assert c2.get("arm_requests", 0) == 0 and c2.get("mode_requests", 0) == 0


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_paper_six_start_cleanly_on_attitude_targets(autopilot, tmp_path):
    """``heliform-gcs fly --autopilot X --output attitude``, the paper's six
    for 8 s: the followers start 0.7-2 m off their slots and close in with
    no hold (leader lost or re-init), no lost vehicle link and nobody
    silent; by the last second every follower is within 0.15 m of its slot
    (truth, states.bin). On ArduPilot the set-points once carried the
    plan's body rates, which GUIDED feeds forward on top of its attitude
    loop: the l-l follower pitched past 50 degrees in half a second, its
    residual passed 1e5 and it held at t = 0.4 s."""
    out = tmp_path / "run"
    quiet = ["--no-progress", "--no-plots", "--gcs-out", "none", "--base-port", str(free_block())]
    flight = ["--autopilot", autopilot, "--output", "attitude", "--duration", "8"]
    r = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "fly", "--out", str(out), *quiet, *flight],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "hold" not in r.stdout + r.stderr and "link lost" not in r.stdout + r.stderr, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["events"] == [], summary["events"]
    for s in range(1, 7):
        companion = json.loads((out / f"companion{s}.json").read_text())
        counters = companion["counters"]
        for bad in ("holds", "reinits", "vehicle_lost", "controller_errors"):
            assert counters.get(bad, 0) == 0, (s, bad, counters)
        assert companion["state"] == "flying", (s, companion["state"])
        assert counters["attitude_targets"] >= 790, counters  # every step answered with a set-point
    header, rec = read_state_log(out / "states.bin")
    assert rec.shape[0] == 800
    scenario = load_scenario(None)
    n = len(header["sysids"])
    states = rec[:, 1:].reshape(len(rec), n, 16)[:, :, :12]
    errors = follower_errors(states, header["sysids"], formation_of(scenario).roles, scenario.params)
    assert sorted(errors) == [2, 3, 4, 5, 6]
    for s, e in errors.items():
        assert e[0] > 0.5 and np.max(e[-100:]) < 0.15, (s, e[0], np.max(e[-100:]))
