"""A user's own ground station beside ``heliform-gcs fly``, both ways
(``--gcs-out`` as a MAVLink router): MAVProxy reads every vehicle's
parameters without an FTP time-out and changes a vehicle's mode, which the
flight's summary records; MAVSDK connects to a vehicle and reads its
parameters and flight mode.

Each flight is flown as long as the test needs it (a long ``--duration``,
ended with SIGINT once the clients are done), so no wall-clock window
decides anything, however busy the machine."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from support.flight import free_block
from support.mavproxy import MAVPROXY, MavProxyConsole

from groundstation.analysis import read_tlog

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = "configs/two_helicopters.yaml"
LOITER = 4 << 16 | 3 << 24  # PX4's AUTO.LOITER
OFFBOARD = 6 << 16
START_S = 600.0  # kernels, forks and the start gate of a busy 2-core machine: bounded, generous


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Flight:
    """``heliform-gcs fly`` with its ground station's copy at ``port``, flying until stopped."""

    def __init__(self, out: Path, port: int, *extra: str) -> None:
        self.out = out
        self.log = (out.parent / "fly.log").open("w")
        self.proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "groundstation.cli", "fly", SCENARIO),
                *("--out", str(out), "--no-progress", "--no-plots", "--duration", "3600", "--speedup", "1"),
                *("--gcs-out", f"udpout:127.0.0.1:{port}", "--base-port", str(free_block()), *extra),
            ],
            cwd=ROOT,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def wait_flying(self) -> None:
        end = time.monotonic() + START_S
        while time.monotonic() < end and self.proc.poll() is None:
            try:
                if json.loads((self.out / "flight.json").read_text())["state"] == "flying":
                    return
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.2)
        raise AssertionError(f"the flight never flew:\n{(self.out.parent / 'fly.log').read_text()}")

    def printed(self) -> str:
        return (self.out.parent / "fly.log").read_text()

    def stop(self) -> dict:
        """SIGINT, as Ctrl-C: the flight stops its processes and writes its summary."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=120)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.log.close()
        return json.loads((self.out / "summary.json").read_text())


def _param_counts(messages, sysid: int) -> tuple[set[int], set[int]]:
    """(indices, announced counts) of the PARAM_VALUEs vehicle ``sysid`` sent."""
    idx, counts = set(), set()
    for _, m in messages:
        if m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            idx.add(m.param_index)
            counts.add(m.param_count)
    return idx, counts


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy comes with the test extra")
def test_mavproxy_reads_every_vehicle_and_its_mode_change_is_in_the_summary(tmp_path):
    port = _free_udp_port()
    flight = Flight(tmp_path / "flight", port)
    (tmp_path / "mavproxy").mkdir()
    console = None
    try:
        flight.wait_flying()
        console = MavProxyConsole(port, tmp_path / "mavproxy", tmp_path / "mavproxy.tlog")
        # Its target is the first vehicle it hears; it fetches the target's parameters.
        console.wait_for(lambda t: "Detected vehicle 2:1" in t and "Received" in t, "read a vehicle's parameters")
        first = 1 if "online system 1" in console.text else 2
        other = 3 - first
        console.type(f"vehicle {other}")
        console.wait_for(lambda t: t.count("Received") >= 2, f"read vehicle {other}'s parameters")
        console.type("vehicle 1")
        # PX4's DO_SET_MODE: custom mode enabled, main mode AUTO (4), sub mode LOITER (3).
        typed = len(console.text)
        console.type("long DO_SET_MODE 1 4 3")
        console.wait_for(lambda t: "DO_SET_MODE: ACCEPTED" in t[typed:], "got its mode change accepted")
        # The vehicle's next heartbeat (1 Hz) says LOITER, and its companion leaves it there.
        console.wait_for(lambda t: "Mode LOITER" in t[typed:], "saw vehicle 1 in LOITER")
    finally:
        summary = flight.stop()
        text = console.close() if console is not None else ""
    assert "FTP: request timed out" not in text, text  # FTP refused at once (a NAK): the parameter protocol
    assert text.count("Received 12 parameters") == 2, text
    theirs = [(m._timestamp, m) for m in _mavproxy_log(tmp_path / "mavproxy.tlog")]
    for s in (1, 2):
        idx, counts = _param_counts(theirs, s)
        assert len(counts) == 1 and idx == set(range(counts.pop())), (s, idx)
    [event] = [e for e in summary["events"] if e["kind"] == "outside" and "DO_SET_MODE" in e["what"]]
    assert event["sysid"] == 1
    assert event["what"].startswith(f"outside 255:230 (127.0.0.1:{port}): COMMAND_LONG MAV_CMD_DO_SET_MODE(1, 4, 3)")
    assert event["what"].endswith("to vehicle 1: vehicle 1 accepted")
    # It reached the vehicle: vehicle 1 reported LOITER after flying OFFBOARD,
    # and stayed there: its companion does not fight the user's ground station.
    modes = [m.custom_mode for _, m in read_tlog(tmp_path / "flight" / "flight.tlog") if _is_vehicle_heartbeat(m, 1)]
    assert OFFBOARD in modes and LOITER in modes[modes.index(OFFBOARD) :]
    after = modes[modes.index(LOITER, modes.index(OFFBOARD)) :]
    assert OFFBOARD not in after, after
    said = [e for e in summary["events"] if e["sysid"] == 1 and "by another: not taken back" in e["what"]]
    assert len(said) == 1 and said[0]["kind"] == "warning", summary["events"]
    outside = summary["gcs_out"]["from_outside"]
    assert outside["ids"] == ["255:230"] and outside["messages"] > 0 and outside["routed_datagrams"] > 0


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy comes with the test extra")
def test_a_signed_flight_lets_a_keyless_mavproxy_read_and_only_a_keyed_one_command(tmp_path):
    """``fly --signing-key K --allow-unsigned-readonly``: MAVProxy without
    the key reads the parameters (FTP's read refused at once, no time-out);
    its unsigned mode change is refused by the vehicle and recorded so;
    with the key (``signing key PASSPHRASE``) the same command is accepted."""
    key = tmp_path / "fleet.key"
    key.write_text("heliform-router-test\n")  # a passphrase, as MAVProxy's 'signing key' takes it
    key.chmod(0o600)
    port = _free_udp_port()
    flight = Flight(tmp_path / "flight", port, "--signing-key", str(key), "--allow-unsigned-readonly")
    (tmp_path / "mavproxy").mkdir()
    console = None
    try:
        flight.wait_flying()
        console = MavProxyConsole(port, tmp_path / "mavproxy")
        console.wait_for(lambda t: "Received" in t and "online system 1" in t, "read vehicle 1's parameters")
        console.type("long DO_SET_MODE 1 4 3")
        end = time.monotonic() + START_S
        while "DO_SET_MODE(1, 4, 3) to vehicle 1 (not signed" not in flight.printed():
            assert time.monotonic() < end and flight.proc.poll() is None, flight.printed()
            time.sleep(0.1)
        console.type("signing key heliform-router-test")
        typed = len(console.text)
        console.type("long DO_SET_MODE 1 4 3")
        console.wait_for(lambda t: "DO_SET_MODE: ACCEPTED" in t[typed:], "got its signed mode change accepted")
    finally:
        summary = flight.stop()
        text = console.close() if console is not None else ""
    assert "FTP: request timed out" not in text, text
    assert "Received 12 parameters" in text
    refused, accepted = [e["what"] for e in summary["events"] if e["kind"] == "outside" and "DO_SET_MODE" in e["what"]]
    assert refused.endswith("to vehicle 1 (not signed with the flight's key: refused)")  # and no answer came
    assert accepted.endswith("to vehicle 1: vehicle 1 accepted")
    sitl = json.loads((tmp_path / "flight" / "sitl.json").read_text())
    assert sitl["vehicles"]["1"]["unsigned_rejected"] >= 1  # the vehicle's own check refused the unsigned one
    assert sitl["vehicles"]["1"]["unsigned_accepted"] >= 1  # and answered the unsigned reads


def _is_vehicle_heartbeat(m, sysid: int) -> bool:
    return m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1


def _mavproxy_log(path: Path) -> list:
    log = mavutil.mavlogfile(str(path))
    out = []
    while (m := log.recv_match()) is not None:
        out.append(m)
    return out


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:path is deprecated:DeprecationWarning")  # mavsdk_grpc finding its mavsdk_server
def test_mavsdk_reads_a_vehicle_s_parameters_and_mode_beside_a_flight(tmp_path):
    """MAVSDK (mavsdk_server) on the ground-station port connects to one
    vehicle and reads all its parameters and its flight mode."""
    mavsdk = pytest.importorskip("mavsdk_grpc")
    port = _free_udp_port()
    flight = Flight(tmp_path / "flight", port)

    async def first(stream):
        async for item in stream:
            return item

    async def read() -> dict:
        drone = mavsdk.System(port=_free_tcp_port())
        await drone.connect(system_address=f"udpin://127.0.0.1:{port}")
        async for state in drone.core.connection_state():
            if state.is_connected:
                break
        params = await drone.param.get_all_params()
        return {
            "floats": {p.name: p.value for p in params.float_params},
            "ints": {p.name: p.value for p in params.int_params},
            "mode": str(await first(drone.telemetry.flight_mode())),
            "armed": await first(drone.telemetry.armed()),
        }

    try:
        flight.wait_flying()
        seen = asyncio.run(asyncio.wait_for(read(), START_S))
    finally:
        summary = flight.stop()
    assert seen["mode"] in ("OFFBOARD", "HOLD") and seen["armed"] is True
    # All of a vehicle's parameters, as it announced them on the way (the flight's own log).
    ours = read_tlog(tmp_path / "flight" / "flight.tlog")
    names = {m.param_id for _, m in ours if m.get_type() == "PARAM_VALUE" and m.get_srcComponent() == 1}
    counts = {m.param_count for _, m in ours if m.get_type() == "PARAM_VALUE"}
    assert len(counts) == 1 and len(seen["floats"]) + len(seen["ints"]) == counts.pop()
    assert set(seen["floats"]) | set(seen["ints"]) == names
    assert "MPC_THR_HOVER" in seen["floats"]
    outside = summary["gcs_out"]["from_outside"]
    assert outside["ids"] == ["245:190"]  # MAVSDK's own ids as a ground station


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
