"""The SITL over real UDP with a scripted pymavlink client."""

from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support.mavclient import OFFBOARD_ARGS, MavClient
from support.mavproxy import MAVPROXY, start_mavproxy
from support.sitl import quiet_scenario, running

from companion.config.fleet import IDEAL
from companion.config.scenario import VehicleSpec, load_scenario
from companion.config.statelog import read_state_log
from companion.mav.autopilots import PX4
from companion.mav.codec import mav
from companion.mav.link import AddressError
from sim_backend.simulator import SimOptions, Simulator
from sim_backend.vehicle import OFFBOARD

ROOT = Path(__file__).resolve().parents[2]


def test_hover_trim_hovers(params):
    with running(quiet_scenario(), start_gate=True) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        u = params.hover_input
        c.take_over(u, params)
        rows = c.fly(lambda t, m: u, params, 5.0)
        c.close()
    z = np.array([r[1].z for r in rows])
    n = np.array([r[1].x for r in rows])
    # The controls travel as float32: T_M is off by < 1e-6 N, which drifts
    # < 1e-5 m in 5 s; the bound leaves room for float32 positions.
    assert len(rows) >= 490
    assert np.abs(z + 10.0).max() < 1e-4 and np.abs(n).max() < 1e-4


def test_zero_thrust_falls_at_g_to_the_ground(params):
    with running(quiet_scenario(), start_gate=True) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.take_over(params.hover_input, params)
        rows = c.fly(lambda t, m: np.zeros(4), params, 3.0)
        c.close()
    t = np.array([r[0] for r in rows])
    vz = np.array([r[1].vz for r in rows])
    z = np.array([r[1].z for r in rows])
    accel = np.diff(vz) / np.diff(t)
    started = np.flatnonzero(accel > 1.0)[0]
    # dv/dt = g - (c_z / m) v: the first period falls at g to within the
    # drag of v < 0.1 m/s (0.01 m/s^2) and float32 telemetry.
    assert accel[started] == pytest.approx(params.gravity_mps2, abs=0.02)
    assert z.max() <= 0.0 + 1e-6  # never below the ground (NED: z <= 0)
    assert z[-1] == pytest.approx(0.0, abs=1e-6) and vz[-1] == 0.0


def test_roll_moment_step_gives_m_over_ixx(params):
    m_phi = 0.05
    with running(quiet_scenario(), start_gate=True) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.take_over(params.hover_input, params)
        u = params.hover_input + np.array([m_phi, 0, 0, 0])
        rows = c.fly(lambda t, m: u, params, 0.2)
        c.close()
    t = np.array([r[0] for r in rows])
    p = np.array([r[2].rollspeed for r in rows])
    accel = np.diff(p) / np.diff(t)
    started = np.flatnonzero(accel > 0)[0]  # the first period with the step applied
    # p_dot = M_phi / I_xx while p is small (gyroscopic terms ~ p^2): every
    # 10 ms step of the first 0.1 s; float32 telemetry limits it to ~1e-5.
    assert accel[started : started + 10] == pytest.approx(m_phi / params.inertia[0, 0], rel=1e-4)


def test_same_seed_same_trajectory_bit_for_bit(tmp_path, params):
    """Lockstep, turbulence and 20% uncertainty on: two runs, one log. In an
    ideal fleet: these clients answer the take-over's state twice (the hover
    input, then their feedback on the reported height), and with an EKF
    origin off home's altitude the two differ, so which one the first step
    meets would be the clients' race. A real fleet's noise is the same for a
    seed with real companions (tests/node/test_companion.py, the rtk case).
    The simulator ends at 2 s on its own, so the whole logs compare: the
    clients answer every state up to its last."""
    scenario = load_scenario().with_changes(
        vehicles=(VehicleSpec(1, 0, 0, -10), VehicleSpec(2, 5, 0, -10)), duration_s=2.0, fleet=IDEAL
    )
    logs = []
    for k in range(2):
        path = tmp_path / f"run{k}.bin"
        with running(scenario, 2.0, start_gate=True, state_log=str(path)) as (sim, st):
            clients = [MavClient(sim.options.base_port + s, target=s) for s in (1, 2)]
            for cl in clients:
                cl.take_over(params.hover_input, params)
            # Each client answers its own vehicle's state; run both by polling.
            import threading

            def drive(cl, gain):
                # Up to the last state the simulator sends (t = 1.99 s).
                cl.fly(
                    lambda t, m, g=gain: params.hover_input + np.array([0, 0, g * (-10.0 - m.z) - m.vz, 0]),
                    params,
                    1.99 - 1e-6,
                )

            threads = [threading.Thread(target=drive, args=(cl, 2.0)) for cl in clients]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            # The simulator's last step, once both answers are in: then it ends on its own.
            end = time.monotonic() + 60
            while st.summary is None and st.error is None and time.monotonic() < end:
                time.sleep(0.01)
            assert st.summary is not None and st.summary["sim_time_s"] == pytest.approx(2.0)
            for cl in clients:
                cl.close()
        logs.append(path.read_bytes())
    _header, rec = read_state_log(tmp_path / "run0.bin")
    assert rec.shape[0] == 200 and rec[-1, 0] == pytest.approx(2.0)  # every step, t = 0.01 .. 2 s
    assert logs[0] == logs[1]


def test_failsafe_takes_over_and_gives_back(params):
    with running(quiet_scenario(), start_gate=True, lockstep_timeout_s=0.05) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.take_over(params.hover_input, params)
        c.fly(lambda t, m: params.hover_input, params, 0.5)
        # Go silent: lockstep waits its timeout each step, then the vehicle's
        # own clock passes 0.3 s without a command.
        text = c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "failsafe" in m.text, timeout=60)
        hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT", timeout=5)
        assert PX4.mode_name(hb.custom_mode) == "POSCTL" and hb.system_status == mav.MAV_STATE_CRITICAL
        assert "POSCTL" in text.text  # PX4's COM_OBL_RC_ACT default: Position mode
        # Commands resume: offboard again (and a heartbeat says so).
        # Out of offboard the vehicle is not waited for, so a client slowed by
        # a loaded machine may need more simulated time to stream its way
        # back in: up to 12 s, in 1.5 s turns, until it says so and a
        # heartbeat after that says OFFBOARD.
        mark = len(c.log)
        for _ in range(8):
            c.fly(lambda t, m: params.hover_input, params, 1.5)
            after = c.log[mark:]
            back = [i for i, m in enumerate(after) if m.get_type() == "STATUSTEXT" and "back: offboard" in m.text]
            later = [m for m in after[back[0] :] if m.get_type() == "HEARTBEAT"] if back else []
            if later and PX4.mode_name(later[-1].custom_mode) == "OFFBOARD":
                break
        assert any(m.get_type() == "STATUSTEXT" and "back: offboard" in m.text for m in after)
        beats = [m for m in after if m.get_type() == "HEARTBEAT"]
        assert (
            beats
            and PX4.mode_name(beats[-1].custom_mode) == "OFFBOARD"
            and beats[-1].system_status == mav.MAV_STATE_ACTIVE
        )
        c.close()
    assert sim.vehicles[0].autopilot.counters["failsafe_entries"] == 1
    assert sim.summary()["vehicles"][1]["failsafe_entries"] == 1


def test_commands_are_acknowledged_and_parameters_listed(params):
    with running(quiet_scenario(), clock="realtime") as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        assert hb.type == mav.MAV_TYPE_HELICOPTER and hb.autopilot == mav.MAV_AUTOPILOT_PX4
        assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED  # an air start is armed, in hover-hold
        ack = c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        # The reply may come before the ACK: look in everything received.
        if not any(m.get_type() == "AUTOPILOT_VERSION" for m in c.log):
            c.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION")
        assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, 20000).result == 0
        odo = c.wait_for(lambda m: m.get_type() == "ODOMETRY")
        assert odo.z == pytest.approx(-10.0, abs=0.1)
        # Offboard without actuator commands streaming is refused, with a reason.
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, *OFFBOARD_ARGS).result == mav.MAV_RESULT_DENIED
        c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "offboard refused" in m.text)
        assert c.command(31999).result == mav.MAV_RESULT_UNSUPPORTED
        c.send(mav.MAVLink_param_request_list_message(1, 1))
        names = set()
        end = time.monotonic() + 5
        while time.monotonic() < end and len(names) < 12:
            for m in c.recv(0.2):
                if m.get_type() == "PARAM_VALUE":
                    names.add(m.param_id)
        assert {"SIM_MASS_KG", "FS_TIMEOUT_S", "MAV_SYS_ID", "COM_OF_LOSS_T"} <= names
        c.send(mav.MAVLink_timesync_message(0, 12345))
        ts = c.wait_for(lambda m: m.get_type() == "TIMESYNC")
        assert ts.ts1 == 12345 and ts.tc1 > 0
        c.close()


def test_bad_actuator_commands_are_rejected_and_counted(params):
    with running(quiet_scenario(), start_gate=True) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.take_over(params.hover_input, params)
        rows = c.fly(lambda t, m: params.hover_input, params, 0.1)
        t_ms = int(rows[-1][0] * 1000)
        nan = [float("nan")] * 8
        c.send(mav.MAVLink_set_actuator_control_target_message(t_ms * 1000, 0, 1, 1, nan))
        c.send(mav.MAVLink_set_actuator_control_target_message(t_ms * 1000, 0, 7, 1, [0.0] * 8))  # another system
        c.send(mav.MAVLink_set_actuator_control_target_message(t_ms * 1000, 0, 1, 1, [5.0, 0, 0, 2.0, 0, 0, 0, 0]))
        time.sleep(0.3)
        c.fly(lambda t, m: params.hover_input, params, 0.1)
        c.close()
    counters = sim.vehicles[0].counters
    assert counters["rejected_nonfinite"] == 1
    assert counters["wrong_target"] >= 1
    assert counters["saturated"] == 1


def test_hostile_bytes_leave_it_running_and_counting(params, rng):
    with running(quiet_scenario(), start_gate=True) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.take_over(params.hover_input, params)
        good = c.codec.encode(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        frame = c.codec.encode(mav.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0] * 8))
        attacks = 0
        for k in range(3000):
            kind = k % 5
            if kind == 0:
                data = rng.integers(0, 256, rng.integers(1, 300), dtype=np.uint8).tobytes()
            elif kind == 1:  # bit flips
                b = bytearray(frame)
                b[rng.integers(0, len(b))] ^= 1 << rng.integers(0, 8)
                data = bytes(b)
            elif kind == 2:  # truncation
                data = frame[: rng.integers(1, len(frame))]
            elif kind == 3:  # wrong length byte
                b = bytearray(frame)
                b[1] = rng.integers(0, 256)
                data = bytes(b)
            else:  # a valid frame glued to garbage
                data = good + rng.integers(0, 256, 20, dtype=np.uint8).tobytes()
            c.send_raw(data)
            attacks += 1
        # Still flying: it answers and keeps stepping.
        rows = c.fly(lambda t, m: params.hover_input, params, 0.5)
        c.close()
    assert len(rows) >= 45
    counts = sim.vehicles[0].codec.counters
    rejected = counts["bad_crc"] + counts["malformed"] + counts["truncated"] + counts["unknown_id"]
    assert rejected >= 0.6 * attacks  # some mutations land on a valid frame or are absorbed as a prefix
    assert sim.vehicles[0].mode == OFFBOARD


def test_cli_rejects_a_bad_address_in_one_line():
    out = subprocess.run(
        [sys.executable, "-m", "sim_backend.cli", "--out", "udpout:127.0.0.1:99999"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.strip() == "heliform-sitl: 'udpout:127.0.0.1:99999': port 99999 is outside 1..65535"


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy comes with the test extra")
def test_mavproxy_sees_the_paper_six(tmp_path):
    """heliform-sitl with no scenario starts six
    helicopters and MAVProxy on udpin:127.0.0.1:PORT detects each of them."""
    port = random.randrange(30000, 40000)
    base = random.randrange(40000, 50000, 10)
    sitl = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_backend.cli",
            "--out",
            f"udpout:127.0.0.1:{port}",
            "--base-port",
            str(base),
            "--duration",
            "30",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        proc = start_mavproxy(port, tmp_path)
        seen = set()
        end = time.monotonic() + 25
        lines = []
        os.set_blocking(proc.stdout.fileno(), False)
        while time.monotonic() < end and len(seen) < 6:
            line = proc.stdout.readline()
            if not line:
                time.sleep(0.05)
                continue
            lines.append(line)
            if line.startswith("Detected vehicle"):
                seen.add(line.split()[2].split(":")[0])
        proc.terminate()
        proc.wait(timeout=10)
    finally:
        sitl.terminate()
        sitl.wait(timeout=10)
    assert seen == {"1", "2", "3", "4", "5", "6"}, "".join(lines)


def test_an_older_command_does_not_replace_a_newer_one(params):
    """A relay or a radio may reorder datagrams: the command stamped later
    stays, the late-arriving older one is counted and dropped."""
    with running(quiet_scenario(), start_gate=True) as (sim, _):
        c = MavClient(sim.options.base_port + 1)
        c.take_over(params.hover_input, params)
        rows = c.fly(lambda t, m: params.hover_input, params, 0.1)
        t_ms = round(rows[-1][0] * 1000)
        newer = params.hover_input * np.array([1.0, 1.0, 1.02, 1.0])
        c.actuate(newer, t_ms, params)
        c.actuate(params.hover_input, t_ms - 10, params)  # older, arriving second
        time.sleep(0.3)
        v = sim.vehicles[0]
        applied = v.command.copy()
        c.close()
    assert v.counters["stale_commands"] == 1
    # float32 on the wire: the newer command to 1e-6 relative.
    np.testing.assert_allclose(applied, newer, rtol=1e-6)


def _free_block(n: int = 6) -> int:
    """A base port whose vehicles' ports 1..n are free now (real sockets, closed again)."""
    for _ in range(50):
        base = random.randrange(20000, 60000, 10)
        socks = []
        try:
            for s in range(1, n + 1):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sock)
                sock.bind(("127.0.0.1", base + s))
            return base
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
    raise RuntimeError("no free block of UDP ports on 127.0.0.1")


def _sitl_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim_backend.cli", "--duration", "0.1", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_on_a_busy_port_names_it_in_one_line():
    base = _free_block()
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", base + 3))  # vehicle 3's port, taken
    try:
        out = _sitl_cli("--base-port", str(base))
    finally:
        squatter.close()
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert f"cannot bind UDP 127.0.0.1:{base + 3}" in out.stderr and "--base-port" in out.stderr


def test_cli_with_an_address_this_host_does_not_have_names_it_in_one_line():
    # 192.0.2.1 is TEST-NET-1 (RFC 5737): documentation only, on no host.
    out = _sitl_cli("--bind", "192.0.2.1", "--base-port", str(_free_block()))
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "cannot bind UDP 192.0.2.1:" in out.stderr and "--bind" in out.stderr


def test_a_simulator_that_cannot_bind_closes_what_it_opened():
    base = _free_block()
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", base + 4))
    try:
        with pytest.raises(AddressError, match=f"127.0.0.1:{base + 4}"):
            Simulator(load_scenario(), SimOptions(base_port=base))
    finally:
        squatter.close()
    # Vehicles 1-3 had bound their ports: they are free again.
    for s in (1, 2, 3):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", base + s))
        sock.close()
