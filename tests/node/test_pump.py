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


def test_a_follower_back_from_its_hold_does_not_wait_for_a_state_its_leader_has_sent():
    """Lockstep after a hold: while a follower's vehicle flies its own hold,
    the simulator does not wait for it, and its leader runs steps ahead. Back
    in offboard, the follower's next step is one its leader had already
    published when the follower last looked. The wait once asked for a state
    newer than that one -- which the leader sends only after the simulator's
    next step, which waits for the follower's command: the whole flight held
    for ever (a scheduled formation change, t = 45 s and 56 s). The state of
    this step it has is current; a newer one is still waited for."""
    import threading

    import numpy as np

    from companion.mav.protocol import Role
    from companion.node.control_step import LeaderData

    options = CompanionOptions(
        sysid=2,
        vehicle=parse_address("udpout:127.0.0.1:9"),
        listen=parse_address("udpin:127.0.0.1:0"),
        network=(),
        scenario=quiet_scenario(2),
        lockstep=True,
    )
    companion = Companion(options, *open_sockets(options))
    role = Role(1, (1,), (4.0, 3.14159, 0.0, 0.0))
    x = np.zeros(12)
    net, v = companion.net, companion.vehicle

    def wait_at(t_us: int, timeout: float = 30.0) -> bool:
        """Whether the wait for the leaders at our step t_us returned (within a bound)."""
        v.t_us = t_us
        net.peer_heard[1] = time.monotonic() + 3600.0  # alive throughout
        th = threading.Thread(target=companion._wait_for_leaders, args=(role,))
        th.start()
        th.join(timeout)
        return not th.is_alive()

    try:
        net.peers[1] = LeaderData(1_000_000, x)  # the leader ran ahead to t = 1.00 s
        assert wait_at(990_000)  # our step 0.99 s: its state is newer
        # Back from the hold: our step 1.00 s, the leader's state of 1.00 s is the one seen last.
        assert wait_at(1_000_000)
        # The next step: the leader's state of 1.01 s is still to come, and is waited for.
        v.t_us = 1_010_000
        th = threading.Thread(target=companion._wait_for_leaders, args=(role,))
        th.start()
        th.join(0.3)
        assert th.is_alive()
        net.peers[1] = LeaderData(1_010_000, x)
        th.join(30.0)
        assert not th.is_alive()
    finally:
        companion.stop()
        companion.close()
