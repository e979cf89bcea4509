"""Lockstep and a companion that falls silent, comes back, or does not answer:
the SITL over real UDP with a scripted client speaking as the companion
(system 1, component 191). Wall time only bounds the waits."""

from __future__ import annotations

import socket
import time

import pytest
from support.mavclient import MavClient
from support.sitl import quiet_scenario, running

from companion.mav.codec import Codec, mav
from companion.mav.link import parse_address
from companion.mav.protocol import COMPANION_COMPID

COM_OF_LOSS_T = 1.0  # PX4's offboard-loss timeout, the fleet's profile (docs/autopilots.md)


def companion_heartbeat(c: MavClient, status: int) -> None:
    """A companion's HEARTBEAT: BOOT while it loads, STANDBY without a role, ACTIVE with one (docs/protocol.md)."""
    c.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, status, 3))


def test_a_silent_companion_costs_one_wait_and_its_failsafe_follows_in_simulated_time(params):
    """The companion streams, then falls silent (killed). The simulator waits
    for its command once -- until the companion is 2.5 s silent -- then steps
    without it and does not wait again: the failsafe comes COM_OF_LOSS_T of
    simulated time after the last command, every step between a counted
    miss. (Waiting the 0.5 s lockstep timeout at every step, as before, the
    failsafe took 50 s of wall time: beyond the bound of the wait below.)
    Then it comes back as a restarted companion does: while it says it loads
    its kernels (BOOT) simulated time holds; once it commands again the
    vehicle is back in offboard and lockstep waits for it again: no more
    misses."""
    with running(quiet_scenario(), start_gate=True, failsafe_timeout_s=COM_OF_LOSS_T) as (sim, _):
        c = MavClient(sim.options.base_port + 1, sysid=1, compid=COMPANION_COMPID)
        companion_heartbeat(c, mav.MAV_STATE_ACTIVE)
        c.take_over(params.hover_input, params)
        companion_heartbeat(c, mav.MAV_STATE_ACTIVE)
        c.fly(lambda t, m: params.hover_input, params, 0.5)
        v = sim.vehicles[0]
        c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "failsafe" in m.text, timeout=30)
        summary = sim.summary()
        (fs,) = summary["failsafes"][1]
        assert fs["t_s"] - fs["last_command_t_s"] == pytest.approx(COM_OF_LOSS_T + sim.dt, abs=1e-6)
        (drop,) = summary["lockstep_drops"][1]
        assert drop["t_s"] == pytest.approx(fs["last_command_t_s"] + sim.dt, abs=1e-6)
        misses = summary["vehicles"][1]["lockstep_misses"]
        assert misses == round((fs["t_s"] - drop["t_s"]) / sim.dt) + 1
        # Back: loading its kernels, simulated time holds for it.
        companion_heartbeat(c, mav.MAV_STATE_BOOT)
        deadline = time.monotonic() + 30
        while v.returned_wall is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        t_held = sim.t
        for _ in range(3):
            companion_heartbeat(c, mav.MAV_STATE_BOOT)
            c.recv(0.5)
        assert sim.t == t_held
        # Ready, flying its role again: commands, offboard, lockstep.
        companion_heartbeat(c, mav.MAV_STATE_ACTIVE)
        mark = len(c.log)
        c.fly(lambda t, m: params.hover_input, params, 1.0)
        assert any(m.get_type() == "STATUSTEXT" and "back: offboard" in m.text for m in c.log[mark:])
        summary = sim.summary()
        (drop,) = summary["lockstep_drops"][1]
        assert drop["back_t_s"] is not None and drop["back_t_s"] >= t_held
        assert summary["vehicles"][1]["lockstep_rejoins"] == 1
        assert summary["vehicles"][1]["lockstep_misses"] == misses
        c.close()


def test_lockstep_says_whose_command_it_waits_for():
    """A companion alive (its heartbeats come) that sends no command for its
    vehicle in offboard holds the step, as lockstep must (a machine's speed
    never decides a step); after 2 s the vehicle says so to the ground
    stations (--out): the ground station's watchdog names it."""
    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ground.bind(("127.0.0.1", 0))
    ground.settimeout(0.2)
    out = parse_address(f"udpout:127.0.0.1:{ground.getsockname()[1]}")
    params_ = quiet_scenario().params
    with running(quiet_scenario(), start_gate=True, outs=(out,)) as (sim, _):
        c = MavClient(sim.options.base_port + 1, sysid=1, compid=COMPANION_COMPID)
        companion_heartbeat(c, mav.MAV_STATE_ACTIVE)
        c.take_over(params_.hover_input, params_)
        companion_heartbeat(c, mav.MAV_STATE_ACTIVE)
        codec, said = Codec(255, 190), None
        deadline = time.monotonic() + 30
        while said is None:
            assert time.monotonic() < deadline, "no word of the wait"
            companion_heartbeat(c, mav.MAV_STATE_ACTIVE)  # alive, but no command
            try:
                data, _ = ground.recvfrom(65535)
            except TimeoutError:
                continue
            for m in codec.decode(data):
                if m.get_type() == "STATUSTEXT" and "lockstep waits for its command" in m.text:
                    said = m
        assert said.get_srcSystem() == 1 and said.severity == mav.MAV_SEVERITY_NOTICE
        assert f"t={sim.t:.2f} s" in said.text  # the step it holds
        c.close()
    ground.close()
