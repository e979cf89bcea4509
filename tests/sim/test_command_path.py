"""A companion's rotor command takes a shorter way to the same vehicle state."""

from __future__ import annotations

import math
import random

import numpy as np
from support.shortways import count_short_ways, mavlink1_frames
from support.sitl import quiet_scenario

import sim_backend.vehicle as vehicle_module
from companion.mav.codec import Codec, _crc, mav
from companion.mav.protocol import COMPANION_COMPID
from sim_backend.simulator import SimOptions, Simulator

ACT = mav.MAVLink_set_actuator_control_target_message


def _simulator() -> Simulator:
    for _ in range(20):
        try:
            return Simulator(quiet_scenario(1), SimOptions(base_port=random.randrange(20000, 60000, 10)))
        except OSError:
            continue
    raise AssertionError("no free block of ports")


def _datagrams(rng: np.random.Generator, n: int) -> list[tuple[bytes, tuple[str, int]]]:
    """What a vehicle's port may hear: mostly its companion's command, and
    among them other targets and groups, stamps ahead, behind and repeated,
    non-finite and absurd controls, trimmed payloads, another component or
    system, an unknown flag with a good CRC, flipped bits, a heartbeat in the
    same datagram, halves and noise; from two addresses."""
    companion, other_comp, other_sys = Codec(1, COMPANION_COMPID), Codec(1, 1), Codec(2, COMPANION_COMPID)
    out, stamp = [], 1_000
    for _ in range(n):
        kind = int(rng.choice(12, p=[0.45, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05]))
        stamp += 10 if kind != 1 else -20  # µs: the world's clock stands at 0 here, and stamps may lead it by 1 s
        controls = list(rng.uniform(-1.2, 1.2, 4)) + [0.0] * 4
        if kind == 2:
            controls[int(rng.integers(4))] = float(rng.choice([math.nan, math.inf, 50.0]))
        target = 2 if kind == 3 else 1
        group = 1 if kind == 4 else 0
        t_us = stamp + (60_000_000 if kind == 5 else 0)
        codec = {6: other_comp, 7: other_sys}.get(kind, companion)
        comp = 0 if kind == 8 else 1  # target component 0: trimmed payload
        data = codec.encode_values(ACT, t_us, group, target, comp, controls)
        if kind == 9:
            buf = bytearray(data)
            if rng.random() < 0.5:
                buf[int(rng.integers(len(buf)))] ^= 1 << int(rng.integers(8))
            else:
                buf[2] = 2
                buf[-2:] = _crc(bytes(buf[1:-2]) + bytes((ACT.crc_extra,))).to_bytes(2, "little")
            data = bytes(buf)
        if kind == 10:
            data += companion.encode(mav.MAVLink_heartbeat_message(18, 8, 0, 0, int(rng.integers(0, 8)), 3))
        if kind == 11:
            pick = rng.random()
            if pick < 0.33:
                data = data[: int(rng.integers(1, len(data)))]
            elif pick < 0.66:
                data = bytes(rng.integers(0, 256, 55, np.uint8))
            else:  # the command in a MAVLink 1 frame
                data = mavlink1_frames(1, COMPANION_COMPID, ACT(t_us, group, target, comp, controls))
        out.append((data, ("127.0.0.1", int(rng.choice([40_001, 40_002])))))
    return out


def _state(sim: Simulator) -> dict:
    v = sim.vehicles[0]
    ap = v.autopilot
    return {
        "counters": dict(v.counters),
        "codec": dict(v.codec.counters),
        "stamp": v.command_stamp_us,
        "heard": v.companion_heard,
        "booting": v.companion_booting,
        "peers": dict(v.peers),
        "command": None if ap.command is None else np.asarray(ap.command).tobytes(),
        "command_t": ap.command_t,
        "source": ap.source,
    }


def test_a_rotor_command_reads_the_same_without_its_message_object(rng, monkeypatch):
    """``Codec.actuator_command`` and the vehicle's steps after it, against
    the general path (pymavlink-checked frames, one message at a time),
    datagram by datagram over 6,000 datagrams: the same command reaching the
    autopilot (to the bit), the same counters, peers and liveness."""
    fast, slow = _simulator(), _simulator()
    clock = [0.0]  # liveness is on the wall clock: one that both sides read alike
    monkeypatch.setattr(vehicle_module.time, "monotonic", lambda: clock[0])
    try:
        slow.vehicles[0].codec.actuator_command = lambda data: None  # the general path only
        taken = count_short_ways(fast.vehicles[0].codec, "actuator_command")
        for k, (data, addr) in enumerate(_datagrams(rng, 6_000)):
            t = clock[0] = 0.01 * k
            fast.vehicles[0].handle(data, addr, t)
            slow.vehicles[0].handle(data, addr, t)
            assert _state(fast) == _state(slow), k
        assert 2_500 < len(taken) < 5_500  # the vehicle took the short way, and the other, many times
        counters = fast.vehicles[0].counters
        assert counters["actuator_commands"] > 1_000 and counters["wrong_target"] > 0
        assert counters["rejected_nonfinite"] + counters["rejected_absurd"] > 0 and counters["stale_commands"] > 0
    finally:
        fast.close()
        slow.close()
