"""The companion's wait for its leaders reads the network alone, and waits."""

from __future__ import annotations

import socket
import time

from support.sitl import quiet_scenario

from companion.mav.codec import Codec, mav
from companion.mav.link import parse_address
from companion.node.process import Companion, CompanionOptions, open_sockets


def test_the_wait_for_leaders_sleeps_while_a_vehicle_datagram_waits():
    """In lockstep a follower waits for its leaders' states with the network
    alone in view. A datagram from its vehicle that came meanwhile (a start
    gate repeats the t = 0 state at the control rate) is left for after the
    wait; it once woke every look at the network at once, and the wait spun
    on a core for as long as the leaders took. Now each look sleeps its
    timeout, and the datagram is there for the next full read."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    try:
        options = CompanionOptions(
            sysid=2,
            vehicle=parse_address(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}"),
            listen=parse_address("udpin:127.0.0.1:0"),
            network=(),
            scenario=quiet_scenario(2),
            lockstep=True,
        )
        companion = Companion(options, *open_sockets(options))
        try:
            ap = Codec(2, 1)
            state = ap.encode_values(mav.MAVLink_attitude_message, 10, 0.01, 0.02, 0.3, 0.001, 0.002, 0.003)
            state += ap.encode_values(mav.MAVLink_local_position_ned_message, 10, 1.0, 2.0, -10.0, 0.1, 0.2, 0.3)
            companion.vehicle.request_streams()  # its first datagram out gives its socket a port
            vehicle.sendto(state, ("127.0.0.1", companion.vehicle.link.sock.getsockname()[1]))
            time.sleep(0.05)  # delivered (loopback)
            looks, timeout = 4, 0.05
            start = time.monotonic()
            for _ in range(looks):
                assert companion._pump(timeout, network_only=True) is False
            # A lower bound: a busy machine only takes longer.
            assert time.monotonic() - start >= looks * timeout * 0.9
            assert companion.vehicle.x is None  # not read during the wait
            assert companion._pump(0.5) is True  # ... but right after it
            assert companion.vehicle.last_ms == 10
        finally:
            companion.close()
    finally:
        vehicle.close()
