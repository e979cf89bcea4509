"""The vehicle link's state from ordinary telemetry: rates, stamps, frames, reboots."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from support.shortways import count_short_ways, mavlink1_frames

from companion.config.fleet import CompanionFrame
from companion.core.geodesy import GeoPoint, LocalFrame
from companion.mav.codec import Codec, _crc, mav
from companion.mav.protocol import euler_to_quaternion
from companion.node.vehicle_link import VehicleLink

HOME = (53.5232, -113.5263, 668.0)
EPOCH_S = 1_781_006_400.0
EPOCH_US = round(EPOCH_S * 1e6)


class FakeLink:
    """Enough of ``companion.mav.link.Link`` for a datagram link: what is sent is kept."""

    def __init__(self) -> None:
        self.address = SimpleNamespace(mode="in", sockaddr=None)
        self.stream = False
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> bool:
        self.sent.append(data)
        return True

    def receive(self, n: int):
        return []

    def fileno(self) -> int:
        return -1


def _link(frame: CompanionFrame) -> tuple[VehicleLink, Codec]:
    vl = VehicleLink(FakeLink(), 7, Codec(7, 191), frame=frame, home=HOME, epoch_unix_s=EPOCH_S, period_s=0.01)
    return vl, Codec(7, 1)


def _feed(vl: VehicleLink, ap: Codec, *msgs) -> bool:
    return vl.receive(b"".join(ap.encode(m) for m in msgs), None, 0.0)


def test_attitude_and_position_at_their_own_rates_and_stamps():
    """ArduPilot's kind of telemetry: ATTITUDE_QUATERNION at 50 Hz, LOCAL_POSITION_NED
    at 10 Hz, never with the same stamp. Each attitude is a control instant and
    the position is brought to it along its velocity (exact for a constant one)."""
    vl, ap = _link(CompanionFrame("boot", "local", 1.0, 1.0))
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_HELICOPTER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3)
    _feed(vl, ap, hb)
    assert len(vl.link.sent) == 2  # SET_MESSAGE_INTERVAL: attitude and local position
    states = []
    for k in range(60):
        ms = 1_000 + 20 * k + 3
        if k % 5 == 0:
            t_pos = (ms - 7) / 1000
            _feed(vl, ap, mav.MAVLink_local_position_ned_message(ms - 7, 2.0 * t_pos, 0.0, -10.0, 2.0, 0.0, 0.0))
        q = euler_to_quaternion(0.01, -0.02, 0.3)
        if _feed(vl, ap, mav.MAVLink_attitude_quaternion_message(ms, *q, 0.1, 0.0, 0.0, [0.0] * 4)):
            states.append((vl.t, vl.x.copy()))
    assert len(states) >= 58  # every attitude but the first (it waited once for a pair)
    for t, x in states:
        assert x[0] == pytest.approx(2.0 * t, abs=1e-5)  # float32 positions
        assert x[8] == pytest.approx(0.3, abs=1e-6) and x[9] == pytest.approx(0.1, abs=1e-6)


def test_group_frame_and_gps_time_from_origin_and_system_time():
    """A vehicle whose EKF origin is 30 m east of home and whose board booted
    400 s before the flight: its state comes out in the group frame at home
    and on the group clock."""
    vl, ap = _link(CompanionFrame("gps", "group", 1.0, 1.0))
    home = LocalFrame(GeoPoint(*HOME))
    origin = home.to_geodetic(np.array([0.0, 30.0, 0.0]))
    boot_ms = 400_000 + 2_500  # flight time 2.5 s
    _feed(
        vl,
        ap,
        mav.MAVLink_system_time_message(EPOCH_US + 2_500_000, boot_ms),
        mav.MAVLink_gps_global_origin_message(round(origin.lat_deg * 1e7), round(origin.lon_deg * 1e7), 668000, 0),
    )
    assert _feed(
        vl,
        ap,
        mav.MAVLink_attitude_message(boot_ms + 10, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        mav.MAVLink_local_position_ned_message(boot_ms + 10, 1.0, -30.0, -10.0, 0.0, 1.0, 0.0),
    )
    # The origin's 1e-7 degrees are 1.1 cm north and 0.7 cm east.
    assert vl.x[0:3] == pytest.approx([1.0, 0.0, -10.0], abs=0.02)
    assert vl.x[4] == pytest.approx(1.0, abs=1e-5)
    assert vl.t == pytest.approx(2.51, abs=1e-9) and vl.last_ms == boot_ms + 10


def test_a_reboot_is_a_new_clock_and_a_new_origin_not_a_lost_vehicle():
    vl, ap = _link(CompanionFrame("gps", "group", 1.0, 1.0))
    o = mav.MAVLink_gps_global_origin_message(round(HOME[0] * 1e7), round(HOME[1] * 1e7), 668000, 0)
    _feed(vl, ap, mav.MAVLink_system_time_message(EPOCH_US + 10_000_000, 310_000), o)

    def state(ms, north):
        return (
            mav.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            mav.MAVLink_local_position_ned_message(ms, north, 0.0, -10.0, 0.0, 0.0, 0.0),
        )

    assert _feed(vl, ap, *state(310_000, 5.0))
    assert vl.t == pytest.approx(10.0)
    # Rebooted 2 s later: the board counts from 0, the origin is where it was then.
    new_origin = LocalFrame(GeoPoint(*HOME)).to_geodetic(np.array([5.0, 0.0, 0.0]))
    o2 = mav.MAVLink_gps_global_origin_message(
        round(new_origin.lat_deg * 1e7), round(new_origin.lon_deg * 1e7), 668000, 0
    )
    assert _feed(vl, ap, mav.MAVLink_system_time_message(EPOCH_US + 12_000_000, 1_500), o2, *state(1_500, 0.0))
    assert vl.reboots == 1 and vl.last_ms == 1_500
    assert vl.t == pytest.approx(12.0)
    assert vl.x[0] == pytest.approx(5.0, abs=0.02)  # the same place in the group frame
    assert math.isfinite(vl.x.sum())


def _state_datagrams(rng: np.random.Generator, ap: Codec, other: Codec, n: int) -> list[bytes]:
    """What a vehicle link may hear: mostly the usual ATTITUDE + LOCAL_POSITION_NED
    pair of increasing stamps, and among them repeats, stamps gone back (a
    reboot), stamps that differ within a pair, zero (trimmed) and non-finite
    values, the pair the other way round, another system's frames, a flipped
    byte, a lone half and stray bytes."""
    out = []
    ms = 1_000
    for _ in range(n):
        kind = rng.choice(12, p=[0.45, 0.06, 0.03, 0.06, 0.06, 0.05, 0.05, 0.05, 0.06, 0.05, 0.04, 0.04])
        ms = ms + 10 if kind != 1 else ms  # kind 1: the same step again
        if kind == 2:
            ms = max(ms - 40_000, 0)  # far back: a reboot
        att = list(rng.normal(0.0, 0.5, 6))
        pos = list(rng.normal(0.0, 5.0, 6))
        pos_ms = ms + 3 if kind == 3 else ms
        if kind == 4:
            att[5] = pos[5] = 0.0  # trailing zeros: MAVLink 2 trims them
        if kind == 5:
            pos[int(rng.integers(6))] = float(rng.choice([math.nan, math.inf]))
        senders = [other if kind == 7 and rng.random() < 0.6 else ap for _ in range(2)]  # one, the other or both
        a = senders[0].encode_values(mav.MAVLink_attitude_message, ms, *att)
        p = senders[1].encode_values(mav.MAVLink_local_position_ned_message, pos_ms, *pos)
        if kind == 6:
            data = p + a
        elif kind == 8 and rng.random() < 0.7:
            buf = bytearray(a + p)
            buf[int(rng.integers(len(buf)))] ^= 1 << int(rng.integers(8))
            data = bytes(buf)
        elif kind == 8:  # an incompatibility flag nobody knows, in one frame with a good CRC
            half = int(rng.integers(2))
            frame = bytearray((a, p)[half])
            frame[2] = 2
            extra = (mav.MAVLink_attitude_message, mav.MAVLink_local_position_ned_message)[half].crc_extra
            frame[-2:] = _crc(bytes(frame[1:-2]) + bytes((extra,))).to_bytes(2, "little")
            data = a + bytes(frame) if half else bytes(frame) + p
        elif kind == 9:
            data = a if rng.random() < 0.5 else p
        elif kind == 10:
            data = bytes(rng.integers(0, 256, 80, dtype=np.uint8))
        elif kind == 11 and rng.random() < 0.5:
            data = a + ap.encode_values(mav.MAVLink_local_position_ned_message, pos_ms, *pos)[:-1] + b"\x00"
        elif kind == 11:  # the pair in MAVLink 1 frames
            data = mavlink1_frames(
                7, 1, mav.MAVLink_attitude_message(ms, *att), mav.MAVLink_local_position_ned_message(pos_ms, *pos)
            )
        else:
            data = a + p
        out.append(data)
    return out


def _link_state(vl: VehicleLink) -> dict:
    """Everything the vehicle link keeps of what it heard, arrays as bytes."""

    def plain(v):
        if isinstance(v, np.ndarray):
            return v.tobytes()
        if isinstance(v, tuple):
            return tuple(plain(e) for e in v)
        return v

    keep = ("x", "t", "t_us", "last_ms", "received", "link_wall", "repeated", "board_ms", "reboots")
    keep += ("_att", "_pos", "_paired", "_waiting_ms", "_first_board_ms")
    state = {k: plain(getattr(vl, k)) for k in keep}
    return state | {"counters": dict(vl.counters), "codec": dict(vl.codec.counters)}


FRAMES = [CompanionFrame("boot", "local", 1.0, 1.0), CompanionFrame("boot", "local", 0.5, 0.2)]


@pytest.mark.parametrize("frame", FRAMES, ids=["raw", "filtered"])
def test_the_usual_state_datagram_takes_a_shorter_way_to_the_same_state(rng, frame):
    """The state pair read without message objects (``Codec.state_pair``)
    against the general path (pymavlink-checked frame decoding, one message
    at a time), datagram by datagram over 6,000 datagrams of every kind a
    link may bring: the same states, stamps, flags and counters, bit for
    bit, and the same answer to "a new state?"."""
    fast, ap = _link(frame)
    slow, _ = _link(frame)
    slow.codec.state_pair = lambda data, sysid: None  # the general path only
    taken = count_short_ways(fast.codec, "state_pair")
    other = Codec(8, 1)
    for k, data in enumerate(_state_datagrams(rng, ap, other, 6_000)):
        now = 0.01 * k
        assert fast.receive(data, None, now) == slow.receive(data, None, now), k
        assert _link_state(fast) == _link_state(slow), k
    assert 2_000 < len(taken) < 4_500  # the link took the short way, and the other, many times
    assert fast.counters["vehicle_reboots"] > 0 and fast.codec.counters["bad_crc"] > 0
