"""The ground station's socket as a MAVLink router (``--gcs-out``), on real
loopback sockets: a vehicle, its companion and a second vehicle send to it
as a flight's processes do, and a user's ground station talks through it.
Each frame must reach exactly the components the MAVLink routing rules
name, and every command from outside must be recorded with its answer."""

from __future__ import annotations

import socket

import pytest

from companion.mav.codec import Codec, mav
from companion.mav.signing import Signing
from groundstation.router import GroundLink

USER = (255, 230)  # MAVProxy's default ids


class Endpoint:
    """One process of the flight (or the user's ground station): a socket and its codec."""

    def __init__(self, sysid: int, compid: int, signing: Signing | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = self.sock.getsockname()
        self.codec = Codec(sysid, compid, signing)
        self.reader = Codec(sysid, compid)  # reads whatever arrives, signed or not

    def send(self, msg, to) -> None:
        self.sock.sendto(self.codec.encode(msg), to)

    def received(self, timeout: float = 0.3) -> list:
        """Every message that arrives until ``timeout`` s pass without one."""
        out = []
        self.sock.settimeout(timeout)
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                return out
            out += self.reader.decode(data)

    def close(self) -> None:
        self.sock.close()


def heartbeat(kind=mav.MAV_TYPE_HELICOPTER):
    return mav.MAVLink_heartbeat_message(kind, mav.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def command(target_system: int, target_component: int, cmd=mav.MAV_CMD_DO_SET_MODE, confirmation=0):
    return mav.MAVLink_command_long_message(target_system, target_component, cmd, confirmation, 1, 4, 3, 0, 0, 0, 0)


def types(msgs) -> list[str]:
    return [m.get_type() for m in msgs]


@pytest.fixture
def flight():
    """A router, three components of the flight that it has heard, and a user's ground station."""
    user = Endpoint(*USER)
    events: list[dict] = []
    link = GroundLink(None, 0, forward=user.addr, events=events)
    parts = {"v1": Endpoint(1, 1), "c1": Endpoint(1, 191), "v2": Endpoint(2, 1)}
    for e in parts.values():
        e.send(heartbeat(), ("127.0.0.1", link.port))
    got = link.drain(0.3)
    assert sorted((m.get_srcSystem(), m.get_srcComponent()) for m in got) == [(1, 1), (1, 191), (2, 1)]
    # The flight's telemetry (broadcasts) reaches the user before the user said anything.
    assert types(user.received()) == ["HEARTBEAT"] * 3
    user.send(heartbeat(mav.MAV_TYPE_GCS), ("127.0.0.1", link.port))
    assert link.drain(0.3) == []  # the user's frames are routed, not the flight's messages
    for e in parts.values():
        assert types(e.received()) == ["HEARTBEAT"]  # a broadcast: every component of the flight
    yield link, user, parts, events
    for e in [user, *parts.values()]:
        e.close()
    link.close()


def test_a_command_reaches_the_component_it_targets_and_no_other(flight):
    link, user, parts, _ = flight
    user.send(command(2, 1), ("127.0.0.1", link.port))
    link.drain(0.3)
    assert types(parts["v2"].received()) == ["COMMAND_LONG"]
    assert parts["v1"].received() == [] and parts["c1"].received() == []


def test_component_zero_reaches_every_component_of_that_system(flight):
    link, user, parts, _ = flight
    user.send(mav.MAVLink_param_request_list_message(1, 0), ("127.0.0.1", link.port))
    link.drain(0.3)
    assert types(parts["v1"].received()) == ["PARAM_REQUEST_LIST"]
    assert types(parts["c1"].received()) == ["PARAM_REQUEST_LIST"]
    assert parts["v2"].received() == []


def test_a_system_never_heard_gets_nothing_and_the_record_says_so(flight):
    link, user, parts, events = flight
    user.send(command(7, 1), ("127.0.0.1", link.port))
    link.drain(0.3)
    assert all(e.received() == [] for e in parts.values())
    rec = link.record("x")["from_outside"]
    assert rec["no_route"] == 1 and rec["commands"] == 1
    assert events[-1]["kind"] == "outside" and "no route: vehicle 7 not heard" in events[-1]["what"]


def test_answers_go_back_to_the_user_and_into_the_record(flight):
    """The vehicle's ACK reaches the user's ground station and completes the
    command's event; an ACK to the ground station itself (a role's) does not
    leave the flight."""
    link, user, parts, events = flight
    user.send(command(2, 1), ("127.0.0.1", link.port))
    link.drain(0.3)
    assert types(parts["v2"].received()) == ["COMMAND_LONG"]
    v2 = parts["v2"]
    v2.send(mav.MAVLink_command_ack_message(mav.MAV_CMD_DO_SET_MODE, 0, 0, 0, *USER), ("127.0.0.1", link.port))
    v2.send(mav.MAVLink_command_ack_message(mav.MAV_CMD_USER_1, 0, 0, 0, 255, 190), ("127.0.0.1", link.port))
    acks = [m for m in link.drain(0.3) if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 2  # the ground station still reads both
    [ack] = user.received()
    assert (ack.command, ack.target_system, ack.target_component) == (mav.MAV_CMD_DO_SET_MODE, *USER)
    [event] = [e for e in events if "DO_SET_MODE" in e["what"]]
    assert event == {
        "t_s": 0.0,
        "wall": event["wall"],
        "sysid": 2,
        "what": f"outside 255:230 (127.0.0.1:{user.addr[1]}): COMMAND_LONG MAV_CMD_DO_SET_MODE(1, 4, 3) "
        "to vehicle 2: vehicle 2 accepted",
        "kind": "outside",
    }


def test_retransmissions_and_repeated_requests_are_one_event(flight):
    link, user, _, events = flight
    for confirmation in range(3):
        user.send(command(1, 1, confirmation=confirmation), ("127.0.0.1", link.port))
    for _ in range(4):
        user.send(command(1, 1, cmd=mav.MAV_CMD_GET_HOME_POSITION), ("127.0.0.1", link.port))
    link.drain(0.3)
    whats = [e["what"] for e in events]
    assert len(whats) == 2, whats
    assert "DO_SET_MODE" in whats[0]
    assert "MAV_CMD_GET_HOME_POSITION" in whats[1] and whats[1].endswith("(sent 4 times)")
    assert link.record("x")["from_outside"]["command_retries"] == 2


def test_a_signed_flight_passes_frames_unchanged_and_records_unsigned_commands_as_refused():
    """Frames go through as they came (the vehicle checks them); a command
    without the flight's key is recorded as the vehicle will take it."""
    key = Signing(bytes(range(32)))
    user = Endpoint(*USER)  # no key
    events: list[dict] = []
    link = GroundLink(None, 0, key, forward=user.addr, events=events)
    vehicle = Endpoint(3, 1, key)
    try:
        vehicle.send(heartbeat(), ("127.0.0.1", link.port))
        assert types(link.drain(0.3)) == ["HEARTBEAT"]
        [hb] = user.received()
        assert hb.get_msgbuf()[2] & 1  # still signed on the user's side
        user.send(command(3, 1), ("127.0.0.1", link.port))
        link.drain(0.3)
        [cmd] = vehicle.received()
        assert cmd.get_type() == "COMMAND_LONG" and not cmd.get_msgbuf()[2] & 1
        assert Codec(3, 1, key).decode(bytes(cmd.get_msgbuf())) == []  # as the vehicle judges it: refused
        assert "not signed with the flight's key: refused" in events[-1]["what"]
        signed_user = Endpoint(*USER, key)
        signed_user.sock.close()
        signed_user.sock = user.sock  # the same address, now with the key
        signed_user.send(command(3, 1), ("127.0.0.1", link.port))
        link.drain(0.3)
        [cmd] = vehicle.received()
        assert len(Codec(3, 1, key).decode(bytes(cmd.get_msgbuf()))) == 1
        assert "refused" not in events[-1]["what"]
    finally:
        user.close()
        vehicle.close()
        link.close()
