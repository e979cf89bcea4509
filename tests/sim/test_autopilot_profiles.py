"""The SITL's autopilot profiles over real UDP: each vehicle speaks and flies as PX4 or ArduPilot does."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from support.mavclient import MavClient
from support.sitl import quiet_scenario, running

from companion.core.dynamics import hover_trim
from companion.mav.autopilots import ARDUPILOT, OFFBOARD, PX4
from companion.mav.codec import mav
from companion.mav.protocol import euler_to_quaternion
from sim_backend.attitude_loop import AttitudeSetpoint
from sim_backend.autopilot import firmware_named
from sim_backend.world import OFFBOARD as WORLD_OFFBOARD
from sim_backend.world import World

PROFILES = {"px4": PX4, "ardupilot": ARDUPILOT}


def _sitl(name: str, **options):
    """One quiet helicopter of profile ``name``, its offboard loss at the firmware's default."""
    profile = PROFILES[name]
    return running(quiet_scenario(autopilot=name), failsafe_timeout_s=profile.offboard_loss_default_s, **options)


def _hover_target(c: MavClient, params, t_ms: int, thrust: float, yaw: float = 0.0) -> None:
    trim = hover_trim(params, yaw).state
    q = euler_to_quaternion(trim[6], trim[7], yaw)
    c.send(mav.MAVLink_set_attitude_target_message(t_ms, c.target, 1, 0, q, 0.0, 0.0, 0.0, thrust))


def _param(c: MavClient, name: str) -> float:
    c.send(mav.MAVLink_param_request_read_message(c.target, 1, name.encode(), -1))
    return c.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name).param_value


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_the_vehicle_speaks_as_its_firmware(name):
    """HEARTBEAT, modes by the firmware's numbers, parameters by its names,
    AUTOPILOT_VERSION, COMMAND_INT and the mission protocol (references:
    pymavlink's mode tables; the MAVLink mission and command protocols)."""
    profile = PROFILES[name]
    with _sitl(name, clock="realtime") as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        assert hb.type == mav.MAV_TYPE_HELICOPTER and hb.autopilot == profile.autopilot
        assert mavutil.mode_string_v10(hb) == "LOITER"  # an air start holds its position
        st = c.wait_for(lambda m: m.get_type() == "SYS_STATUS")
        assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_GEOFENCE  # no fence, so no breach

        # COMMAND_INT is answered like COMMAND_LONG.
        c.send(
            mav.MAVLink_command_int_message(
                1, 1, 0, mav.MAV_CMD_REQUEST_MESSAGE, 0, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
            )
        )
        ack = c.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == mav.MAV_CMD_REQUEST_MESSAGE)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        version = next((m for m in c.log if m.get_type() == "AUTOPILOT_VERSION"), None) or c.wait_for(
            lambda m: m.get_type() == "AUTOPILOT_VERSION"
        )
        assert not version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_FTP
        assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        c.send(mav.MAVLink_command_int_message(1, 1, 0, 31999, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        assert c.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 31999).result == (
            mav.MAV_RESULT_UNSUPPORTED
        )

        # Parameters under the firmware's names, at its defaults.
        assert _param(c, profile.offboard_loss_param) == pytest.approx(profile.offboard_loss_default_s)
        assert _param(c, profile.hover_thrust_param) == pytest.approx(profile.hover_thrust_default)

        # Missions: every list is empty, an upload is refused at once.
        for kind in (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY):
            c.send(mav.MAVLink_mission_request_list_message(1, 1, kind))
            count = c.wait_for(lambda m, k=kind: m.get_type() == "MISSION_COUNT" and m.mission_type == k)
            assert count.count == 0
        c.send(mav.MAVLink_mission_count_message(1, 1, 3, mav.MAV_MISSION_TYPE_MISSION))
        refusal = c.wait_for(lambda m: m.get_type() == "MISSION_ACK")
        assert refusal.type == mav.MAV_MISSION_UNSUPPORTED

        # Modes by the firmware's own numbers: another position hold is
        # flown, a mode the SITL does not fly is refused with a reason.
        other_hold = "POSCTL" if name == "px4" else "BRAKE"
        p2, p3 = profile.set_mode_params(profile.custom_mode_named(other_hold))
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, p2, p3).result == mav.MAV_RESULT_ACCEPTED
        c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and mavutil.mode_string_v10(m) == other_hold)
        p2, p3 = profile.set_mode_params(profile.custom_mode_named("ACRO"))
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, p2, p3).result == mav.MAV_RESULT_DENIED
        c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "ACRO is not emulated" in m.text)
        c.close()


def _take_over_with_attitude(c: MavClient, profile, params) -> int:
    """Into the firmware's offboard mode with hover attitude targets: PX4
    needs them streaming first, ArduPilot's GUIDED takes them once in it."""
    c.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    lpn = c.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")
    _hover_target(c, params, lpn.time_boot_ms, profile.hover_thrust_default)
    p2, p3 = profile.set_mode_params(profile.mode(OFFBOARD))
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, p2, p3).result == mav.MAV_RESULT_ACCEPTED
    return lpn.time_boot_ms


def _answer(c: MavClient, seconds: float, send) -> tuple[int, list]:
    """Answer every LOCAL_POSITION_NED for ``seconds`` of simulated time with ``send(t_ms)``."""
    t0 = None
    rows = []
    while True:
        for m in c.recv(0.5):
            if m.get_type() == "LOCAL_POSITION_NED":
                t0 = m.time_boot_ms if t0 is None else t0
                send(m.time_boot_ms)
                rows.append(m)
                if m.time_boot_ms - t0 >= seconds * 1000:
                    return m.time_boot_ms, rows


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_offboard_loss_ends_in_the_firmware_s_hold(name, params):
    """PX4: COM_OF_LOSS_T (1 s) without a set-point, then COM_OBL_RC_ACT's
    Position mode. ArduPilot: GUID_TIMEOUT (3 s), then GUIDED levels, stops
    rotating and holds its altitude. The times compared are the vehicle's
    (simulated) clock's, as its telemetry stamps them."""
    profile = PROFILES[name]
    timeout = profile.offboard_loss_default_s
    with _sitl(name, clock="realtime") as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        _take_over_with_attitude(c, profile, params)
        t_last, _ = _answer(c, 0.5, lambda t: _hover_target(c, params, t, profile.hover_thrust_default))
        assert sim.vehicles[0].counters["attitude_targets"] >= 50
        # Silent from here.
        text = c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "for" in m.text and " s" in m.text, 60)
        ap = sim.vehicles[0].autopilot
        # The step of the text: the vehicle sends a step's streams, then its texts.
        at = next(i for i, m in enumerate(c.log) if m is text)
        t_text = max(m.time_boot_ms for m in c.log[:at] if m.get_type() == "LOCAL_POSITION_NED")
        # Not before the firmware's timeout after the last set-point sent, and
        # within two steps of it after the last one the vehicle received
        # (simulated times both: a loaded machine delays the client's answers).
        assert t_text - t_last >= timeout * 1000 - 10, text.text
        assert t_text <= (ap.command_t + timeout) * 1000 + 20, (text.text, t_text, ap.command_t)
        # Two more simulated seconds in what the firmware does then.
        _, rows = _answer(c, 2.0, lambda t: None)
        att = c.wait_for(lambda m: m.get_type() == "ATTITUDE")
        hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT", 30)
        last = rows[-1]
        if name == "px4":
            assert mavutil.mode_string_v10(hb) == "POSCTL" and ap.counters["failsafe_entries"] == 1
            assert math.hypot(last.vx, last.vy) < 0.2 and abs(last.vz) < 0.2  # a position hold
        else:
            assert mavutil.mode_string_v10(hb) == "GUIDED" and ap.counters["guided_timeouts"] == 1
            trim_roll = hover_trim(params, 0.0).state[6]
            # Level (the hover roll trim) within 2 degrees, no climb or sink beyond 0.1 m/s.
            assert abs(att.roll - trim_roll) < math.radians(2.0) and abs(att.pitch) < math.radians(2.0)
            assert abs(last.vz) < 0.1
        c.close()


def test_ardupilot_ignores_actuator_controls(params):
    """ArduCopter has no handler for SET_ACTUATOR_CONTROL_TARGET: in GUIDED
    a full roll command changes nothing (the vehicle holds its position)."""
    with _sitl("ardupilot", start_gate=False, lockstep_timeout_s=0.002) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        p2, p3 = ARDUPILOT.set_mode_params(ARDUPILOT.mode(OFFBOARD))
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, p2, p3).result == mav.MAV_RESULT_ACCEPTED
        roll = params.hover_input.copy()
        roll[0] = params.limits.roll_moment_nm[1]
        _, rows = _answer(c, 1.0, lambda t: c.actuate(roll, t, params))
        att = c.wait_for(lambda m: m.get_type() == "ATTITUDE")
        assert sim.vehicles[0].counters["ignored_actuator_controls"] >= 90
        assert abs(att.roll) < math.radians(5.0)  # a full roll moment for 1 s would have rolled it over
        assert max(math.hypot(m.x, m.y - 0.0) for m in rows) < 0.2
        c.close()


def test_attitude_loop_tracks_a_tilt_and_hover_thrust_hovers(params):
    """The emulated attitude and rate loop alone (no sockets): a 5 degree
    roll set-point is reached within 0.3 degrees after 2 s (the integrators
    settled), and the hover-thrust parameter's thrust holds the height."""
    for name in ("px4", "ardupilot"):
        world = World.from_scenario(quiet_scenario(autopilot=name))
        ap = world.autopilots[0]
        assert ap.firmware is firmware_named(name)
        trim = hover_trim(params, 0.0).state
        thrust = PROFILES[name].hover_thrust_default
        level = AttitudeSetpoint(euler_to_quaternion(trim[6], trim[7], 0.0), (0.0, 0.0, 0.0), thrust)
        ap.receive_attitude(level, world.t)
        assert world.set_mode(0, WORLD_OFFBOARD) is None
        for _ in range(200):
            ap.receive_attitude(level, world.t)
            world.step(None, 0.01)
        assert abs(world.states[0, 5]) < 0.05  # m/s: hover thrust hovers the nominal airframe
        tilt = AttitudeSetpoint(euler_to_quaternion(trim[6] + math.radians(5.0), trim[7], 0.0), (0.0,) * 3, thrust)
        for _ in range(200):
            ap.receive_attitude(tilt, world.t)
            world.step(None, 0.01)
        assert world.states[0, 6] == pytest.approx(trim[6] + math.radians(5.0), abs=math.radians(0.3)), name
        assert np.all(np.isfinite(world.states))


def test_set_mode_arguments_are_what_pymavlink_sends():
    """DO_SET_MODE's param2/param3 as pymavlink (MAVProxy) sends them for
    PX4 (``mavutil.px4_map``: main mode, sub-mode) and for ArduCopter (the
    mode number), and back to the custom mode the vehicle reports."""
    for name, (main, sub) in (("OFFBOARD", (6, 0)), ("LOITER", (4, 3)), ("POSCTL", (3, 0)), ("LAND", (4, 6))):
        mode = PX4.custom_mode_named(name)
        assert PX4.set_mode_params(mode) == (main, sub)
        assert mavutil.px4_map[name][1:] == (main, sub)
        assert PX4.custom_mode_of(main, sub) == mode
    assert PX4.custom_mode_of(6, 3) == PX4.custom_mode_named("OFFBOARD")  # a sub-mode only under AUTO
    for name in ("GUIDED", "LOITER", "LAND", "BRAKE"):
        number = {v: k for k, v in mavutil.mode_mapping_acm.items()}[name]
        assert ARDUPILOT.set_mode_params(number) == (number, 0) and ARDUPILOT.custom_mode_of(number, 0) == number
    assert PX4.custom_mode_of(math.nan, 0) is None


def test_scenario_keys_name_what_is_wrong(tmp_path):
    """The ``autopilot`` and ``output`` keys: one message naming the key,
    also for the one combination no firmware flies (ArduPilot, actuators)."""
    import yaml

    from companion.config.loader import ConfigError
    from companion.config.scenario import load_scenario

    base = yaml.safe_load((Path(__file__).resolve().parents[2] / "configs" / "two_helicopters.yaml").read_text())
    base["helicopter"] = str(Path(__file__).resolve().parents[2] / "configs" / "ikarus_eco.yaml")
    cases = [
        ({"autopilot": "betaflight"}, "autopilot: must be one of px4, ardupilot; got 'betaflight'"),
        ({"output": "rates"}, "output: must be one of actuators, attitude; got 'rates'"),
        ({"autopilot": "ardupilot"}, "output: autopilot ardupilot takes no actuator controls"),
    ]
    for extra, message in cases:
        path = tmp_path / "s.yaml"
        path.write_text(yaml.safe_dump({**base, **extra}))
        with pytest.raises(ConfigError) as info:
            load_scenario(path)
        assert message in str(info.value), str(info.value)
    path.write_text(yaml.safe_dump({**base, "autopilot": "ardupilot", "output": "attitude"}))
    sc = load_scenario(path)
    assert (sc.autopilot, sc.output) == ("ardupilot", "attitude")
