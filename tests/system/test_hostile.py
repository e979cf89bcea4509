"""Hostile input at every UDP port heliform opens.

A lockstep flight is deterministic: the same seed gives the same state log
bit for bit. So the test flies the same short flight twice, the second time
under a stream of invalid datagrams aimed at every port of every process --
each vehicle's port, each companion's formation-network port and its
vehicle-side socket, the ground station's port -- and asks that the state
logs are identical (no invalid frame changed anything), that every process
ended normally, and that the rejections were counted.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from support.flight import free_block

from companion.config.statelog import read_state_log
from companion.mav.codec import REJECTIONS, Codec, mav
from companion.mav.protocol import ROLE_COMMAND

ROOT = Path(__file__).resolve().parents[2]
NAN, INF = math.nan, math.inf


def absurd_frames() -> list[bytes]:
    """Valid MAVLink frames (good CRC) whose values no sender means: each
    must be rejected by what it is sent to."""
    peer = Codec(1, 191)  # as if from companion 1
    gcs = Codec(255, 190)
    veh = Codec(1, 1)  # as if from vehicle 1
    out = []
    for x, vx, q, rate in (
        (NAN, 0.0, (1, 0, 0, 0), 0.0),
        (1e30, 0.0, (1, 0, 0, 0), 0.0),
        (0.0, INF, (1, 0, 0, 0), 0.0),
        (0.0, 0.0, (2, 0, 0, 0), 0.0),  # not a rotation
        (0.0, 0.0, (1, 0, 0, 0), 1e6),
    ):
        out.append(
            peer.encode(
                mav.MAVLink_odometry_message(
                    10**6, 1, 8, x, 0.0, -10.0, q, vx, 0, 0, 0, 0, rate, [NAN] * 21, [NAN] * 21, 0, 0, 0
                )
            )
        )

    def role(*p):
        return gcs.encode(mav.MAVLink_command_long_message(2, 191, ROLE_COMMAND, 0, *p))

    out += [
        role(77, 1, 0, 4, 0, 0, 0),  # no such scheme
        role(1, 1, 0, NAN, 0, 0, 0),
        role(1, 1, 0, 1e30, 0, 0, 0),
        role(1, 1, 1e30, 4, 0, 0, 0),  # a transition of 1e30 s
        role(1, 300, 0, 4, 0, 0, 0),  # leaders 44 and 1
        role(1, 1.5, 0, 4, 0, 0, 0),
        role(2, 1, 0, 4, 4, 1e9, 0),  # beta of 1e9 rad
    ]

    def act(target, stamp, controls, group=0):
        return gcs.encode(mav.MAVLink_set_actuator_control_target_message(stamp, group, target, 1, controls))

    for target in (1, 2):
        out += [
            act(target, 0, [NAN] * 8),
            act(target, 0, [INF, 0, 0, 0.5, 0, 0, 0, 0]),
            act(target, 0, [1e30, 0, 0, 0.5, 0, 0, 0, 0]),
            act(target, 2**62, [0, 0, 0, 0.5, 0, 0, 0, 0]),  # stamped for centuries ahead
            act(target, 0, [0, 0, 0, 0.5, 0, 0, 0, 0], group=7),
        ]

        def cmd(c, *p):
            return gcs.encode(mav.MAVLink_command_long_message(target, 1, c, 0, *(list(p) + [0.0] * 7)[:7]))  # noqa: B023

        out += [
            cmd(mav.MAV_CMD_DO_SET_MODE, 1, 99),
            cmd(mav.MAV_CMD_DO_SET_MODE, NAN, NAN),
            cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, NAN),
            cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, 1000),
            cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 1e30, 1000),
            cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 32, NAN),
            cmd(mav.MAV_CMD_REQUEST_MESSAGE, 1e30),
            cmd(65000),
            gcs.encode(mav.MAVLink_param_set_message(target, 1, b"FS_TIMEOUT_S", NAN, 9)),
            gcs.encode(mav.MAVLink_param_set_message(target, 1, b"FS_TIMEOUT_S", 1e30, 9)),
            gcs.encode(mav.MAVLink_param_request_read_message(target, 1, b"", 30000)),
        ]
    # A vehicle's state, as if from vehicle 1 but from another address.
    out.append(veh.encode(mav.MAVLink_local_position_ned_message(500, NAN, 0, -10, 0, 0, 0)))
    out.append(veh.encode(mav.MAVLink_attitude_message(500, NAN, 0, 0, 0, 0, 0)))
    return out


def mutations(frames: list[bytes], rng: np.random.Generator, n: int) -> list[bytes]:
    """Random bytes, bit flips, truncations, wrong length bytes, wrong CRCs
    and frames glued to garbage, made from ``frames``."""
    out = []
    for k in range(n):
        f = bytearray(frames[rng.integers(len(frames))])
        kind = k % 6
        if kind == 0:
            f = bytearray(rng.integers(0, 256, rng.integers(1, 280), dtype=np.uint8).tobytes())
        elif kind == 1:
            i = rng.integers(len(f))
            f[i] ^= 1 << rng.integers(8)
        elif kind == 2:
            f = f[: rng.integers(1, len(f))]
        elif kind == 3:
            f[1] = (f[1] + rng.integers(1, 256)) % 256
        elif kind == 4:
            f[-1] ^= 0xFF
        else:
            f += rng.integers(0, 256, rng.integers(1, 40), dtype=np.uint8).tobytes()
        out.append(bytes(f))
    return out


def udp_ports_of(pid: int) -> set[int]:
    """The UDP ports a process has bound (ss), to reach its ephemeral sockets."""
    text = subprocess.run(["ss", "-H", "-u", "-a", "-n", "-p"], capture_output=True, text=True, timeout=10).stdout
    ports = set()
    for line in text.splitlines():
        if f"pid={pid}," in line:
            local = line.split()[3]
            ports.add(int(local.rsplit(":", 1)[1]))
    return ports


def pid_on_port(port: int) -> int | None:
    text = subprocess.run(["ss", "-H", "-u", "-a", "-n", "-p"], capture_output=True, text=True, timeout=10).stdout
    for line in text.splitlines():
        parts = line.split()
        if len(parts) > 3 and parts[3].endswith(f":{port}"):
            m = re.search(r"pid=(\d+),", line)
            return int(m.group(1)) if m else None
    return None


def fly(out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "groundstation.cli",
            "fly",
            str(ROOT / "configs" / "two_helicopters.yaml"),
            "--duration",
            "8",
            "--out",
            str(out),
            "--no-progress",
            "--base-port",
            str(free_block()),
        ],
        cwd=out.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def targets_of(out: Path, deadline: float) -> dict[str, tuple[str, int]]:
    """Every port of the running flight: from flight.json, and the
    companions' vehicle-side sockets found by their process ids."""
    while time.monotonic() < deadline:
        if (out / "flight.json").exists():
            info = json.loads((out / "flight.json").read_text())
            comp_ports = {s: int(a.rsplit(":", 1)[1]) for s, a in info["companions"].items()}
            pids = {s: pid_on_port(p) for s, p in comp_ports.items()}
            # The simulator's ports too: a datagram sent before it binds is lost, not rejected.
            sim_up = all(pid_on_port(int(a.rsplit(":", 1)[1])) for a in info["vehicles"].values())
            if all(pids.values()) and sim_up:
                own = {s: udp_ports_of(pid) - {comp_ports[s]} for s, pid in pids.items()}
                found = {f"companion{s} vehicle side": min(ports) for s, ports in own.items() if len(ports) == 1}
                if len(found) == len(pids):
                    t = {f"vehicle{s}": ("127.0.0.1", int(a.rsplit(":", 1)[1])) for s, a in info["vehicles"].items()}
                    t |= {f"companion{s} network": ("127.0.0.1", p) for s, p in comp_ports.items()}
                    t |= {k: ("127.0.0.1", p) for k, p in found.items()}
                    t["ground station"] = ("127.0.0.1", int(info["gcs"].rsplit(":", 1)[1]))
                    return t
        time.sleep(0.1)
    raise TimeoutError("the flight's ports did not appear")


def fuzz(
    targets: dict, corpus: list[bytes], per_port: int, log: Path, head: int, record: int, by_step: int, sent: Counter
) -> None:
    """Send exactly ``per_port`` datagrams to every target, paced by the
    flight's progress (the state log's records), not by the wall clock: all
    of them are sent by step ``by_step`` however busy the machine is, so the
    counts below are the same on a quiet and on a loaded machine."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    names = sorted(targets)
    total = per_port * len(names)
    per_step = -(-total // by_step)
    k = 0
    while k < total:
        steps = max(log.stat().st_size - head, 0) // record if log.exists() else 0
        allowed = min(total, (steps + 1) * per_step)
        while k < allowed:
            name = names[k % len(names)]
            try:
                s.sendto(corpus[(k // len(names)) % len(corpus)], targets[name])
                sent[name] += 1
            except OSError:
                sent["send_errors"] += 1
            k += 1
        with contextlib.suppress(OSError):  # what the targets answer (telemetry, ACKs): read and dropped
            while s.recv(65535):
                pass
        time.sleep(0.002)
    s.close()


@pytest.mark.slow
def test_invalid_frames_at_every_port_change_nothing(tmp_path):
    rng = np.random.default_rng(6)
    frames = absurd_frames()
    corpus = frames + mutations(frames, rng, 3000)
    clean, hostile = tmp_path / "clean", tmp_path / "hostile"
    p = fly(clean)
    out_clean, _ = p.communicate(timeout=300)
    assert p.returncode == 0, out_clean
    # Fuzz from start-up until 60 % of the flight is logged, well before any
    # process ends, so that every datagram sent reaches a live process and
    # can be accounted for: 800 per port, ~5,600 in all.
    _, records = read_state_log(clean / "states.bin")
    record = 8 * records.shape[1]
    head = (clean / "states.bin").stat().st_size - records.size * 8  # magic and header line
    per_port = 800

    p = fly(hostile)
    sent = Counter()
    try:
        targets = targets_of(hostile, time.monotonic() + 300)
        assert len(targets) == 7  # 2 vehicles, 2 x 2 companion sockets, the ground station
        fuzz(targets, corpus, per_port, hostile / "states.bin", head, record, int(0.6 * len(records)), sent)
        out_hostile, _ = p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out_hostile
    assert all(sent[name] == per_port for name in targets), sent  # every port got all of them

    # Nothing changed: the truth states, step for step, bit for bit.
    (_, a), (_, b) = read_state_log(clean / "states.bin"), read_state_log(hostile / "states.bin")
    assert a.shape == b.shape and a.shape[0] >= 790
    assert np.array_equal(a, b)
    summary = json.loads((hostile / "summary.json").read_text())
    assert summary["lockstep_misses"] == 0

    # Every process counted what it threw away.
    sitl = json.loads((hostile / "sitl.json").read_text())

    # Each target got the corpus in order: its absurd valid frames first,
    # then mutations. Every mutated datagram breaks its frame, so it must
    # leave at least one codec rejection (a glued one may leave several).
    def mutated(name: str) -> int:
        return sent[name] - len(frames)

    def codec_rejections(counters: dict) -> int:
        return sum(counters.get(k, 0) for k in REJECTIONS)

    for s in ("1", "2"):
        v = sitl["vehicles"][s]
        assert codec_rejections(v) >= mutated(f"vehicle{s}"), v
        # The absurd valid frames, each refused by what it means.
        for key in ("rejected_nonfinite", "rejected_absurd", "rejected_stamp", "rejected_group", "rejected_param_set"):
            assert v.get(key, 0) >= 1, (key, s, v)
        c = json.loads((hostile / f"companion{s}.json").read_text())
        # The companion's, one per step, all taken (and any a stalled step
        # asked for again: the SITL repeats a state it waits for too long).
        assert v["actuator_commands"] == 800 + c["counters"].get("commands_repeated", 0)
        assert codec_rejections(c["codec"]) >= mutated(f"companion{s} network"), c
        # The vehicle-side socket hears its vehicle only: everything else, counted one by one.
        assert c["counters"]["rejected_not_vehicle"] == sent[f"companion{s} vehicle side"], c
    c2 = json.loads((hostile / "companion2.json").read_text())["counters"]
    assert c2["roles_refused"] >= 7 and c2["rejected_peer_state"] >= 5, c2
    assert codec_rejections(summary["ground_station_codec"]) >= mutated("ground station")
