"""The companion on an emulated 64-bit ARM board (``scripts/arm64-board``).

Opt-in (``python -m pytest -m board tests/deploy``): the first run fetches
Debian's arm64 python and the aarch64 wheels (about 450 MB, a few minutes)
into ``HELIFORM_ARM64_BOARD`` (default /var/tmp/heliform-arm64) and compiles
the kernels under emulation (minutes); later runs re-use both.

What it shows: the board is aarch64 and numba generates AArch64 code there;
the kernels compile under emulation and compute what they compute natively;
and helicopter 2 of ``configs/two_helicopters.yaml``, flown by a companion on
the board against the native SITL in lockstep with helicopter 1's companion
native, reaches its slot, over UDP and over a serial pseudo-terminal.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import selectors
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest
from support.flight import Flight

from companion.config.loader import load_heli_params
from companion.config.statelog import read_state_log
from companion.core.formation import L_ALPHA, formation_output

pytestmark = pytest.mark.board

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "arm64-board"
BOARD = Path(os.environ.get("HELIFORM_ARM64_BOARD", "/var/tmp/heliform-arm64"))
SCENARIO = ROOT / "configs" / "two_helicopters.yaml"
SLOT = (4.0, 180.0, 0.0, 0.0)  # helicopter 2's l-alpha slot in two_helicopters.yaml
FLIGHT_S = 20.0
# A guard against a hung process only, never a pass criterion: emulation
# on a loaded 2-core machine is slow, and nothing here is timed.
STALL_GUARD_S = 3600.0
# 921600 baud, 8N1: ten bits on the wire per byte.
SERIAL_BYTES_PER_S = 921600 / 10

# One controller's first updates from a fixed state; the same on x86 and
# on the board up to rounding (see test_the_kernels_compute_the_same_on_the_board).
CONTROLS = """
import json, math
import numpy as np
from companion.config.scenario import load_scenario
from companion.core.design import make_controller
from companion.core.formation import L_ALPHA
from companion.core.state import NX
sc = load_scenario()
ctrl = make_controller(sc.params, sc.controller, L_ALPHA, np.array([4.0, math.pi, 0.0, 0.0]), 4.0)
x = np.zeros(NX); x[0], x[1], x[2], x[8] = -3.2, 0.7, -10.3, math.radians(20)
lead = np.zeros(NX); lead[2] = -10.0
nodes = np.repeat(lead[None, None, :], ctrl.ocp.n_steps + 1, axis=1)
out = []
for k in range(50):
    u, _ = ctrl.update(0.01 * k, x, nodes, 0.01, leader_rates=np.zeros_like(nodes))
    out.append([float(v) for v in u])
print(json.dumps(out))
"""


def _tail(text: str, lines: int = 30) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


def board_argv(*args: str) -> list[str]:
    return [sys.executable, str(SCRIPT), "run", str(BOARD), "--", *args]


def run_on_board(*args: str) -> subprocess.CompletedProcess:
    r = subprocess.run(board_argv(*args), capture_output=True, text=True, timeout=STALL_GUARD_S)
    assert r.returncode == 0, f"on the board: {' '.join(args)}\n{_tail(r.stdout)}\n{_tail(r.stderr)}"
    return r


@pytest.fixture(scope="module")
def board(request) -> dict:
    """The board, built or brought up to date (heliform re-installed when the
    checkout changed); its report of itself. Only when asked for by the
    marker (``-m board``): a run without a mark expression skips these tests
    even where the configuration does not deselect them."""
    if not re.search(r"(?<!not )\bboard\b", request.config.getoption("markexpr") or ""):
        pytest.skip("opt-in: python -m pytest -m board tests/deploy/test_arm64_board.py")
    r = subprocess.run(
        [sys.executable, str(SCRIPT), "setup", str(BOARD)], capture_output=True, text=True, timeout=STALL_GUARD_S
    )
    assert r.returncode == 0, f"arm64-board setup {BOARD} failed:\n{_tail(r.stderr)}"
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def prepared(board) -> dict:
    """The kernels compiled (or loaded) into the board's cache, as the
    service's ExecStartPre does: ``heliform-companion prepare`` where the
    checkout has it, else the warm-up it runs."""
    usage = subprocess.run(board_argv("-m", "companion.cli", "prepare", "--help"), capture_output=True, text=True)
    has_prepare = "heliform-companion prepare" in usage.stdout
    if has_prepare:
        args = ("-m", "companion.cli", "prepare")
    else:
        args = (
            "-c",
            "from companion.core.warmup import warm_up; from companion.config.scenario import load_scenario; "
            "sc = load_scenario(); print(f'kernels ready in {warm_up(sc.params, sc.controller, 0.01):.1f} s')",
        )
    t0 = time.monotonic()
    r = run_on_board(*args)
    wall = time.monotonic() - t0
    print(f"\narm64 board: {' '.join(args[:3])}: {wall:.0f} s wall\n{r.stdout.strip()}")
    return {"wall_s": wall, "stdout": r.stdout, "prepare": has_prepare}


def test_the_board_is_aarch64_and_numba_generates_aarch64_code(board):
    assert board["machine"] == "aarch64"
    assert board["backend"].startswith("numba "), board
    r = run_on_board(
        "-c",
        "import platform, numba, llvmlite.binding as ll\n"
        "f = numba.njit(lambda a, b: a * b + 1.0)\n"
        "print(platform.machine(), ll.get_process_triple(), f(2.0, 3.0))",
    )
    machine, triple, value = r.stdout.split()
    assert machine == "aarch64"
    assert triple.startswith("aarch64"), triple
    assert float(value) == 7.0


def test_the_kernels_compile_and_the_cache_is_the_boards(board, prepared):
    """After the prepare step the board's numba cache holds this version of
    the kernels, in the board's folder, not the host's."""
    r = run_on_board("-c", "from companion.core import jit; print(jit.cache_is_warm(), jit.cache_dir())")
    warm, where = r.stdout.split()
    assert warm == "True"
    assert Path(where).is_relative_to(BOARD), where
    assert any(Path(where).rglob("*.nbi"))


def test_the_kernels_compute_the_same_on_the_board(board, prepared):
    """Fifty C/GMRES updates of helicopter 2's controller from its start
    state, natively and under emulation; the reference is the native run.
    Tolerance 1e-6 of each input's scale: C/GMRES's forward differences
    (h = 1e-8) turn last-bit rounding differences into about eps/h = 1e-8,
    and numba against the plain-Python fallback on the same x86 machine
    differ by 4.5e-8 (the board by the same); a helicopter mass off by
    1e-5 of itself already moves three of the four inputs by 1e-5."""
    board_u = np.array(json.loads(run_on_board("-c", CONTROLS).stdout.strip().splitlines()[-1]))
    r = subprocess.run([sys.executable, "-c", CONTROLS], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    native_u = np.array(json.loads(r.stdout.strip().splitlines()[-1]))
    assert board_u.shape == native_u.shape == (50, 4)
    assert np.all(np.isfinite(board_u))
    scale = np.maximum(np.abs(native_u).max(axis=0), 1e-3)
    diff = np.abs(board_u - native_u).max(axis=0) / scale
    print(f"\nboard vs native inputs, max relative difference per input: {diff}")
    assert np.all(diff < 1e-6), diff
    # And the inputs do change over the 50 updates (the comparison is not of constants).
    assert np.all(np.ptp(native_u, axis=0) > 1e-3 * scale)


def mavlink_frames(buf: bytearray) -> list[bytes]:
    """Whole MAVLink 1/2 frames off the front of ``buf`` (by their length
    fields; a pseudo-terminal loses no bytes, so no resynchronization)."""
    out = []
    while True:
        starts = [i for i in (buf.find(0xFD), buf.find(0xFE)) if i >= 0]
        if not starts:
            buf.clear()
            return out
        del buf[: min(starts)]
        if len(buf) < 3:
            return out
        n = buf[1] + (12 + (13 if buf[2] & 1 else 0) if buf[0] == 0xFD else 8)
        if len(buf) < n:
            return out
        out.append(bytes(buf[:n]))
        del buf[:n]


class SerialBridge:
    """A pseudo-terminal pair standing in for a flight controller's TELEM
    port: the companion opens the slave as its serial device; the master's
    bytes are framed and sent to the SITL vehicle's UDP port as datagrams,
    and the vehicle's datagrams are written to the master. Bytes are
    counted each way (the budget of a 921600-baud wire)."""

    def __init__(self, vehicle: tuple[str, int]) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo before the companion's pyserial sets its own raw mode
        self.device = os.ttyname(self.slave)
        os.set_blocking(self.master, False)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.connect(vehicle)
        self.sock.setblocking(False)
        self.to_vehicle = 0
        self.to_companion = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> SerialBridge:
        self._thread.start()
        return self

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.master, selectors.EVENT_READ, "pty")
        sel.register(self.sock, selectors.EVENT_READ, "udp")
        buf = bytearray()
        while not self._stop.is_set():
            for key, _ in sel.select(0.2):
                if key.data == "pty":
                    with contextlib.suppress(BlockingIOError, OSError):
                        data = os.read(self.master, 65536)
                        self.to_vehicle += len(data)
                        buf += data
                        for frame in mavlink_frames(buf):
                            with contextlib.suppress(OSError):  # the SITL not up yet
                                self.sock.send(frame)
                else:
                    while True:
                        try:
                            data = self.sock.recv(65535)
                        except (BlockingIOError, ConnectionRefusedError, OSError):
                            break
                        self.to_companion += len(data)
                        view = memoryview(data)
                        while view:  # a full pty buffer: wait, never drop part of a frame
                            try:
                                view = view[os.write(self.master, view) :]
                            except BlockingIOError:
                                time.sleep(0.001)
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()
        os.close(self.master)
        os.close(self.slave)


# On the board: the vehicle link's serial form through pyserial and the
# stream decoder, against a pseudo-terminal at 921600 baud.
SERIAL_ECHO = """
import json, selectors, sys
from pymavlink.dialects.v20 import common as mav
from companion.mav.codec import Codec, StreamDecoder
from companion.mav.link import open_link, parse_address
link = open_link(parse_address(sys.argv[1] + ",921600"))
codec = Codec(2, 191)
decoder = StreamDecoder(codec)
link.send(codec.encode(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)))
sel = selectors.DefaultSelector()
sel.register(link.fileno(), selectors.EVENT_READ)
seen = []
while len(seen) < int(sys.argv[2]):
    sel.select(1.0)
    for data, _ in link.receive():
        seen += [m.time_boot_ms for m in decoder.feed(data) if m.get_type() == "ATTITUDE"]
link.send(codec.encode(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)))
print(json.dumps({"link": type(link).__name__, "times": seen, "counters": dict(codec.counters)}))
"""


def test_the_serial_link_works_on_the_board(board):
    """The board's companion opens a pseudo-terminal as ``DEVICE,921600``
    (pyserial on aarch64), sends a HEARTBEAT, and frames 200 ATTITUDE
    messages that arrive in pieces of odd sizes, with noise between some
    of them, exactly once each and in order."""
    from pymavlink.dialects.v20 import common as mav

    from companion.mav.codec import Codec

    master, slave = os.openpty()
    tty.setraw(slave)
    n = 200
    proc = subprocess.Popen(
        board_argv("-c", SERIAL_ECHO, os.ttyname(slave), str(n)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        heard = bytearray()
        sel = selectors.DefaultSelector()
        sel.register(master, selectors.EVENT_READ)
        t0 = time.monotonic()
        while not mavlink_frames(heard):
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() - t0 < STALL_GUARD_S
            if sel.select(1.0):
                heard += os.read(master, 4096)
        codec = Codec(1, 1)
        # A stray start marker, whose "frame" fails: the decoder can tell only
        # once the length it claims (up to 280 bytes) has arrived, so the last
        # 20 frames come clean, as a live link would go on sending.
        noise = b"\x00\xfd"
        stream = b"".join(
            codec.encode(mav.MAVLink_attitude_message(k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
            + (noise if k % 7 == 3 and k < n - 20 else b"")
            for k in range(n)
        )
        pieces = [stream[i : i + 37] for i in range(0, len(stream), 37)]  # 37: never a frame boundary
        for piece in pieces:
            os.write(master, piece)
        out, err = proc.communicate(timeout=STALL_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
        os.close(slave)
    assert proc.returncode == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["link"] == "SerialLink"
    assert report["times"] == list(range(n)), report
    assert report["counters"].get("stream_skipped_bytes", 0) > 0, report  # the noise was seen and skipped


def slot_error(rec: np.ndarray, k: int) -> np.ndarray:
    """Helicopter 2's formation-output error about helicopter 1 at record k
    (the simulator's truth; m, rad, m, rad)."""
    x1, x2 = rec[k, 1:13], rec[k, 17:29]
    y, _ = formation_output(L_ALPHA, x2, x1[None], load_heli_params(), True)
    e = y - np.array([SLOT[0], math.radians(SLOT[1]), SLOT[2], math.radians(SLOT[3])])
    e[1] = math.remainder(e[1], 2 * math.pi)
    e[3] = math.remainder(e[3], 2 * math.pi)
    return e


@pytest.mark.parametrize("link", ["udp", "serial"])
def test_helicopter_2_flies_from_the_board(board, prepared, tmp_path, link):
    """The native SITL in lockstep; helicopter 1's companion native, helicopter
    2's on the board, over UDP or over a serial pseudo-terminal bridged to
    the vehicle's UDP port. After 20 s of simulated flight helicopter 2 is
    in its slot, to the tolerances of the across-hosts flight (5 cm in
    distance, arc and height, 1 degree of heading; the turbulence-free plant
    settles far inside them), and the SITL counted no lockstep miss."""
    states = tmp_path / "states.bin"
    flight = Flight(SCENARIO, tmp_path)
    bridge = None
    try:
        # The start gate holds simulated time at 0 until both vehicles are in
        # OFFBOARD, however long the emulated companion takes to start; a
        # lockstep step then waits up to 60 s of wall time for its commands.
        flight.start_sitl("--lockstep-timeout", "60", state_log=states, duration=FLIGHT_S)
        flight.start_companion(1, [1, 2], "--role", "leader", "--lockstep")
        vehicle = f"udpout:127.0.0.1:{flight.vehicle_base + 2}"
        if link == "serial":
            bridge = SerialBridge(("127.0.0.1", flight.vehicle_base + 2)).start()
            vehicle = f"{bridge.device},921600"
        args = [
            *("-m", "companion.cli", "--sysid", "2", "--config", str(SCENARIO)),
            *("--vehicle", vehicle, "--listen", f"udpin:127.0.0.1:{flight.net_port(2)}"),
            *("--network", f"udpout:127.0.0.1:{flight.net_port(1)}"),
            *("--network", f"udpout:127.0.0.1:{flight.gcs.getsockname()[1]}"),
            *("--scheme", "l-alpha", "--leader", "1", "--params", ",".join(f"{v:g}" for v in SLOT)),
            *("--lockstep", "--arm", "--take-control", "--summary", str(tmp_path / "companion2.json")),
        ]
        t0 = time.monotonic()
        flight.procs["c2"] = flight._popen("companion2", board_argv(*args))
        while flight.procs["sitl"].poll() is None:
            early = flight.procs["c2"].poll()
            if early is not None:
                log = flight.log("companion2")
                if link == "serial" and "a serial device has no network address" in log:
                    pytest.skip("this checkout's companion process has a UDP-only vehicle link")
                pytest.fail(f"the board's companion exited ({early}):\n{_tail(log)}")
            assert flight.procs["c1"].poll() is None, _tail(flight.log("companion1"))
            assert time.monotonic() - t0 < STALL_GUARD_S, f"stalled\n{_tail(flight.log('sitl'))}"
            time.sleep(1.0)
        wall = time.monotonic() - t0
        assert flight.procs["sitl"].returncode == 0, _tail(flight.log("sitl"))
    finally:
        flight.close()
        if bridge is not None:
            bridge.close()

    _header, rec = read_state_log(states)
    t_end = float(rec[-1, 0])
    assert t_end >= FLIGHT_S - 0.011, t_end
    e = slot_error(rec, -1)
    e0 = slot_error(rec, 0)
    print(
        f"\n{link}: helicopter 2 (on the board) after {t_end:.2f} s simulated, {wall:.0f} s wall: "
        f"distance {e[0] * 1e3:+.2f} mm, arc {SLOT[0] * e[1] * 1e3:+.2f} mm, height {e[2] * 1e3:+.2f} mm, "
        f"heading {math.degrees(e[3]):+.4f} deg (at the start: {e0[0]:+.2f} m, {math.degrees(e0[1]):+.1f} deg)"
    )
    assert abs(e[0]) < 0.05 and abs(SLOT[0] * e[1]) < 0.05 and abs(e[2]) < 0.05, e
    assert abs(e[3]) < math.radians(1.0), e
    # It had to fly there: it started a metre and 20 degrees off.
    assert abs(e0[0]) + SLOT[0] * abs(e0[1]) > 0.5, e0
    sitl = json.loads((tmp_path / "sitl.json").read_text())
    # Counters appear once counted: no key, no miss. Every step had the
    # board's command for helicopter 2.
    assert sum(v.get("lockstep_misses", 0) for v in sitl["vehicles"].values()) == 0, sitl
    assert sitl["vehicles"]["2"]["actuator_commands"] >= sitl["steps"] >= round(FLIGHT_S * 100), sitl
    if bridge is not None:
        up, down = bridge.to_vehicle / t_end, bridge.to_companion / t_end
        print(f"serial: {up:.0f} B/s to the vehicle, {down:.0f} B/s to the companion (wire: {SERIAL_BYTES_PER_S:.0f})")
        assert 0 < up < SERIAL_BYTES_PER_S and 0 < down < SERIAL_BYTES_PER_S, (up, down)
