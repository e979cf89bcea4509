"""Process faults and logs: kill a companion, the
ground station or the simulator mid-flight; interrupt ``fly`` at any moment.
Real processes, real signals; what happened is read from the flight's own
logs (the tlog's receive times, the state log, the summaries)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink import mavutil
from support.flight import free_block

from companion.config.statelog import read_state_log
from companion.mav.autopilots import PX4
from companion.mav.codec import Codec
from groundstation.analysis import read_tlog

ROOT = Path(__file__).resolve().parents[2]


def chain_scenario(tmp: Path, duration: float = 30.0) -> Path:
    """Three helicopters in a line: 2 follows 1, 3 follows 2, 4 m apart."""
    doc = yaml.safe_load((ROOT / "configs" / "two_helicopters.yaml").read_text())
    doc["helicopter"] = str(ROOT / "configs" / "ikarus_eco.yaml")
    doc["duration_s"] = duration
    doc["vehicles"] = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -4.0, "east_m": 0.3, "down_m": -10.0},
        {"sysid": 3, "north_m": -8.0, "east_m": -0.3, "down_m": -10.0},
    ]
    line = {"scheme": "l-alpha", "l_m": 4.0, "alpha_deg": 180, "z_m": 0.0, "yaw_deg": 0}
    doc["formation"]["helicopters"] = {1: {"role": "leader"}, 2: {**line, "leader": 1}, 3: {**line, "leader": 2}}
    path = tmp / "chain.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def start_fly(out: Path, scenario: Path, *extra: str) -> subprocess.Popen:
    log = open(out.parent / f"{out.name}.gcs.log", "w")  # noqa: SIM115 - lives as long as the process
    return subprocess.Popen(
        [
            sys.executable,
            *("-m", "groundstation.cli", "fly", str(scenario), "--out", str(out), "--no-progress"),
            *("--base-port", str(free_block())),  # never the default ports another flight may hold
            *extra,
        ],
        cwd=out.parent,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def gcs_log(out: Path) -> str:
    return (out.parent / f"{out.name}.gcs.log").read_text()


def sim_time(out: Path) -> float:
    """The simulated time of the last step in the state log (-1 before any)."""
    try:
        _, rec = read_state_log(out / "states.bin")
    except (OSError, ValueError):
        return -1.0
    return float(rec[-1, 0]) if len(rec) else -1.0


def wait_sim(out: Path, t: float, proc: subprocess.Popen, timeout: float = 180) -> None:
    end = time.monotonic() + timeout
    while sim_time(out) < t:
        assert proc.poll() is None or proc.returncode == 0, gcs_log(out)
        assert time.monotonic() < end, f"the flight did not reach t = {t} s"
        time.sleep(0.05)


def processes_of(out: Path) -> dict[int, list[str]]:
    """Every live process whose command line names the run folder."""
    found = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            state = (d / "stat").read_text().split(") ")[-1][0]
        except OSError:
            continue
        if state != "Z" and any(str(out).encode() in a for a in argv):
            found[int(d.name)] = [a.decode() for a in argv if a]
    return found


def pid_of(out: Path, name: str) -> int:
    """The pid of a flight's process (``sitl``, ``companionN``), as its
    ``flight.json`` gives it: its children may be forked from the ground
    station, whose command line they then show."""
    pids = json.loads((out / "flight.json").read_text())["pids"]
    if name not in pids:
        raise LookupError(f"no {name} in {out}/flight.json")
    return pids[name]


def texts(out: Path) -> list[tuple[float, int, str]]:
    """(receive wall time, source system, text) of every STATUSTEXT in the tlog."""
    return [(w, m.get_srcSystem(), m.text) for w, m in read_tlog(out / "flight.tlog") if m.get_type() == "STATUSTEXT"]


def first_after(rows, t0: float, sysid: int, words: str) -> float:
    return min((w for w, s, text in rows if s == sysid and words in text and w >= t0), default=float("inf"))


def tlog_parses_to_the_end(path: Path) -> int:
    """Walk the tlog record by record (8-byte time, one MAVLink frame); every
    record must be whole, and pymavlink must read them all."""
    data = path.read_bytes()
    pos, n = 0, 0
    while pos < len(data):
        assert pos + 9 <= len(data), f"torn record at byte {pos}"
        magic = data[pos + 8]
        assert magic in (0xFD, 0xFE), f"no frame at byte {pos + 8}"
        plen = data[pos + 9]
        size = plen + 12 + (13 if magic == 0xFD and data[pos + 10] & 1 else 0) if magic == 0xFD else plen + 8
        assert pos + 8 + size <= len(data), f"torn frame at byte {pos}"
        pos += 8 + size
        n += 1
    log = mavutil.mavlink_connection(str(path))
    m = 0
    while log.recv_match() is not None:
        m += 1
    assert m == n, (m, n)
    return n


@pytest.mark.slow
def test_a_killed_companion_falls_back_and_rejoins_when_restarted(tmp_path):
    """Real time (a dead process has no lockstep to wait for). Bounds: the
    vehicle's failsafe fires COM_OF_LOSS_T (1 s, PX4's default) after its last command; the follower
    holds once its leader's data is 0.5 s old (leader_timeout); 0.2 s of
    margin for a loaded 2-core machine."""
    out = tmp_path / "run"
    fly = start_fly(out, chain_scenario(tmp_path), "--realtime")
    try:
        wait_sim(out, 8.0, fly)
        pid = pid_of(out, "companion2")
        # The command that starts it again, as a user would run it by hand.
        argv = json.loads((out / "flight.json").read_text())["command_lines"]["companion2"]
        t_kill = time.time()
        os.kill(pid, signal.SIGKILL)
        wait_sim(out, 14.0, fly)
        restart_log = open(tmp_path / "companion2-restart.log", "w")  # noqa: SIM115
        t_restart = time.time()
        again = subprocess.Popen(argv, cwd=tmp_path, stdout=restart_log, stderr=subprocess.STDOUT)
        assert fly.wait(timeout=240) == 0, gcs_log(out)
        assert again.wait(timeout=30) == 0
    finally:
        for p in processes_of(out):
            os.kill(p, signal.SIGKILL)
    rows = texts(out)
    # Its vehicle: PX4's offboard-loss failsafe (Position mode) within 1.2 s of the kill.
    assert first_after(rows, t_kill, 2, "failsafe") - t_kill < 1.2
    # Its follower holds (and its vehicle with it) ...
    assert first_after(rows, t_kill, 3, "hold: leader lost") - t_kill < 0.7
    # ... the ground station said so ...
    log = gcs_log(out)
    assert "companion2 exited (signal 9)" in log and "companion 2 silent" in log
    assert "companion 2 has no role (restarted?)" in log and "companion 2 is back" in log
    # ... and after the restart the companion takes its vehicle back and its follower rejoins.
    assert first_after(rows, t_restart, 3, "rejoining") < float("inf")
    assert first_after(rows, t_restart, 2, "offboard") < float("inf") or any(
        m.get_type() == "HEARTBEAT"
        and m.get_srcSystem() == 2
        and PX4.mode_name(m.custom_mode) == "OFFBOARD"
        and w > t_restart + 1
        for w, m in read_tlog(out / "flight.tlog")
    )
    summary = json.loads((out / "summary.json").read_text())
    whats = [e["what"] for e in summary["events"]]
    assert any("companion2 exited" in w for w in whats)
    # Back in formation by the end: 16 s after the restart, 4 m behind each.
    for s in ("2", "3"):
        assert summary["helicopters"][s]["formation_error"]["last_m"] < 0.3, summary["helicopters"][s]
    assert summary["min_distance"]["distance_m"] > 2.0


def truth_errors(rec: np.ndarray, scenario_path: Path) -> dict[int, np.ndarray]:
    """Truth: every follower's formation error [m] at every logged step --
    its formation outputs (Eq. (9)-(11), ``formation_output``) from the
    simulator's states of it and its leaders, against its role's desired
    values, as one distance (``formation_error_m``)."""
    from companion.config.scenario import load_scenario
    from companion.core.formation import TRACK, error_into, formation_output
    from companion.node.status import formation_error_m
    from groundstation.formation import formation_of

    sc = load_scenario(scenario_path)
    index = {s: i for i, s in enumerate(sc.sysids)}
    out = {}
    for s, role in formation_of(sc).roles.items():
        if role.scheme == TRACK:
            continue
        errs = np.empty(len(rec))
        e = np.empty(4)
        for k, row in enumerate(rec):
            states = row[1:].reshape(-1, 16)[:, :12]
            leaders = np.array([states[index[q]] for q in role.leaders])
            y, _ = formation_output(role.scheme, states[index[s]], leaders, sc.params, sc.controller.yaw_relative)
            error_into(role.scheme, y, np.array(role.desired), e)
            errs[k] = formation_error_m(role, e)
        out[s] = errs
    return out


def closest_pair_m(rec: np.ndarray) -> float:
    """Truth: the closest two helicopters came at any logged step [m]."""
    pos = rec[:, 1:].reshape(len(rec), -1, 16)[:, :, :3]
    n = pos.shape[1]
    return min(float(np.min(np.linalg.norm(pos[:, a] - pos[:, b], axis=1))) for a in range(n) for b in range(a + 1, n))


def restart(tmp_path: Path, out: Path, name: str) -> subprocess.Popen:
    """Start a flight's process again with the command line flight.json gives, as a user would by hand."""
    argv = json.loads((out / "flight.json").read_text())["command_lines"][name]
    log = open(tmp_path / f"{name}-restart.log", "w")  # noqa: SIM115 - lives as long as the process
    return subprocess.Popen(argv, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)


@pytest.mark.slow
def test_lockstep_companions_killed_and_restarted_before_and_after_the_failsafe_rejoin(tmp_path):
    """Lockstep (what fly flies by default), the paper's six, the real
    processes. Companion 3 (leader of 5, with 2, and of 6) is killed at
    t = 5 s and restarted at once, before its vehicle's failsafe; companion 4
    (a follower of 2) is killed at t = 14 s and restarted only once its
    vehicle's failsafe has taken over. The simulator waits for a silent
    companion once (2.5 s of wall time), then steps without it without
    waiting again; the failsafe comes 1 s (PX4's COM_OF_LOSS_T) after the
    last command, in simulated time; a restarted companion is held for
    while it loads, takes its role and its vehicle back (set-points
    streaming first: no refused offboard), lockstep with it resumes, and
    everyone is back in the slots (docs/reliability.md: within 0.3 m by the
    end), no re-init, no two helicopters ever closer than the formation's
    2 m. Every check is on the flight's own logs; wall time only bounds the
    waits."""
    out = tmp_path / "run"
    duration = 38.0
    scenario = ROOT / "configs" / "paper_triangle6.yaml"
    fly = start_fly(out, scenario, "--duration", str(duration))
    again = []
    try:
        wait_sim(out, 5.0, fly)
        os.kill(pid_of(out, "companion3"), signal.SIGKILL)
        t_restart_3 = sim_time(out)
        again.append(restart(tmp_path, out, "companion3"))
        wait_sim(out, 14.0, fly)
        os.kill(pid_of(out, "companion4"), signal.SIGKILL)
        t_kill_4 = sim_time(out)
        wait_sim(out, t_kill_4 + 3.0, fly)  # well past its failsafe (1 s after its last command)
        again.append(restart(tmp_path, out, "companion4"))
        assert fly.wait(timeout=900) == 0, gcs_log(out)
        for p in again:
            assert p.wait(timeout=60) == 0
    finally:
        for p in processes_of(out):
            os.kill(p, signal.SIGKILL)
    sitl = json.loads((out / "sitl.json").read_text())
    # The flight flew its whole duration, and ended.
    _, rec = read_state_log(out / "states.bin")
    assert rec[-1, 0] == pytest.approx(duration - 0.01, abs=0.011)
    assert sitl["sim_time_s"] == pytest.approx(duration, abs=0.011)
    # Companion 4's vehicle, restarted after it: one failsafe, COM_OF_LOSS_T
    # (1 s) of simulated time after its last command (to the step), and
    # lockstep without it from its silence until it commanded again.
    (fs,) = sitl["failsafes"]["4"]
    assert fs["t_s"] - fs["last_command_t_s"] == pytest.approx(1.0, abs=0.011), fs
    assert t_kill_4 - 0.011 <= fs["last_command_t_s"] <= t_kill_4 + 1.5, (fs, t_kill_4)
    (drop,) = sitl["lockstep_drops"]["4"]
    assert drop["t_s"] <= fs["t_s"] < drop["back_t_s"], drop
    # Companion 3, restarted before it: its vehicle flew its last command held
    # while the new process loaded (the simulator holds for a companion that
    # comes back) and was taken back, before COM_OF_LOSS_T or by the failsafe.
    (drop,) = sitl["lockstep_drops"]["3"]
    # (Dropped and back at one step: the new process was up by the step its
    # silence ended in, which a busy machine's scheduling decides.)
    assert t_restart_3 - 0.011 <= drop["t_s"] <= drop["back_t_s"], (drop, t_restart_3)
    for fs in sitl["failsafes"]["3"]:
        assert fs["t_s"] - fs["last_command_t_s"] == pytest.approx(1.0, abs=0.011), fs
    if not sitl["failsafes"]["3"]:
        assert drop["back_t_s"] - drop["t_s"] < 1.0
    for s in ("1", "2", "5", "6"):
        assert not sitl["failsafes"][s] and not sitl["lockstep_drops"][s], s
    said = [text for _, _, text in texts(out)]
    assert not [t for t in said if "offboard refused" in t], said
    assert not [t for t in said if "re-init" in t], said
    # Back in their slots by the end, from the truth; never closer than 2 m.
    for s, e in truth_errors(rec, scenario).items():
        assert e[-1] < 0.3, (s, e[-1])
    assert closest_pair_m(rec) > 2.0
    log = gcs_log(out)
    assert "companion 3 has no role (restarted?)" in log and "companion 4 has no role (restarted?)" in log
    assert "simulated time has not advanced" not in log


@pytest.mark.slow
def test_a_stopped_simulator_is_named_and_the_flight_ends_with_its_own_exit_code(tmp_path):
    """SIGSTOP of the simulator: simulated time stops. The ground station says
    within seconds that the simulator is stopped, ends the flight with exit 4
    (EXIT_STALLED), stops every process and keeps the logs and the summary."""
    out = tmp_path / "run"
    fly = start_fly(out, ROOT / "configs" / "two_helicopters.yaml", "--duration", "30")
    try:
        wait_sim(out, 3.0, fly)
        sitl = pid_of(out, "sitl")
        os.kill(sitl, signal.SIGSTOP)
        assert fly.wait(timeout=240) == 4, gcs_log(out)
    finally:
        for p in processes_of(out):
            os.kill(p, signal.SIGKILL)
    log = gcs_log(out)
    assert f"the simulator (pid {sitl}) is stopped" in log, log
    assert "STALLED" in log and "Traceback" not in log
    summary = json.loads((out / "summary.json").read_text())
    assert 3.0 <= summary["stalled"]["t_s"] < 30.0
    assert "the simulator" in summary["stalled"]["why"]
    assert any("simulated time has not advanced" in e["what"] for e in summary["events"])
    assert json.loads((out / "sitl.json").read_text())["sim_time_s"] < 30.0  # it wrote its summary on SIGTERM
    tlog_parses_to_the_end(out / "flight.tlog")
    assert not processes_of(out)


@pytest.mark.slow
def test_the_formation_flies_on_when_the_ground_station_is_killed(tmp_path):
    out = tmp_path / "run"
    fly = start_fly(out, ROOT / "configs" / "two_helicopters.yaml", "--duration", "20")
    wait_sim(out, 5.0, fly)
    fly.kill()  # SIGKILL: no handler, no teardown
    fly.wait()
    end = time.monotonic() + 240
    while processes_of(out) and time.monotonic() < end:
        time.sleep(0.2)
    assert not processes_of(out), "the flight's processes did not finish on their own"
    # The simulator and both companions flew to the end and wrote their summaries.
    _, rec = read_state_log(out / "states.bin")
    assert rec[-1, 0] == pytest.approx(20.0, abs=0.02)
    sitl = json.loads((out / "sitl.json").read_text())
    assert all(v.get("lockstep_misses", 0) == 0 for v in sitl["vehicles"].values())
    for s in (1, 2):
        assert json.loads((out / f"companion{s}.json").read_text())["t"] > 19.9
    # The follower is in its slot: 4 m straight behind the leader (the path runs north).
    p1, p2 = rec[-1, 1:4], rec[-1, 17:20]
    assert np.linalg.norm(p1 - p2) == pytest.approx(4.0, abs=0.1)
    assert p1[0] - p2[0] == pytest.approx(4.0, abs=0.1)
    # The killed ground station's tlog parses to its last complete message.
    assert tlog_parses_to_the_end(out / "flight.tlog") > 1000


@pytest.mark.slow
def test_companions_report_a_dead_simulator_and_stop_commanding(tmp_path):
    out = tmp_path / "run"
    fly = start_fly(out, ROOT / "configs" / "two_helicopters.yaml", "--duration", "30")
    try:
        wait_sim(out, 5.0, fly)
        info = json.loads((out / "flight.json").read_text())
        ports = [int(a.rsplit(":", 1)[1]) for a in info["vehicles"].values()]
        sitl = pid_of(out, "sitl")
        os.kill(sitl, signal.SIGKILL)
        t_kill = time.time()
        # Listen where the vehicles were (once the kernel has closed the
        # dead process's sockets): whatever the companions still send.
        socks = []
        for port in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            while True:
                try:
                    s.bind(("127.0.0.1", port))
                    break
                except OSError:
                    assert time.time() < t_kill + 2.0, "the dead simulator's ports stayed bound"
                    time.sleep(0.01)
            s.settimeout(0.05)
            socks.append(s)
        codec, heard = Codec(255, 190), []
        while time.time() < t_kill + 4.0:
            for s in socks:
                with contextlib.suppress(TimeoutError):
                    heard += [(time.time(), m) for m in codec.decode(s.recv(65535))]
        for s in socks:
            s.close()
        assert fly.wait(timeout=60) == 1, gcs_log(out)
    finally:
        for p in processes_of(out):
            os.kill(p, signal.SIGKILL)
    # No actuator command after the kill (none can be stamped for a newer state), and
    # after the link is declared lost (1 s) no mode or arm requests either.
    kinds = {m.get_type() for _, m in heard}
    assert "SET_ACTUATOR_CONTROL_TARGET" not in kinds, kinds
    assert not [m for w, m in heard if m.get_type() == "COMMAND_LONG" and w > t_kill + 1.2]
    rows = texts(out)
    for s in (1, 2):
        assert first_after(rows, t_kill, s, "vehicle link lost") - t_kill < 1.5  # vehicle_timeout 1 s
        assert json.loads((out / f"companion{s}.json").read_text())["counters"]["vehicle_lost"] == 1
    assert "the simulator exited with code -9" in gcs_log(out)
    assert not processes_of(out)  # fly tore every process down


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "when"),
    [
        (signal.SIGINT, 0.3),  # while it validates and starts processes
        (signal.SIGTERM, 2.5),  # while the companions start and roles are assigned
        (signal.SIGINT, "flying"),
        (signal.SIGTERM, "flying"),
    ],
)
def test_interrupting_fly_keeps_the_logs_and_stops_everything(tmp_path, sig, when):
    out = tmp_path / "run"
    fly = start_fly(out, ROOT / "configs" / "two_helicopters.yaml", "--duration", "30")
    if when == "flying":
        wait_sim(out, 3.0, fly)
    else:
        time.sleep(when)
    os.killpg(fly.pid, sig) if sig == signal.SIGINT else fly.send_signal(sig)  # Ctrl-C reaches the group
    code = fly.wait(timeout=60)
    log = gcs_log(out)
    assert code == 130, log
    assert "Traceback" not in log
    time.sleep(0.5)
    assert not processes_of(out), processes_of(out)
    if (out / "flight.tlog").exists():
        tlog_parses_to_the_end(out / "flight.tlog")
    if when == "flying":
        summary = json.loads((out / "summary.json").read_text())
        assert summary["interrupted"] is True and 3.0 <= summary["simulated_s"] < 30
        _, rec = read_state_log(out / "states.bin")
        assert rec.shape[0] >= 300
