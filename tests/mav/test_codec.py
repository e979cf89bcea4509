"""The MAVLink adapter against pymavlink itself, and addresses."""

from __future__ import annotations

import numpy as np

from companion.mav.codec import Codec, mav


def _reference(data: bytes) -> list:
    """What a fresh pymavlink parser makes of a datagram (valid messages only)."""
    p = mav.MAVLink(None)
    p.robust_parsing = True
    try:
        msgs = p.parse_buffer(data) or []
    except Exception:
        return []
    return [m for m in msgs if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN")]


def _messages(rng):
    return [
        mav.MAVLink_attitude_message(int(rng.integers(0, 2**31)), *rng.normal(size=6)),
        mav.MAVLink_local_position_ned_message(int(rng.integers(0, 2**31)), *rng.normal(size=6) * 100),
        mav.MAVLink_set_actuator_control_target_message(int(rng.integers(0, 2**62)), 0, 3, 1, list(rng.normal(size=8))),
        mav.MAVLink_heartbeat_message(4, 0, int(rng.integers(0, 256)), int(rng.integers(0, 2**31)), 4, 3),
        mav.MAVLink_command_long_message(1, 1, 400, 0, *rng.normal(size=7)),
        mav.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # all zeros: a 1-byte payload
        mav.MAVLink_trajectory_representation_bezier_message(
            int(rng.integers(0, 2**62)), 5, *(list(rng.normal(size=5)) for _ in range(5))
        ),
        mav.MAVLink_named_value_float_message(int(rng.integers(0, 2**31)), b"ferr_m", rng.normal()),
        mav.MAVLink_named_value_int_message(int(rng.integers(0, 2**31)), b"lead1", int(rng.integers(-9, 9))),
        mav.MAVLink_named_value_float_message(5, b"abcdefghij", 0.0),  # a name of all 10 chars, a zero value
        mav.MAVLink_odometry_message(
            int(rng.integers(0, 2**62)),
            1,
            12,
            *rng.normal(size=3),
            list(rng.normal(size=4)),
            *rng.normal(size=6),
            [float("nan")] + [0.0] * 20,
            list(rng.normal(size=21)),
            3,
            1,
            100,
        ),
        # What else a vehicle streams, and the commands and texts.
        mav.MAVLink_global_position_int_message(
            int(rng.integers(0, 2**31)),
            *(int(v) for v in rng.integers(-(2**31), 2**31, 4)),
            *(int(v) for v in rng.integers(-(2**15), 2**15, 3)),
            35999,
        ),
        mav.MAVLink_attitude_quaternion_message(
            int(rng.integers(0, 2**31)), *rng.normal(size=7), list(rng.normal(size=4))
        ),
        mav.MAVLink_actuator_control_target_message(int(rng.integers(0, 2**62)), 0, list(rng.normal(size=8))),
        mav.MAVLink_sys_status_message(
            47, 47, 47, 100, 16800, -1, int(rng.integers(-1, 101)), 5, 6, 0, 0, 0, 0, 1, 2, 3
        ),
        mav.MAVLink_system_time_message(int(rng.integers(0, 2**62)), int(rng.integers(0, 2**31))),
        mav.MAVLink_gps_global_origin_message(473977420, 85455940, 488000, int(rng.integers(0, 2**62))),
        mav.MAVLink_home_position_message(
            1, 2, 3, *rng.normal(size=3), list(rng.normal(size=4)), *rng.normal(size=3), 7
        ),
        mav.MAVLink_statustext_message(4, b"companion 3: leader 1 lost, holding", 0, 0),
        mav.MAVLink_statustext_message(6, b"x" * 50, 9, 2),  # all 50 chars
        mav.MAVLink_timesync_message(int(rng.integers(-(2**62), 2**62)), int(rng.integers(0, 2**62))),
        mav.MAVLink_command_ack_message(31010, 0, 0, 7, 255, 190),
    ]


def test_fast_encoder_is_byte_identical_to_pymavlink(rng):
    # Reference: pymavlink's own pack, for every message the hot paths build
    # with encode_values (scalars, reordered fields, arrays, char fields),
    # with random values and with zeros (MAVLink 2 trims trailing zeros).
    ours, theirs = Codec(7, 1), Codec(7, 1)

    def cases(zero: bool):
        r = (lambda n: [0.0] * n) if zero else (lambda n: list(rng.normal(size=n)))
        stamp = int(rng.integers(0, 2**31))
        yield mav.MAVLink_attitude_message, (stamp, *r(6))
        yield mav.MAVLink_local_position_ned_message, (stamp, *r(6))
        yield mav.MAVLink_odometry_message, (stamp * 1000, 1, 12, *r(3), r(4), *r(6), r(21), r(21), 0, 1, 100)
        yield mav.MAVLink_trajectory_representation_bezier_message, (stamp * 1000, 5, r(5), r(5), r(5), r(5), r(5))
        yield mav.MAVLink_set_actuator_control_target_message, (stamp * 1000, 0, 1, 1, r(8))
        yield mav.MAVLink_set_attitude_target_message, (stamp, 1, 1, 0, r(4), *r(4))
        yield mav.MAVLink_named_value_float_message, (stamp, b"ferr_m", *r(1))
        yield mav.MAVLink_named_value_int_message, (stamp, b"cstate", 0 if zero else int(rng.integers(-9, 9)))

    for k in range(200):
        for cls, vals in cases(zero=k % 5 == 0):
            assert ours.encode_values(cls, *vals) == theirs.encode(cls(*vals)), cls.__name__


def test_decoder_agrees_with_pymavlink_on_valid_and_mutated_frames(rng):
    sender, receiver = Codec(9, 1), Codec(255, 190)
    checked = 0
    for _ in range(300):
        frames = [sender.encode(m) for m in _messages(rng)]
        for data in [*frames, b"".join(frames[:3]), frames[0] + frames[0][:5]]:
            for mutated in (data, _mutate(data, rng), _mutate(data, rng)):
                got = receiver.decode(mutated)
                want = _reference(mutated)
                assert [m.get_type() for m in got] == [m.get_type() for m in want]
                for a, b in zip(got, want, strict=True):
                    da, db = a.to_dict(), b.to_dict()
                    assert da.keys() == db.keys()
                    for k in da:
                        va, vb = da[k], db[k]
                        if isinstance(va, float | list):
                            assert np.array_equal(va, vb, equal_nan=True), k
                        else:
                            assert va == vb, k
                    assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (
                        b.get_srcSystem(),
                        b.get_srcComponent(),
                        b.get_seq(),
                    )
                    _same_attributes(a, b)
                checked += 1
    assert checked > 5000


def _same_attributes(a, b) -> None:
    """Every attribute pymavlink's message has, with its value and type
    (to_dict() turns bytes into text, so it would not see a char field kept
    as bytes): the fast decoder builds the message without its constructor.
    ``_payload`` is the exception: pymavlink's parser keeps it with the
    header's bytes, and nothing reads it."""
    va, vb = vars(a), vars(b)
    assert va.keys() - {"_payload"} == vb.keys() - {"_payload"}
    for k in vb.keys() - {"_payload", "_header"}:
        x, y = va[k], vb[k]
        assert type(x) is type(y), k
        if isinstance(x, float | list) and k != "_fieldnames":
            assert np.array_equal(x, y, equal_nan=True), k
        else:
            assert x == y, k
    assert vars(va["_header"]) == vars(vb["_header"])


def _mutate(data: bytes, rng) -> bytes:
    b = bytearray(data)
    kind = rng.integers(0, 3)
    if kind == 0:
        b[rng.integers(0, len(b))] ^= 1 << rng.integers(0, 8)
    elif kind == 1:
        b = b[: rng.integers(1, len(b))]
    else:
        b[1] = rng.integers(0, 256)
    return bytes(b)


def test_rejections_are_counted_by_reason():
    sender, receiver = Codec(9, 1), Codec(255, 190)
    frame = sender.encode(mav.MAVLink_heartbeat_message(4, 0, 0, 0, 4, 3))
    bad_crc = bytearray(frame)
    bad_crc[-1] ^= 0xFF
    receiver.decode(bytes(bad_crc))
    receiver.decode(frame[:-4])
    receiver.decode(b"\x00\x01junk")
    assert receiver.decode(frame)
    c = receiver.counters
    assert c["bad_crc"] == 1 and c["truncated"] == 1 and c["malformed"] == 1 and c["rx_messages"] == 1


def test_the_short_ways_leave_signed_links_to_the_general_path():
    """A codec that checks signatures reads every datagram the checked way:
    the short ways of the per-step datagrams take none, even a valid one
    (unsigned here, and so refused and counted by the general path)."""
    from companion.mav.protocol import COMPANION_COMPID, odometry_values
    from companion.mav.signing import Signing

    ap, peer = Codec(7, 1), Codec(3, COMPANION_COMPID)
    state = ap.encode_values(mav.MAVLink_attitude_message, 10, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03)
    state += ap.encode_values(mav.MAVLink_local_position_ned_message, 10, 1.0, 2.0, -10.0, 0.1, 0.2, 0.3)
    x = np.array([1.0, 2.0, -10.0, 0.1, 0.2, 0.3, 0.01, 0.02, 0.3, 0.0, 0.0, 0.1])
    odometry = peer.encode_values(mav.MAVLink_odometry_message, *odometry_values(x, 10_000))
    command = peer.encode_values(mav.MAVLink_set_actuator_control_target_message, 10_000, 0, 7, 1, [0.1] * 8)
    plain = Codec(7, 191)
    assert plain.state_pair(state, 7) and plain.peer_state(odometry) and plain.actuator_command(command)
    signed = Codec(7, 191, Signing(bytes(range(32))))
    assert signed.state_pair(state, 7) is None and signed.peer_state(odometry) is None
    assert signed.actuator_command(command) is None and signed.counters["rx_datagrams"] == 0
    assert signed.decode(state) == [] and signed.counters["unsigned_rejected"] == 2
