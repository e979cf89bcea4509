"""The companion over real UDP against the SITL, all as processes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from support.flight import Flight, write_scenario

from companion.config.loader import load_heli_params
from companion.config.statelog import read_state_log
from companion.core.formation import formation_output
from companion.mav.codec import mav
from companion.mav.protocol import COMPANION_COMPID, ROLE_COMMAND, Role, role_to_command

BEHIND = ["--scheme", "l-alpha", "--leader", "1", "--params", "4,180,0,0"]


def _two(tmp_path, seed=1, turbulence=0.0, **extra):
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -3.0, "east_m": 0.8, "down_m": -10.4, "yaw_deg": 20.0},
    ]
    wind = {"turbulence": {"std_n": turbulence, "time_constant_s": 2.0}} if turbulence else {}
    return write_scenario(tmp_path / "two.yaml", vehicles, seed=seed, wind=wind, **extra)


def _error_at_end(log_path, desired):
    params = load_heli_params()
    _header, rec = read_state_log(log_path)
    x1, x2 = rec[-1, 1:13], rec[-1, 17:29]
    y, _ = formation_output(1, x2, x1[None], params, True)
    e = y - np.array(desired)
    e[1] = math.remainder(e[1], 2 * math.pi)
    e[3] = math.remainder(e[3], 2 * math.pi)
    return e, rec


@pytest.fixture
def flight(tmp_path):
    f = None

    def make(**kw):
        nonlocal f
        f = Flight(_two(tmp_path, **{k: kw.pop(k) for k in ("seed", "turbulence") if k in kw}), tmp_path, **kw)
        return f

    yield make
    if f is not None:
        f.close()


def test_follower_converges_behind_a_hovering_leader(flight, tmp_path):
    f = flight()
    f.start_sitl(state_log=tmp_path / "states.bin", duration=15.0)
    f.start_companion(1, [1, 2], "--role", "leader")
    f.start_companion(2, [1, 2], *BEHIND)
    assert f.wait("sitl", timeout=240) == 0, f.log("sitl")
    e, rec = _error_at_end(tmp_path / "states.bin", (4.0, math.pi, 0.0, 0.0))
    assert rec.shape[0] == 1500  # every step, none skipped
    # Started 1 m and 20 deg off its slot; after 15 s it is there.
    assert abs(e[0]) < 0.05 and abs(4.0 * e[1]) < 0.05 and abs(e[2]) < 0.05 and abs(e[3]) < math.radians(1)
    sitl = json.loads((tmp_path / "sitl.json").read_text())
    assert sum(v.get("lockstep_misses", 0) for v in sitl["vehicles"].values()) == 0


def test_follower_holds_when_its_leader_goes_silent(flight, tmp_path):
    f = flight(lockstep=False)
    f.start_sitl()
    f.start_companion(1, [1, 2], "--role", "leader")
    f.start_companion(2, [1, 2], *BEHIND)
    # Flying first: the follower reports state "flying" (1).
    f.wait_for(
        lambda m: m.get_type() == "NAMED_VALUE_INT" and m.get_srcSystem() == 2 and m.name == "cstate" and m.value == 1,
        60,
    )
    f.stop("c1")
    hold = f.wait_for(
        lambda m: m.get_type() == "NAMED_VALUE_INT" and m.get_srcSystem() == 2 and m.name == "cstate" and m.value == 2,
        10,
    )
    assert hold.value == 2  # hold: leader lost
    f.wait_for(
        lambda m: m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 2 and "leader lost" in m.text, 5, history=True
    )
    # The leader comes back: the follower rejoins.
    f.start_companion(1, [1, 2], "--role", "leader")
    f.wait_for(lambda m: m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 2 and "rejoining" in m.text, 60)


def test_role_change_taken_and_invalid_role_refused(flight, tmp_path):
    f = flight(lockstep=False)
    f.start_sitl()
    f.start_companion(1, [1, 2], "--role", "leader")
    f.start_companion(2, [1, 2], *BEHIND)
    f.wait_for(
        lambda m: m.get_type() == "NAMED_VALUE_INT" and m.get_srcSystem() == 2 and m.name == "cstate" and m.value == 1,
        60,
    )
    # Invalid: itself as leader. Refused with the reason; the old role flies on.
    bad = Role(1, (2,), (4.0, math.pi, 0.0, 0.0))
    f.send(role_to_command(bad, 2), 2)
    ack = f.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == ROLE_COMMAND, 10)
    assert ack.result == mav.MAV_RESULT_DENIED and ack.result_param2 == 3
    f.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "cannot lead itself" in m.text, 5, history=True)
    # Invalid: non-finite.
    nan = role_to_command(Role(1, (1,), (4.0, math.pi, 0.0, 0.0)), 2)
    nan.param4 = float("nan")
    f.send(nan, 2)
    ack = f.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == ROLE_COMMAND, 10)
    assert ack.result == mav.MAV_RESULT_DENIED and ack.result_param2 == 2
    # Valid: 6 m behind, over 3 s; sent twice (a retry) -- idempotent.
    good = Role(1, (1,), (6.0, math.pi, 0.0, 0.0), transition_s=3.0)
    for _ in range(2):
        f.send(role_to_command(good, 2), 2)
        ack = f.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == ROLE_COMMAND, 10)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert ack.target_system == 255

    # It flies there: the error (relative to the *new* desired) comes down.
    def settled(m):
        return m.get_type() == "NAMED_VALUE_FLOAT" and m.get_srcSystem() == 2 and m.name == "ferr_m" and m.value < 0.1

    f.wait_for(settled, 60)
    summary_src = [
        m for m in f.messages if m.get_type() == "NAMED_VALUE_INT" and m.get_srcSystem() == 2 and m.name == "lead1"
    ]
    assert summary_src[-1].value == 1
    assert ack.get_srcComponent() == COMPANION_COMPID


@pytest.mark.parametrize("fleet", ["ideal", "rtk"])
def test_two_lockstep_runs_same_seed_identical(flight, tmp_path, fleet):
    """Two lockstep flights of one seed write the same state log, byte for
    byte: in an ideal fleet, and in a real one (boards minutes apart, EKF
    origins apart, RTK-class navigation noise, link delay: all drawn from
    the seed, on simulated time)."""
    logs = []
    for k in range(2):
        extra = {} if fleet == "ideal" else {"fleet": {"nav": "rtk"}}
        f = Flight(_two(tmp_path, seed=7, turbulence=0.2, **extra), tmp_path)
        try:
            f.start_sitl(state_log=tmp_path / f"run{k}.bin", duration=6.0)
            f.start_companion(1, [1, 2], "--role", "leader")
            f.start_companion(2, [1, 2], *BEHIND)
            assert f.wait("sitl", timeout=240) == 0
        finally:
            f.close()
        logs.append((tmp_path / f"run{k}.bin").read_bytes())
    assert len(logs[0]) > 600 * 8 * 33
    assert logs[0] == logs[1]


def test_companion_cli_rejects_bad_input(tmp_path):
    import subprocess
    import sys

    from support.flight import ROOT

    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "companion.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
        )

    out = run("--sysid", "2", "--scheme", "l-alpha", "--leader", "2", "--params", "4,180,0,0")
    assert out.returncode == 2 and out.stderr.strip() == "heliform-companion: a helicopter cannot lead itself"
    out = run("--sysid", "2", "--vehicle", "udpout:127.0.0.1:70000")
    assert out.returncode == 2 and "port 70000 is outside 1..65535" in out.stderr
    out = run("--sysid", "3", "--config", str(tmp_path / "missing.yaml"))
    assert out.returncode == 2 and "no such file" in out.stderr and "Traceback" not in out.stderr
