"""A peer's usual state datagram takes a shorter way to the same state."""

from __future__ import annotations

import math
import socket

import numpy as np
from support.shortways import count_short_ways

from companion.core.plan import N_POINTS, Plan
from companion.mav.codec import Codec, _crc, mav
from companion.mav.protocol import COMPANION_COMPID, bezier_values, odometry_values
from companion.node.network import FormationNetwork

EPOCH_US = 1_781_006_400_000_000


def _datagrams(rng: np.random.Generator, n: int) -> list[tuple[bytes, tuple[str, int]]]:
    """What a companion's network socket may hear: mostly a peer's ODOMETRY
    with (or without) its plan, from three peers and ourselves, and among
    them stamps that repeat or go back, another component, two senders in
    one datagram, non-finite and absurd values, a quaternion that is not a
    unit one, plans of four points or no duration, trimmed payloads, an
    unknown flag with a good CRC, flipped bits, halves and noise."""
    codecs = {s: Codec(s, COMPANION_COMPID) for s in (1, 2, 3, 4)}
    other_comp = Codec(3, 1)
    out = []
    t_us = {s: 10_000 for s in codecs}
    for _ in range(n):
        s = int(rng.choice([1, 2, 3, 4], p=[0.4, 0.3, 0.2, 0.1]))  # 4 is us
        kind = int(rng.choice(12, p=[0.4, 0.05, 0.05, 0.05, 0.06, 0.06, 0.05, 0.05, 0.06, 0.06, 0.06, 0.05]))
        t_us[s] += 10_000 if kind != 1 else 0
        if kind == 2:
            t_us[s] -= 50_000
        x = rng.normal(0.0, 3.0, 12)
        x[6:9] = rng.uniform(-1.0, 1.0, 3)
        if kind == 3:
            x[int(rng.choice([0, 1, 2, 3, 4, 5, 9, 10, 11]))] = float(rng.choice([math.nan, math.inf, 1e9]))
        c = other_comp if kind == 4 else codecs[s]
        odo = list(odometry_values(x, t_us[s] + EPOCH_US))
        if kind == 5:
            odo[6] = (0.9, 0.1, 0.1, 0.1) if rng.random() < 0.5 else (math.nan, 0.0, 0.0, 1.0)  # not a unit one
        if kind == 6:
            odo[-1] = 0  # quality 0: the payload is trimmed
        data = c.encode_values(mav.MAVLink_odometry_message, *odo)
        if rng.random() < 0.7:
            points = rng.normal(0.0, 20.0, (N_POINTS, 4))
            plan = Plan(t_us[s] * 1e-6 - 0.01, float(rng.uniform(0.2, 2.0)), points)
            bz = list(bezier_values(plan, round(plan.t_s * 1e6) + EPOCH_US))
            if kind == 7:
                bz[1] = 4  # four valid points
            if kind == 8:
                bz[5] = [0.0] * 5  # no duration
            pc = codecs[(s % 4) + 1] if kind == 9 else c  # kind 9: another sender's plan
            data += pc.encode_values(mav.MAVLink_trajectory_representation_bezier_message, *bz)
        if kind == 10:
            buf = bytearray(data)
            if rng.random() < 0.5:
                buf[int(rng.integers(len(buf)))] ^= 1 << int(rng.integers(8))
            else:  # an incompatibility flag nobody knows, with a good CRC
                end = 12 + buf[1]
                buf[2] = 2
                buf[end - 2 : end] = _crc(
                    bytes(buf[1 : end - 2]) + bytes((mav.MAVLink_odometry_message.crc_extra,))
                ).to_bytes(2, "little")
            data = bytes(buf)
        if kind == 11:
            data = (
                data[: int(rng.integers(1, len(data)))]
                if rng.random() < 0.5
                else bytes(rng.integers(0, 256, 245, np.uint8))
            )
        out.append((data, ("127.0.0.1", 40_000 + s)))
    return out


def _state(net: FormationNetwork) -> dict:
    return {
        "peers": {s: (d.t_us, d.x.tobytes()) for s, d in net.peers.items()},
        "plans": {s: (p.t_s, p.duration_s, p.points.tobytes(), p.coeffs.tobytes()) for s, p in net.plans.items()},
        "known": set(net.known),
        "heard": dict(net.peer_heard),
        "addr": dict(net.peer_addr),
        "next_subscribe": net.next_subscribe,
        "counters": dict(net.counters),
        "codec": dict(net.codec.counters),
    }


def test_a_peers_state_datagram_reads_the_same_without_message_objects(rng):
    """``Codec.peer_state`` and the network's steps after it, against the
    general path (pymavlink-checked frames, one message at a time), datagram
    by datagram over 6,000 datagrams: the same peers' states, plans (their
    points and coefficients to the bit), addresses, counters and returns."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        fast, slow = (FormationNetwork(s, Codec(4, COMPANION_COMPID), 4, [], 0.01, EPOCH_US) for s in socks)
        slow.codec.peer_state = lambda data: None  # the general path only
        taken = count_short_ways(fast.codec, "peer_state")
        for k, (data, addr) in enumerate(_datagrams(rng, 6_000)):
            now = 0.01 * k
            assert fast.receive(data, addr, now) == slow.receive(data, addr, now), k
            assert _state(fast) == _state(slow), k
        assert 2_000 < len(taken) < 5_000  # the network took the short way, and the other, many times
        assert fast.counters["rejected_peer_state"] > 0 and fast.counters["rejected_peer_plan"] > 0
        assert fast.codec.counters["bad_crc"] > 0 and len(fast.peers) == 3
    finally:
        for s in socks:
            s.close()
