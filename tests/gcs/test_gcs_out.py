"""``fly`` leaves the user's ground-station port alone and copies its
telemetry there (``--gcs-out``), paced by ``--speedup``: a real MAVProxy
listening where the flight sends watches both helicopters live."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil
from support.flight import free_block
from support.mavproxy import MAVPROXY, start_mavproxy

from companion.mav.link import AddressError
from groundstation.flight import GCS_OUT_DEFAULT, GroundLink, parse_gcs_out

ROOT = Path(__file__).resolve().parents[2]
GCS = [sys.executable, "-m", "groundstation.cli"]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_gcs_out_forms():
    assert parse_gcs_out(GCS_OUT_DEFAULT) == ("127.0.0.1", 14550)
    assert parse_gcs_out("none") is None
    assert parse_gcs_out("127.0.0.1:14551") == ("127.0.0.1", 14551)
    with pytest.raises(AddressError, match=r"^--gcs-out udpin:127.0.0.1:14550: .* must be udpout:HOST:PORT"):
        parse_gcs_out("udpin:127.0.0.1:14550")


def test_a_taken_port_is_an_error_not_a_silent_move():
    """An explicit ground-station port that is taken says so; it never moves elsewhere unannounced."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(AddressError, match=rf"^cannot open the ground station's UDP socket on 127.0.0.1:{port}: "):
            GroundLink(None, port)


def test_cli_refuses_a_gcs_out_it_cannot_send_to_in_one_line(tmp_path):
    res = subprocess.run(
        [*GCS, "fly", "configs/two_helicopters.yaml", "--out", str(tmp_path), "--gcs-out", "udpin:127.0.0.1:14550"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "heliform-gcs: --gcs-out udpin:127.0.0.1:14550: the flight sends its telemetry there, so it must be "
        "udpout:HOST:PORT (a ground station listening with udpin:HOST:PORT), or none"
    ]


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy comes with the test extra")
def test_mavproxy_on_the_gcs_port_watches_a_paced_flight(tmp_path):
    """MAVProxy holds the ground-station port (``udpin``) before the flight
    starts; the flight still starts, listens elsewhere, and MAVProxy detects
    both vehicles and logs their positions and the companions' formation error."""
    port = _free_udp_port()
    mav_log = tmp_path / "mavproxy.tlog"
    proxy = start_mavproxy(port, tmp_path, mav_log)
    out = tmp_path / "flight"
    duration, speedup = 3.0, 2.0
    try:
        res = subprocess.run(
            [
                *GCS,
                "fly",
                "configs/two_helicopters.yaml",
                "--out",
                str(out),
                "--no-progress",
                "--duration",
                str(duration),
                "--speedup",
                str(speedup),
                "--gcs-out",
                f"udpout:127.0.0.1:{port}",
                "--base-port",
                str(free_block()),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        proxy.terminate()
        proxy_out, _ = proxy.communicate(timeout=30)
    assert res.returncode == 0, res.stdout + res.stderr
    info = json.loads((out / "flight.json").read_text())
    assert info["gcs_out"] == f"127.0.0.1:{port}"
    assert int(info["gcs"].rsplit(":", 1)[1]) != port  # the flight listens elsewhere
    summary = json.loads((out / "summary.json").read_text())
    assert summary["gcs_out"]["datagrams"] > 0
    detected = {line.split()[2].split(":")[0] for line in proxy_out.splitlines() if line.startswith("Detected vehicle")}
    assert {"1", "2"} <= detected, proxy_out
    log = mavutil.mavlogfile(str(mav_log))
    positions, ferr = set(), set()
    while (m := log.recv_match()) is not None:
        if m.get_type() == "LOCAL_POSITION_NED":
            positions.add(m.get_srcSystem())
        elif m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "ferr_m":
            ferr.add(m.get_srcSystem())
    assert positions == {1, 2}
    assert 2 in ferr
    # Paced: 300 steps of 10 ms at 2x take at least 299 x 5 ms of wall time
    # between the first step and the last (a lower bound, true however busy the machine).
    sitl = json.loads((out / "sitl.json").read_text())
    assert sitl["speedup"] == speedup and sitl["steps"] == 300
    assert sitl["flying_wall_s"] >= (sitl["steps"] - 1) * 0.01 / speedup
