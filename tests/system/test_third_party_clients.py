"""MAVProxy and MAVSDK-Python, the real clients, see the SITL's vehicles as the firmware they emulate."""

from __future__ import annotations

import asyncio
import os
import random
import time
from pathlib import Path

import pytest
from support.mavclient import MavClient
from support.mavproxy import MAVPROXY, start_mavproxy
from support.sitl import quiet_scenario, running

from companion.config.scenario import VehicleSpec
from companion.mav.autopilots import PROFILES
from companion.mav.codec import mav
from companion.mav.link import parse_address


class MavProxy:
    """mavproxy.py on udpin:127.0.0.1:PORT, its console lines collected."""

    def __init__(self, port: int, tmp: Path) -> None:
        self.proc = start_mavproxy(port, tmp)
        os.set_blocking(self.proc.stdout.fileno(), False)
        self.lines: list[str] = []

    def wait_for(self, text: str, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in line for line in self.lines):
                return
            line = self.proc.stdout.readline()
            if line:
                self.lines.append(line)
            else:
                time.sleep(0.05)
        raise AssertionError(f"MAVProxy never printed {text!r}:\n" + "".join(self.lines))

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy comes with the test extra")
@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_mavproxy_shows_the_firmware_s_mode_names(name, tmp_path):
    """MAVProxy names the modes as for that firmware (LOITER, then PX4's
    POSCTL or ArduPilot's GUIDED), fetches the parameters without an FTP
    time-out and sees no fence breach. With ArduPilot, a vehicle armed after
    MAVProxy has its parameters (ARMING_CHECK = 1) shows no "Arming checks
    disabled" either (PX4 has no ARMING_CHECK: MAVProxy says it for PX4)."""
    profile = PROFILES[name]
    port = random.randrange(30000, 40000)
    scenario = quiet_scenario(autopilot=name)
    if name == "ardupilot":
        scenario = scenario.with_changes(vehicles=(VehicleSpec(1, 0.0, 0.0, -10.0, 0.0, "ground"),))
    with running(scenario, clock="realtime", outs=(parse_address(f"udpout:127.0.0.1:{port}"),)) as (sim, _):
        proxy = MavProxy(port, tmp_path)
        c = MavClient(sim.options.base_port + 1)
        try:
            proxy.wait_for("Detected vehicle 1:1")
            proxy.wait_for("Received")  # ... N parameters: by the parameter protocol, FTP refused at once
            if name == "ardupilot":
                assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
                proxy.wait_for("ARMED")
            proxy.wait_for("Mode LOITER")
            other = "POSCTL" if name == "px4" else "GUIDED"
            p2, p3 = profile.set_mode_params(profile.custom_mode_named(other))
            assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, p2, p3).result == mav.MAV_RESULT_ACCEPTED
            proxy.wait_for(f"Mode {other}")
        finally:
            c.close()
            proxy.close()
    out = "".join(proxy.lines)
    assert "fence breach" not in out and "ACRO" not in out and "ALT_HOLD" not in out
    assert "ftp" not in out.lower(), out
    if name == "ardupilot":
        assert "Arming checks disabled" not in out, out
    assert sim.vehicles[0].counters["ftp_refused"] >= 1  # MAVProxy tried FTP and was told no


def _mavsdk():
    return pytest.importorskip("mavsdk_grpc")


@pytest.mark.filterwarnings("ignore:path is deprecated:DeprecationWarning")  # mavsdk_grpc finding its mavsdk_server
def test_mavsdk_reads_a_px4_vehicle_and_its_offboard_holds_it():
    """MAVSDK-Python (mavsdk_server) connects to a px4-profile vehicle,
    reads position, attitude, armed and flight mode (HOLD, not UNKNOWN),
    and its Offboard plugin's attitude-rate set-points (zero rates, thrust
    at MPC_THR_HOVER) switch it to OFFBOARD and hold it: after 3 s within
    0.5 m of its height and 5 degrees of its attitude."""
    mavsdk = _mavsdk()
    from mavsdk_grpc.offboard import AttitudeRate

    port = random.randrange(30000, 40000)
    out = (parse_address(f"udpout:127.0.0.1:{port}"),)

    async def first(stream):
        async for item in stream:
            return item

    async def fly() -> dict:
        drone = mavsdk.System(port=random.randrange(50100, 50900))
        await drone.connect(system_address=f"udpin://0.0.0.0:{port}")
        async for state in drone.core.connection_state():
            if state.is_connected:
                break
        seen = {
            "position": await first(drone.telemetry.position()),
            "attitude": await first(drone.telemetry.attitude_euler()),
            "armed": await first(drone.telemetry.armed()),
            "mode": str(await first(drone.telemetry.flight_mode())),
        }
        await drone.offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.5))
        await drone.offboard.start()
        async for mode in drone.telemetry.flight_mode():
            if str(mode) == "OFFBOARD":
                break
        seen["offboard_mode"] = "OFFBOARD"
        await asyncio.sleep(3.0)
        seen["attitude_after"] = await first(drone.telemetry.attitude_euler())
        seen["ned_after"] = await first(drone.telemetry.position_velocity_ned())
        await drone.offboard.stop()
        return seen

    with running(quiet_scenario(), clock="realtime", outs=out) as (sim, _):
        seen = asyncio.run(asyncio.wait_for(fly(), 60))
        targets = sim.vehicles[0].counters["attitude_targets"]
    assert seen["mode"] == "HOLD" and seen["armed"] is True
    assert seen["position"].relative_altitude_m == pytest.approx(10.0, abs=0.1)
    roll0 = seen["attitude"].roll_deg
    assert abs(seen["attitude_after"].roll_deg - roll0) < 5.0 and abs(seen["attitude_after"].pitch_deg) < 5.0
    assert seen["ned_after"].position.down_m == pytest.approx(-10.0, abs=0.5)
    assert targets >= 40  # MAVSDK streams its set-point at 20 Hz or more
