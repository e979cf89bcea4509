"""A lockstep flight does not depend on the order in which its companions start.

Three starts of the same two-helicopter flight (seed, turbulence): the
follower's role before its first state, after it, and a follower that flies
(waits) before its leader's process exists. The state logs must be the same
bytes: what the controller computes may depend on simulated time and data,
never on which process was ready first.
"""

from __future__ import annotations

import math
import time

import pytest
from support.flight import Flight, write_scenario

from companion.core.formation import L_ALPHA
from companion.mav.codec import mav
from companion.mav.protocol import ROLE_COMMAND, Role, role_to_command

# Sent over the wire in every run: the command's float32 fields are the role.
BEHIND = Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0))


def _scenario(tmp_path):
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -3.0, "east_m": 0.8, "down_m": -10.4, "yaw_deg": 20.0},
    ]
    wind = {"turbulence": {"std_n": 0.2, "time_constant_s": 2.0}}
    return write_scenario(tmp_path / "two.yaml", vehicles, seed=7, wind=wind)


def _status(f: Flight, sysid: int, name: str, value: int | None = None, seconds: float = 120):
    return f.wait_for(
        lambda m: (
            m.get_type() == "NAMED_VALUE_INT"
            and m.get_srcSystem() == sysid
            and m.name == name
            and (value is None or m.value == value)
        ),
        seconds,
    )


def _assign(f: Flight, sysid: int, role: Role, seconds: float = 120) -> None:
    """Send until ACCEPTED (TEMPORARILY_REJECTED while it loads its kernels)."""
    for _ in range(int(seconds / 0.5)):
        f.send(role_to_command(role, sysid), sysid)
        try:
            ack = f.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == ROLE_COMMAND, 0.5)
        except TimeoutError:
            continue
        if ack.result == mav.MAV_RESULT_ACCEPTED:
            return
        assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
    raise AssertionError("role never accepted")


def _fly(tmp_path, name: str, order: str) -> bytes:
    log = tmp_path / f"{name}.bin"
    f = Flight(_scenario(tmp_path), tmp_path)
    try:
        f.start_sitl(state_log=log, duration=4.0)
        if order == "role first":
            f.start_companion(1, [1, 2], "--role", "leader")
            f.start_companion(2, [1, 2])
            _assign(f, 2, BEHIND)
        elif order == "state first":
            f.start_companion(1, [1, 2], "--role", "leader")
            f.start_companion(2, [1, 2])
            _status(f, 2, "role", -1)  # it has its vehicle's first state, and no role
            _assign(f, 2, BEHIND)
        else:  # "follower first": it has its role and waits for a leader that is not there
            f.start_companion(2, [1, 2])
            _assign(f, 2, BEHIND)
            _status(f, 2, "role", BEHIND.scheme)
            f.start_companion(1, [1, 2], "--role", "leader")
        assert f.wait("sitl", timeout=300) == 0, f.log("sitl")
    finally:
        f.close()
    return log.read_bytes()


@pytest.mark.slow
def test_start_up_order_changes_no_bit(tmp_path):
    logs = {
        order: _fly(tmp_path, order.replace(" ", "_"), order)
        for order in ("role first", "state first", "follower first")
    }
    first = logs["role first"]
    assert len(first) > 400 * 33 * 8  # the whole flight (4 s at 100 Hz), not an early end
    for order, data in logs.items():
        assert data == first, f"{order}: the state log differs from 'role first'"


def test_a_leader_companion_gone_before_the_start_does_not_hold_the_gate(tmp_path):
    """The leader's companion is heard by its vehicle (a real socket sending
    its HEARTBEATs, as a process that then dies would) and falls silent
    before it shares a state: its follower is ready, has its role and never
    takes control. The start gate opens when the follower gives its leader
    up (10 s after its role; else 20 s after the leader's companion fell
    silent), instead of holding t = 0 for ever, and the flight flies its
    2 s with both vehicles in their own hover-hold. (While every companion
    that was heard is still heard, the gate waits for them: a user's ground
    station may give control late, tests/system/test_across_hosts.py.)"""
    import json
    import socket

    from companion.config.statelog import read_state_log
    from companion.mav.codec import Codec
    from companion.mav.protocol import COMPANION_COMPID

    log = tmp_path / "states.bin"
    f = Flight(_scenario(tmp_path), tmp_path)
    ghost = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        f.start_sitl(state_log=log, duration=2.0)
        codec = Codec(1, COMPANION_COMPID)
        hb = codec.encode(
            mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_STANDBY, 3
            )
        )
        ghost.settimeout(0.1)
        deadline = time.monotonic() + 120
        while True:  # until the vehicle answers (it heard its companion), then gone
            assert time.monotonic() < deadline, f.log("sitl")
            ghost.sendto(hb, ("127.0.0.1", f.vehicle_base + 1))
            try:
                ghost.recvfrom(65535)
                break
            except TimeoutError:
                continue
        # The flight's duration, as heliform-gcs fly gives it: the companion
        # ends with its vehicle's power-off, in the state the flight left it
        # in, however long the machine takes to stop the processes after it.
        f.start_companion(2, [1, 2], duration=2.0)
        _assign(f, 2, BEHIND)
        assert f.wait("sitl", timeout=300) == 0, f.log("sitl")
    finally:
        ghost.close()
        f.close()
    sitl = json.loads((tmp_path / "sitl.json").read_text())
    assert sitl["counters"]["start_gate_timeouts"] == 1, sitl["counters"]
    _, rec = read_state_log(log)
    assert len(rec) == 200  # the whole 2 s flown
    companion = json.loads((tmp_path / "companion2.json").read_text())
    assert companion["state"] in ("waiting", "hold: leader lost"), companion["state"]
    # Both in their autopilots' hover-hold: still 10 m up (within 0.3 m).
    assert abs(rec[-1, 3] + 10.0) < 0.3 and abs(rec[-1, 19] + 10.4) < 0.3


@pytest.mark.parametrize("leader", ["never started", "killed while loading"])
def test_a_leader_never_heard_is_given_up_and_named(leader, tmp_path):
    """The follower has its role; its leader's process never starts, or is
    killed before it shares a state. After ``first_state_timeout_s`` (10 s
    of wall time since the role) the follower says which leader it gave up
    on (STATUSTEXT "no state from leader 1 in 10 s", and "hold: leader
    lost") and holds as a lost leader makes it: cstate 2, its vehicle in its
    own position hold, never taken. The start gate opens on it instead of
    holding t = 0 for ever, the flight flies its 2 s, and the companion,
    run without a duration, ends with its vehicle's power-off."""
    import json

    from companion.config.statelog import read_state_log
    from companion.mav.protocol import HOLD_LEADER_LOST

    log = tmp_path / "states.bin"
    f = Flight(_scenario(tmp_path), tmp_path)
    try:
        f.start_sitl(state_log=log, duration=2.0)
        if leader == "killed while loading":
            f.start_companion(1, [1, 2], "--role", "leader")
            f.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 120)  # it lives
            f.procs["c1"].kill()
            f.wait("c1", timeout=10)
        f.start_companion(2, [1, 2])
        _assign(f, 2, BEHIND)
        # The flight may fly its 2 s and end within one look at the socket:
        # what came with the text counts too (history).
        f.wait_for(lambda m: m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 2, 120)
        f.wait_for(
            lambda m: (
                (m.get_type(), m.get_srcSystem(), getattr(m, "name", None), getattr(m, "value", None))
                == ("NAMED_VALUE_INT", 2, "cstate", HOLD_LEADER_LOST)
            ),
            120,
            history=True,
        )
        assert f.wait("sitl", timeout=300) == 0, f.log("sitl")
        assert f.wait("c2", timeout=60) == 0, f.log("companion2")
        f.receive(0.5)
    finally:
        f.close()
    texts = [m.text for m in f.messages if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 2]
    # On a busy machine the start's states can pause for over a second of
    # wall time while the simulator waits out the killed leader, which the
    # companion (judging its link by wall time) reports as a lost link and
    # then back: that pair may come first, nothing else.
    link = ("vehicle link lost: no state", "vehicle link back")
    said = [t for t in texts if t not in link]
    assert said[0] == "no state from leader 1 in 10 s", texts
    assert "hold: leader lost" in said, texts
    assert texts.count(link[0]) == texts.count(link[1]) <= 1, texts
    sitl = json.loads((tmp_path / "sitl.json").read_text())
    assert sitl["counters"]["start_gate_timeouts"] == 1, sitl["counters"]
    assert sitl["vehicles"]["2"].get("lockstep_misses", 0) == 0  # never waited for: never in OFFBOARD
    _, rec = read_state_log(log)
    assert len(rec) == 200  # the whole 2 s flown
    companion = json.loads((tmp_path / "companion2.json").read_text())
    assert companion["state"] == "hold: leader lost", companion["state"]
    assert companion["counters"]["leaders_never_heard"] == 1, companion["counters"]
    assert companion["counters"].get("mode_requests", 0) == 0  # no takeover asked for
    assert companion["ended"] == "vehicle powered off"
    # In its autopilot's hover-hold: still where it started, 10.4 m up (within 0.3 m).
    assert abs(rec[-1, 19] + 10.4) < 0.3 and abs(rec[-1, 17] + 3.0) < 0.3
