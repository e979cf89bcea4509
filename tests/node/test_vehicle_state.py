"""The vehicle link's state from ordinary telemetry: rates, stamps, frames, reboots."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.config.fleet import CompanionFrame
from companion.core.geodesy import GeoPoint, LocalFrame
from companion.mav.codec import Codec, mav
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
