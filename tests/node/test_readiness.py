"""Readiness: sockets bound first, BOOT heartbeats while loading, STANDBY / ACTIVE once ready."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time

import pytest
from support.flight import ROOT

from companion.core.formation import L_ALPHA
from companion.mav.codec import Codec, mav
from companion.mav.link import parse_address
from companion.mav.protocol import COMPANION_COMPID, ROLE_COMMAND, Role, role_to_command
from companion.node.network import FormationNetwork
from companion.node.readiness import Loading


class Ground:
    """A ground station's socket on loopback."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.codec = Codec(255, 190)
        self.port = self.sock.getsockname()[1]

    def send(self, msg, port: int) -> None:
        self.sock.sendto(self.codec.encode(msg), ("127.0.0.1", port))

    def wait_for(self, pred, seconds: float = 30.0):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in self.codec.decode(data):
                if pred(m):
                    return m
        raise AssertionError("no matching message")

    def close(self) -> None:
        self.sock.close()


def request_heartbeat(sysid: int):
    return mav.MAVLink_command_long_message(
        sysid, COMPANION_COMPID, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0
    )


def is_heartbeat(status: int):
    return lambda m: (
        m.get_type() == "HEARTBEAT"
        and m.get_srcComponent() == COMPANION_COMPID
        and m.type == mav.MAV_TYPE_ONBOARD_CONTROLLER
        and m.autopilot == mav.MAV_AUTOPILOT_INVALID
        and m.system_status == status
    )


def is_role_ack(m):
    return m.get_type() == "COMMAND_ACK" and m.command == ROLE_COMMAND


BEHIND = Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0))


@pytest.fixture
def ground():
    g = Ground()
    yield g
    g.close()


def test_while_loading_boot_heartbeats_probe_answers_and_roles_refused_for_now(ground):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    port = sock.getsockname()[1]
    net = FormationNetwork(
        sock, Codec(2, COMPANION_COMPID), 2, [parse_address(f"udpout:127.0.0.1:{ground.port}")], 0.01
    )
    loading = Loading(net)
    with loading:
        # Unasked, to the --network entry: 1 Hz of BOOT.
        ground.wait_for(is_heartbeat(mav.MAV_STATE_BOOT))
        ground.send(request_heartbeat(2), port)
        ground.wait_for(is_heartbeat(mav.MAV_STATE_BOOT))
        ground.send(role_to_command(BEHIND, 2), port)
        ack = ground.wait_for(is_role_ack)
        assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        # A role for another companion is not answered.
        ground.send(role_to_command(BEHIND, 3), port)
    assert loading.rejected == 1
    assert not loading._thread.is_alive()  # stopped before the main loop owns the socket
    # Having heard a ground station, it is kept for the main loop.
    assert ("127.0.0.1", ground.port) in net.gcs_addrs
    sock.close()


def _companion(port: int, gcs_port: int, *extra: str, env=None) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "--sysid",
            "2",
            "--listen",
            f"udpin:127.0.0.1:{port}",
            "--vehicle",
            "udpout:127.0.0.1:9",
            "--network",
            f"udpout:127.0.0.1:{gcs_port}",
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env or os.environ.copy(),
    )


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_ready_standby_without_a_role_then_active_with_one(ground):
    port = _free_port()
    proc = _companion(port, ground.port)
    try:
        # Loading, then ready: STANDBY, and a probe is answered with it.
        ground.wait_for(is_heartbeat(mav.MAV_STATE_STANDBY), 120)
        ground.send(request_heartbeat(2), port)
        ground.wait_for(is_heartbeat(mav.MAV_STATE_STANDBY))
        ground.send(role_to_command(BEHIND, 2), port)
        assert ground.wait_for(is_role_ack).result == mav.MAV_RESULT_ACCEPTED
        ground.send(request_heartbeat(2), port)
        ground.wait_for(is_heartbeat(mav.MAV_STATE_ACTIVE))
    finally:
        proc.terminate()
        _out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "Traceback" not in err


def test_a_busy_port_is_one_clear_message_and_exit_code_2():
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    try:
        out = subprocess.run(
            [sys.executable, "-m", "companion.cli", "--sysid", "3", "--listen", f"udpin:127.0.0.1:{port}"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        busy.close()
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr
    assert lines[0].startswith(f"heliform-companion: --listen udpin:127.0.0.1:{port}: cannot bind UDP")
    assert "in use" in lines[0]


def test_an_address_this_host_lacks_is_one_clear_message():
    # 192.0.2.0/24 is TEST-NET-1 (RFC 5737): never a local address.
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "--sysid", "3", "--listen", "udpin:192.0.2.7:14703"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("heliform-companion: --listen udpin:192.0.2.7:14703: cannot bind UDP 192.0.2.7:14703")


def test_bench_is_gone_with_a_pointer():
    out = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2 and "benchmarks/controller.py" in out.stderr and "Traceback" not in out.stderr


def test_prepare_with_a_read_only_home_and_package(tmp_path):
    """``prepare`` compiles into the per-user cache, prints where and how fast,
    and writes nothing beside the sources: the package is a copy mounted
    read-only (a write there fails, for root too), the home cannot be
    written."""
    import shutil

    from support.readonly import read_only

    # /proc refuses new folders to everyone, root included: a service user's
    # home. The cache must then go to a per-user folder in the temporary directory.
    site = tmp_path / "site"
    shutil.copytree(ROOT / "companion", site / "companion", ignore=shutil.ignore_patterns("__pycache__", "*.nb?"))
    shutil.copytree(ROOT / "configs", site / "configs")  # as a source checkout has them beside the package
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_CACHE_HOME", "NUMBA_CACHE_DIR", "PYTHONPATH")}
    env |= {"HOME": "/proc/heliform-no-home", "TMPDIR": str(tmp), "PYTHONPATH": str(site)}
    before = {p: p.stat().st_mtime_ns for p in site.rglob("*")}
    out = subprocess.run(
        read_only(site, [sys.executable, "-m", "companion.cli", "prepare", "--updates", "50"]),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    assert "kernel cache" in out.stdout and "kernels ready in" in out.stdout
    for scheme in ("track", "l-alpha", "l-l"):
        assert any(line.strip().startswith(scheme) and "median" in line for line in out.stdout.splitlines())
    after = {p: p.stat().st_mtime_ns for p in site.rglob("*")}
    assert after == before  # nothing written beside the sources (it could not have been)
    assert any(tmp.glob("heliform-*/heliform-*/**/*.nbi")), list(tmp.rglob("*"))[:10]
