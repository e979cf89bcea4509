"""A companion flies its helicopter over a serial line and over TCP, as on a
board wired to a flight controller's TELEM port or talking to an
autopilot's TCP server.

The serial line is a real pseudo-terminal pair; the TCP link a real
connection. A small bridge stands where the autopilot's firmware would be:
it frames the companion's byte stream and hands each frame to the SITL's
UDP port, and writes the SITL's datagrams back as bytes. In lockstep the
link changes only the latency, so the flight must be the UDP flight bit for
bit.
"""

from __future__ import annotations

import json
import os
import selectors
import socket
import threading

import numpy as np
import pytest
from support.flight import Flight, write_scenario

from companion.config.statelog import read_state_log
from companion.mav.codec import Codec, StreamDecoder

BEHIND = ["--scheme", "l-alpha", "--leader", "1", "--params", "4,180,0,0"]


class Bridge(threading.Thread):
    """Bytes (a pty's master side, or a TCP connection) <-> the SITL's UDP port."""

    def __init__(self, udp_port: int, fd: int | None = None, server: socket.socket | None = None) -> None:
        super().__init__(daemon=True)
        self.fd, self.server, self.conn = fd, server, None
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.target = ("127.0.0.1", udp_port)
        self.frames = StreamDecoder(Codec(250, 1))
        self.stop = threading.Event()
        self.counts = {"to_sitl": 0, "to_companion": 0}

    def _write(self, data: bytes) -> None:
        if self.fd is not None:
            os.write(self.fd, data)
        elif self.conn is not None:
            self.conn.sendall(data)

    def run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.udp, selectors.EVENT_READ, "udp")
        if self.fd is not None:
            sel.register(self.fd, selectors.EVENT_READ, "bytes")
        else:
            sel.register(self.server, selectors.EVENT_READ, "accept")
        while not self.stop.is_set():
            for key, _ in sel.select(0.1):
                if key.data == "accept":
                    self.conn, _ = self.server.accept()
                    sel.register(self.conn, selectors.EVENT_READ, "bytes")
                elif key.data == "udp":
                    data, _ = self.udp.recvfrom(65535)
                    self._write(data)
                    self.counts["to_companion"] += 1
                else:
                    try:
                        data = os.read(self.fd, 65536) if self.fd is not None else self.conn.recv(65536)
                    except OSError:
                        data = b""
                    if not data:
                        sel.unregister(key.fileobj)
                        continue
                    for m in self.frames.feed(data):
                        self.udp.sendto(bytes(m.get_msgbuf()), self.target)
                        self.counts["to_sitl"] += 1


class LossyRelay(threading.Thread):
    """UDP between a companion and its vehicle that loses chosen datagrams
    each way (by count: the same ones on any machine)."""

    def __init__(self, udp_port: int, drop_up: set[int], drop_down: set[int]) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.bind(("127.0.0.1", 0))
        self.target = ("127.0.0.1", udp_port)
        self.drop_up, self.drop_down = drop_up, drop_down
        self.counts = {"up": 0, "down": 0, "dropped": 0}
        self.companion = None
        self.stop = threading.Event()

    def run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ, "up")
        sel.register(self.up, selectors.EVENT_READ, "down")
        while not self.stop.is_set():
            for key, _ in sel.select(0.1):
                data, addr = key.fileobj.recvfrom(65535)
                way = key.data
                n = self.counts[way] = self.counts[way] + 1
                if n in (self.drop_up if way == "up" else self.drop_down):
                    self.counts["dropped"] += 1
                    continue
                if way == "up":
                    self.companion = addr
                    self.up.sendto(data, self.target)
                elif self.companion is not None:
                    self.sock.sendto(data, self.companion)


def fly(tmp_path, name: str, link: str) -> np.ndarray:
    out = tmp_path / name
    out.mkdir()
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -3.0, "east_m": 0.8, "down_m": -10.4, "yaw_deg": 20.0},
    ]
    f = Flight(write_scenario(out / "two.yaml", vehicles), out)
    bridge, master, slave = None, None, None
    try:
        f.start_sitl(state_log=out / "states.bin", duration=6.0)
        vehicle = None
        if link == "serial":
            # The slave side stays open here too: with no slave open, the
            # master reads EIO, and the companion opens it only later.
            master, slave = os.openpty()
            vehicle = f"{os.ttyname(slave)},921600"
            bridge = Bridge(f.base + 2, fd=master)
        elif link == "lossy":
            # Commands lost on the way up, states on the way down, mid-flight.
            bridge = LossyRelay(f.base + 2, drop_up={200, 201, 350}, drop_down={260, 400, 401})
            vehicle = f"udpout:127.0.0.1:{bridge.sock.getsockname()[1]}"
        elif link == "tcp":
            server = socket.socket()
            server.bind(("127.0.0.1", 0))
            server.listen(1)
            vehicle = f"tcp:127.0.0.1:{server.getsockname()[1]}"
            bridge = Bridge(f.base + 2, server=server)
        if bridge is not None:
            bridge.start()
        f.start_companion(1, [1, 2], "--role", "leader")
        f.start_companion(2, [1, 2], *BEHIND, vehicle=vehicle)
        assert f.wait("sitl", timeout=600) == 0, f.log("sitl")
        if isinstance(bridge, LossyRelay):
            assert bridge.counts["dropped"] == 6, bridge.counts
        elif bridge is not None:
            assert bridge.counts["to_sitl"] > 600 and bridge.counts["to_companion"] > 600, bridge.counts
    finally:
        if bridge is not None:
            bridge.stop.set()
            bridge.join(timeout=5)
        f.close()
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)
    _, rec = read_state_log(out / "states.bin")
    return rec


@pytest.mark.slow
def test_serial_and_tcp_links_fly_the_udp_flight_bit_for_bit(tmp_path):
    udp = fly(tmp_path, "udp", "udp")
    assert udp.shape[0] == 600
    for link in ("serial", "tcp"):
        other = fly(tmp_path, link, link)
        assert other.shape == udp.shape, link
        assert np.array_equal(other, udp), f"{link}: first difference at step {np.argmax(np.any(other != udp, 1))}"


def test_a_missing_serial_device_is_one_message(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "companion.cli", "--sysid", "2", "--vehicle", f"{tmp_path}/ttyNONE,921600"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"heliform-companion: --vehicle {tmp_path}/ttyNONE,921600: cannot open serial device "
        f"{tmp_path}/ttyNONE: No such file or directory"
    ], r.stderr


@pytest.mark.slow
def test_lost_datagrams_in_lockstep_are_asked_for_again(tmp_path):
    """A command or a state lost between a companion and its vehicle: the
    simulator repeats the state it still waits for, the companion answers
    with the same command, and the flight is the loss-free one bit for bit."""
    clean = fly(tmp_path, "clean", "udp")
    lossy = fly(tmp_path, "lossy", "lossy")
    assert np.array_equal(lossy, clean), f"first difference at step {np.argmax(np.any(lossy != clean, 1))}"
    sitl = json.loads((tmp_path / "lossy" / "sitl.json").read_text())
    assert sitl["vehicles"]["2"].get("lockstep_misses", 0) == 0
    assert sitl["vehicles"]["2"].get("lockstep_repeats", 0) >= 1
    companion = json.loads((tmp_path / "lossy" / "companion2.json").read_text())
    assert companion["counters"].get("commands_repeated", 0) >= 1
