"""A flight spread over "boards" (docs/across_hosts.md).

The simulator, each companion and the ground station run in network
namespaces of their own, wired to one virtual switch (a bridge in a
namespace of its own) by veth pairs, each with its own address on 10.77.0.0/24. Nothing
is shared but the wire: every process is configured only by addresses, the
way a user spreads the group over several machines, and the ground station
also reaches the flight through MAVProxy, a standard MAVLink router.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support.flight import ROOT, write_scenario

from companion.config.loader import load_heli_params
from companion.config.statelog import read_state_log
from companion.core.formation import L_ALPHA, formation_output

pytestmark = pytest.mark.slow

PY = sys.executable
SIM = "10.77.0.1"
BOARD = {1: "10.77.0.11", 2: "10.77.0.12", 3: "10.77.0.13"}  # one companion per board
GROUND = "10.77.0.100"
# The documented default ports: each namespace is a machine of its own.
VEHICLE_PORT = {s: 14560 + s for s in BOARD}
COMPANION_PORT = {s: 14700 + s for s in BOARD}
GROUND_PORT = 14550  # MAVProxy's master on the ground board
ROUTER_PORT = 14551  # MAVProxy's output for the ground station's own tools (loopback)
MAVPROXY = shutil.which("mavproxy.py", path=str(Path(PY).parent)) or shutil.which("mavproxy.py")

# l-alpha slots (l_m, alpha_deg, z_m, yaw_deg) behind-right and behind-left of
# the leader, and the ones the ground station sends them to during the flight.
SLOT = {2: (4.0, 150.0, 0.0, 0.0), 3: (4.0, -150.0, 0.0, 0.0)}
NEW_SLOT = {3: (5.0, -150.0, 0.0, 0.0), 2: (4.0, 135.0, 0.0, 0.0)}
SETTLE_S = 15.0  # simulated seconds flown after the new slot, before the test ends the flight
MAX_DURATION_S = 600.0  # the simulator's own limit, should the test die without stopping it


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


class Lan:
    """Namespaces on one bridge; ``close`` removes every one, whatever happened."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.switch = f"{prefix}sw"
        self.names: list[str] = []

    def open(self) -> None:
        self._add_ns(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")

    def _add_ns(self, name: str) -> None:
        _ip("netns", "add", name)
        self.names.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def board(self, role: str, addr: str) -> str:
        """A namespace with eth0 at ``addr``/24, cabled to the switch."""
        ns = f"{self.prefix}{role}"
        self._add_ns(ns)
        port = f"p-{role}"
        _ip("-n", self.switch, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
        _ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
        _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        return ns

    def close(self) -> None:
        for name in reversed(self.names):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


@pytest.fixture
def lan():
    prefix = f"hf{os.getpid()}"
    probe = f"{prefix}probe"
    try:
        r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=10)
    except FileNotFoundError:
        pytest.skip("the 'ip' command (iproute2) is not installed")
    if r.returncode != 0:
        pytest.skip(f"'ip netns add' is not permitted here (needs root / CAP_SYS_ADMIN): {r.stderr.strip()}")
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    net = Lan(prefix)
    try:
        net.open()
        yield net
    finally:
        net.close()


class Procs:
    """Processes started in namespaces (``ip netns exec`` execs the command,
    so each pid is the process itself, in a process group of its own)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs = []

    def start(self, name: str, ns: str, args: list[str], **kw) -> subprocess.Popen:
        log = (self.tmp / f"{name}.log").open("w")
        self.logs.append(log)
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", **kw.pop("env", {})}
        p = subprocess.Popen(
            ["ip", "netns", "exec", ns, *args],
            cwd=kw.pop("cwd", ROOT),
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        self.procs[name] = p
        return p

    def run(self, ns: str, args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["ip", "netns", "exec", ns, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
        )

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text()[-3000:] if path.exists() else ""

    def logs_text(self) -> str:
        return "\n".join(f"--- {n}\n{self.log(n)}" for n in self.procs)

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        end = time.monotonic() + 10
        for p in self.procs.values():
            try:
                p.wait(timeout=max(end - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
        for log in self.logs:
            log.close()


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.close()


def _scenario(tmp_path: Path) -> Path:
    """A hovering leader and two followers started off their slots."""

    def near(slot, dn, de, yaw_deg):
        l_m, alpha_deg = slot[0], math.radians(slot[1])
        return {"north_m": l_m * math.cos(alpha_deg) + dn, "east_m": l_m * math.sin(alpha_deg) + de, "yaw_deg": yaw_deg}

    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "down_m": -10.3, **near(SLOT[2], -0.6, 0.5, 15.0)},
        {"sysid": 3, "down_m": -9.8, **near(SLOT[3], 0.5, -0.6, -10.0)},
    ]
    return write_scenario(tmp_path / "three.yaml", vehicles, duration=MAX_DURATION_S)


def _role_args(sysid: int) -> list[str]:
    if sysid == 1:
        return ["--role", "leader"]
    return ["--scheme", "l-alpha", "--leader", "1", "--params", ",".join(f"{v:g}" for v in SLOT[sysid])]


def _status(procs: Procs, ns: str, *where: str) -> dict:
    st = procs.run(ns, [PY, "-m", "groundstation.cli", "status", "--json", *where])
    assert st.returncode in (0, 1), st.stdout + st.stderr
    return {int(k): v for k, v in json.loads(st.stdout).items()}


def _sim_time(states: Path) -> float:
    """The simulated time the state log has reached (flushed every simulated second)."""
    try:
        _header, rec = read_state_log(states)
    except (OSError, ValueError):  # not there yet, or its header half written
        return 0.0
    return float(rec[-1, 0]) if len(rec) else 0.0


def _slot_error(rec: np.ndarray, k: int, follower: int, slot) -> np.ndarray:
    """Formation-output error of ``follower`` about leader 1 at record ``k``
    (the simulator's truth; m, rad, m, rad)."""
    x1 = rec[k, 1:13]
    xf = rec[k, 1 + 16 * (follower - 1) : 13 + 16 * (follower - 1)]
    y, _ = formation_output(L_ALPHA, xf, x1[None], load_heli_params(), True)
    e = y - np.array([slot[0], math.radians(slot[1]), slot[2], math.radians(slot[3])])
    e[1] = math.remainder(e[1], 2 * math.pi)
    e[3] = math.remainder(e[3], 2 * math.pi)
    return e


def test_flight_across_namespaces(lan, procs, tmp_path):
    """Simulator, three companions and the ground station on five "boards":
    the formation forms in lockstep; ``heliform-gcs status`` on the ground
    board sees every helicopter (by a hand-written flight.json of the boards'
    addresses, and through MAVProxy); ``assign`` by address and through
    MAVProxy is acknowledged; the new slot is flown (the simulator's truth)."""
    if MAVPROXY is None:
        pytest.fail("mavproxy.py not found: MAVProxy comes with the test extra (pip install -e '.[test]')")
    started = time.monotonic()
    scenario = _scenario(tmp_path)
    states = tmp_path / "states.bin"
    sim_ns = lan.board("sim", SIM)
    board_ns = {s: lan.board(f"c{s}", a) for s, a in BOARD.items()}
    ground_ns = lan.board("gcs", GROUND)

    # The ground board: MAVProxy takes the group's telemetry on GROUND:14550
    # and serves the ground station's tools on its loopback.
    mp_home = tmp_path / "mavproxy"
    mp_home.mkdir()
    procs.start(
        "mavproxy",
        ground_ns,
        [
            MAVPROXY,
            f"--master=udpin:{GROUND}:{GROUND_PORT}",
            f"--out=udpin:127.0.0.1:{ROUTER_PORT}",
            "--daemon",
            "--non-interactive",
            f"--state-basedir={mp_home}",
            f"--logfile={mp_home / 'mav.tlog'}",
        ],
        cwd=mp_home,
        env={"HOME": str(mp_home)},
    )
    # The simulator's board: every vehicle on SIM, telemetry also to the ground.
    procs.start(
        "sitl",
        sim_ns,
        [
            PY,
            "-m",
            "sim_backend.cli",
            str(scenario),
            "--bind",
            SIM,
            "--out",
            f"udpout:{GROUND}:{GROUND_PORT}",
            "--clock",
            "lockstep",
            "--start-gate",
            "--lockstep-timeout",
            "1.0",
            "--duration",
            str(MAX_DURATION_S),
            "--state-log",
            str(states),
            "--summary",
            str(tmp_path / "sitl.json"),
        ],
    )
    # One companion per board: its vehicle on the simulator's board, the other
    # companions and the ground station by address.
    for s, ns in board_ns.items():
        network = [f"udpout:{a}:{COMPANION_PORT[o]}" for o, a in BOARD.items() if o != s]
        network.append(f"udpout:{GROUND}:{GROUND_PORT}")
        procs.start(
            f"companion{s}",
            ns,
            [
                PY,
                "-m",
                "companion.cli",
                "--sysid",
                str(s),
                "--config",
                str(scenario),
                "--vehicle",
                f"udpout:{SIM}:{VEHICLE_PORT[s]}",
                "--listen",
                f"udpin:{BOARD[s]}:{COMPANION_PORT[s]}",
                *[arg for a in network for arg in ("--network", a)],
                "--lockstep",
                "--arm",  # as heliform-gcs fly has them in SITL: arm, and take control
                "--take-control",
                "--summary",
                str(tmp_path / f"companion{s}.json"),
                *_role_args(s),
            ],
        )

    # What a user writes for the live commands: the boards' addresses.
    boards = tmp_path / "boards"
    boards.mkdir()
    (boards / "flight.json").write_text(
        json.dumps(
            {
                "companions": {str(s): f"{a}:{COMPANION_PORT[s]}" for s, a in BOARD.items()},
                "vehicles": {str(s): f"{SIM}:{VEHICLE_PORT[s]}" for s in BOARD},
            }
        )
    )
    # 1. From the ground board, the formation forms: every helicopter
    # answers, flies OFFBOARD, and both followers reach their slots. (The
    # deadline allows for a first run compiling the numba kernels.)
    deadline = time.monotonic() + 240
    rows: dict = {}
    while time.monotonic() < deadline:
        rows = _status(procs, ground_ns, "--flight", str(boards))
        c = {s: r.get("companion", {}) for s, r in rows.items()}
        if (
            all(c.get(s, {}).get("cstate") == 1 for s in BOARD)
            and min(r.get("t_s", 0.0) for r in rows.values()) >= 8.0
            and all(abs(c[s].get("ferr_m", math.inf)) < 0.15 for s in SLOT)
        ):
            break
        dead = [n for n, p in procs.procs.items() if p.poll() is not None]
        assert not dead, f"{dead} exited early\n{procs.logs_text()}"
    else:
        pytest.fail(f"the formation never formed; last status {rows}\n{procs.logs_text()}")
    assert set(rows) == set(BOARD)
    for s, r in rows.items():
        assert r["mode"] == "OFFBOARD" and r["armed"], (s, r)
        assert r["vehicle_age_s"] < 1.0 and r["companion_age_s"] < 1.0, (s, r)

    # 2. A new slot for helicopter 3 from the ground board, by address.
    a = procs.run(
        ground_ns,
        [
            PY,
            "-m",
            "groundstation.cli",
            "assign",
            "3",
            "--scheme",
            "l-alpha",
            "--leader",
            "1",
            "--params",
            ",".join(f"{v:g}" for v in NEW_SLOT[3]),
            "--transition",
            "2",
            *[arg for s, ad in BOARD.items() for arg in ("--companion", f"{s}={ad}:{COMPANION_PORT[s]}")],
        ],
    )
    assert a.returncode == 0 and a.stdout.strip() == "helicopter 3: accepted", a.stdout + a.stderr

    # 3. The same flight through MAVProxy on the ground board: the router
    # forwards the group's telemetry and status, and the ground station's
    # heartbeat and commands back to every companion and vehicle.
    via_router = [arg for s in BOARD for arg in ("--companion", f"{s}=127.0.0.1:{ROUTER_PORT}")]
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        rows = _status(procs, ground_ns, *via_router)
        c = {s: r.get("companion", {}) for s, r in rows.items()}
        if (
            all(c.get(s, {}).get("cstate") == 1 for s in BOARD)
            and all("mode" in rows[s] for s in BOARD)
            and abs(c[3].get("d1", 0.0) - NEW_SLOT[3][0]) < 1e-4  # the 2 s transition is over
        ):
            break
    else:
        pytest.fail(f"MAVProxy passed no status on; last status {rows}\n{procs.log('mavproxy')}")
    assert set(rows) == set(BOARD)
    assert all(rows[s]["mode"] == "OFFBOARD" for s in BOARD)
    a = procs.run(
        ground_ns,
        [
            PY,
            "-m",
            "groundstation.cli",
            "assign",
            "2",
            "--scheme",
            "l-alpha",
            "--leader",
            "1",
            "--params",
            ",".join(f"{v:g}" for v in NEW_SLOT[2]),
            "--transition",
            "2",
            *via_router,
        ],
    )
    assert a.returncode == 0 and a.stdout.strip() == "helicopter 2: accepted", a.stdout + a.stderr
    t_assigned = _sim_time(states)

    # 4. The flight goes on; SETTLE_S after the last new slot the test stops it.
    deadline = time.monotonic() + 120
    while _sim_time(states) < t_assigned + SETTLE_S:
        dead = [n for n, p in procs.procs.items() if p.poll() is not None]
        assert not dead, f"{dead} exited early\n{procs.logs_text()}"
        assert time.monotonic() < deadline, f"the flight stalled at {_sim_time(states)} s\n{procs.logs_text()}"
        time.sleep(0.5)
    procs.procs["sitl"].terminate()
    assert procs.procs["sitl"].wait(timeout=30) == 0, procs.log("sitl")

    # The simulator's truth at the end: both followers in their new slots.
    _header, rec = read_state_log(states)
    assert rec[-1, 0] >= t_assigned + SETTLE_S
    # The tolerances of tests/test_companion.py's convergence test: 5 cm in
    # distance and height, 5 cm of arc at the slot, 1 degree of heading; the
    # turbulence-free plant settles far inside them (mm) once formed.
    for s, slot in NEW_SLOT.items():
        e = _slot_error(rec, -1, s, slot)
        assert abs(e[0]) < 0.05 and abs(slot[0] * e[1]) < 0.05 and abs(e[2]) < 0.05, (s, slot, e)
        assert abs(e[3]) < math.radians(1.0), (s, slot, e)
    sitl = json.loads((tmp_path / "sitl.json").read_text())
    assert sum(v.get("lockstep_misses", 0) for v in sitl["vehicles"].values()) == 0
    print(f"across hosts: {time.monotonic() - started:.1f} s wall")
