"""The formation network: peers' states in, ours out (the socket is handed in).

One UDP socket carries it all: the peers' ODOMETRY (each companion publishes
its state at the control rate to whoever subscribed with
SET_MESSAGE_INTERVAL) and, in the same datagram, the plan it shares
(TRAJECTORY_REPRESENTATION_BEZIER, when it has one to share), heartbeats, the ground station's role commands, and
our status to every ``--network`` entry and every ground station heard.

Wall time (``now``) only keeps liveness here: when to renew a subscription,
when a subscriber or a ground station has gone. What the numerics use -- a
peer's state and its time stamp -- is data, never a clock.
"""

from __future__ import annotations

import math
import socket
from collections import Counter
from collections.abc import Iterable

import numpy as np

from companion.core.plan import Plan
from companion.mav.codec import Codec, mav
from companion.mav.link import Address
from companion.mav.protocol import (
    COMPANION_COMPID,
    ROLE_COMMAND,
    ack,
    bezier_to_plan,
    bezier_values,
    odometry_to_state,
    odometry_values,
    plan_from_bezier,
    state_from_odometry,
)
from companion.node.control_step import LeaderData

GCS_TIMEOUT_S = 5.0  # MAVProxy and QGC send heartbeats at 1 Hz
SUBSCRIBE_EVERY_S = 1.0  # a subscription is renewed this often ...
SUBSCRIPTION_S = 5.0  # ... and lapses this long after the last ask
MAX_DATAGRAMS_PER_PUMP = 256  # a flood cannot stall a step


class FormationNetwork:
    """Peers' states (``peers``), their addresses, our subscribers, and the
    ground stations heard. ``receive`` returns the commands addressed to the
    companion itself (roles, requests) for its caller to answer."""

    def __init__(
        self,
        sock: socket.socket,
        codec: Codec,
        sysid: int,
        network: Iterable[Address],
        period_s: float,
        epoch_us: int = 0,
    ) -> None:
        self.sock = sock
        self.codec = codec
        self.sysid = sysid
        self.network = [a.sockaddr for a in network]
        self.period = period_s
        # States go out stamped in Unix µs (GPS time) in a real fleet, time
        # since boot in an ideal one (epoch 0); inside, times count from the
        # group epoch (``LeaderData.t_us``, ``own``).
        self.epoch_us = int(epoch_us)
        self.counters: Counter[str] = Counter()
        self.peers: dict[int, LeaderData] = {}  # the last state of every peer heard, by system id
        self.peer_heard: dict[int, float] = {}  # wall time of any valid frame from a peer companion
        self.peer_addr: dict[int, tuple[str, int]] = {}  # companions heard, by system id
        self.peer_cstate: dict[int, int] = {}  # each peer companion's state, from its heartbeat
        self.known: set[int] = set()  # system ids heard publishing a state
        self.gcs_addrs: dict[tuple[str, int], float] = {}  # ground stations heard, until silent GCS_TIMEOUT_S
        self.gcs_network: set[tuple[str, int]] = set()  # addresses that turned out to be ground stations
        # Ground stations newly heard by their HEARTBEAT (not --network
        # entries): each is sent one status report at once (``take_new_ground``).
        self.new_ground: list[tuple[str, int]] = []
        self.subscribers: dict[tuple[str, int], float] = {}  # who asked for our state stream, until when
        self.own: tuple[np.ndarray, int] | None = None  # our last state and its time [µs]
        self.plans: dict[int, Plan] = {}  # the newest plan every peer shared, by system id
        self.plan: Plan | None = None  # ours, sent with each state while set (the caller sets it)
        self.next_subscribe = 0.0

    # ------------------------------------------------------------ sending

    def send(self, msg, addr: tuple[str, int]) -> None:
        self.send_bytes(self.codec.encode(msg), addr)

    def send_bytes(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            self.counters["tx_errors"] += 1

    def broadcast(self, data: bytes, ground_only: bool = False) -> None:
        """To every --network entry and every ground station heard. With
        ``ground_only`` (status, texts) not to entries known to be other
        companions: a follower gets its leaders' states by subscription, and
        5 Hz of status to every peer would make the group's traffic grow as
        N^2 (the 48-helicopter benchmark decoded ~4,700 status messages per
        second per companion before this)."""
        peers = set(self.peer_addr.values()) - self.gcs_network if ground_only else set()
        sent = set()
        for a in self.network + list(self.gcs_addrs):
            if a in sent or a in peers:
                continue
            sent.add(a)
            self.send_bytes(data, a)

    def text(self, severity: int, text: str, addr: tuple[str, int] | None = None) -> None:
        """A STATUSTEXT to the ground (MAVLink carries 50 characters)."""
        msg = mav.MAVLink_statustext_message(severity, text[:50].encode())
        if addr is not None:
            self.send(msg, addr)
        self.broadcast(self.codec.encode(msg), ground_only=True)

    def publish(self, x: np.ndarray, t_us: int, now: float) -> None:
        """Our state at the control rate, to whoever subscribed to it (its
        followers, neighbours for collision avoidance, a curious ground
        station) with SET_MESSAGE_INTERVAL for ODOMETRY."""
        self.own = (x, t_us)
        data = self._state_frames(x, t_us)
        for addr, until in list(self.subscribers.items()):
            if now > until:
                del self.subscribers[addr]
                continue
            self.send_bytes(data, addr)

    def _state_frames(self, x: np.ndarray, t_us: int) -> bytes:
        """Our state's ODOMETRY and our plan's frame, for one datagram."""
        odometry = odometry_values(x, t_us + self.epoch_us)
        return self.codec.encode_values(mav.MAVLink_odometry_message, *odometry) + self._plan_frame()

    def _plan_frame(self) -> bytes:
        """Our plan's frame to go in the state's datagram (b"" without one):
        one datagram, so a follower that has a state has the plan sent with
        it -- lockstep needs no second wait, and a lost datagram loses both."""
        if self.plan is None:
            return b""
        t_us = round(self.plan.t_s * 1e6) + self.epoch_us
        return self.codec.encode_values(
            mav.MAVLink_trajectory_representation_bezier_message, *bezier_values(self.plan, t_us)
        )

    def subscribe(self, wanted: set[int], now: float, force: bool = False) -> None:
        """Ask each peer in ``wanted`` for its state stream; renewed every
        second, it lapses 5 s after the last ask. ``force``: now, whenever
        the last ask was (a peer just heard for the first time)."""
        if not wanted or (now < self.next_subscribe and not force):
            return
        self.next_subscribe = now + SUBSCRIBE_EVERY_S
        for sysid in sorted(wanted):
            addr = self.peer_addr.get(sysid)
            if addr is not None:
                self.send(
                    mav.MAVLink_command_long_message(
                        sysid,
                        COMPANION_COMPID,
                        mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                        0,
                        mav.MAVLINK_MSG_ID_ODOMETRY,
                        self.period * 1e6,
                        0,
                        0,
                        0,
                        0,
                        0,
                    ),
                    addr,
                )

    def expire(self, now: float) -> None:
        """Forget ground stations that went away (every 'heliform-gcs status' is a new port)."""
        for a in [a for a, heard in self.gcs_addrs.items() if now - heard > GCS_TIMEOUT_S]:
            del self.gcs_addrs[a]

    # ------------------------------------------------------------ receiving

    def _peer_state(self, src: int, time_usec: int, x: np.ndarray | None) -> bool:
        """A peer's ODOMETRY as a state (None: refused, counted); True if used."""
        if x is None:
            self.counters["rejected_peer_state"] += 1
            return False
        prev = self.peers.get(src)
        t_us = int(time_usec) - self.epoch_us
        if prev is None or t_us > prev.t_us:
            self.peers[src] = LeaderData(t_us, x)
        self.known.add(src)
        return True

    def _peer_plan(self, src: int, plan: Plan | None) -> bool:
        """A peer's shared plan (None: refused, counted); True if used."""
        if plan is None:
            self.counters["rejected_peer_plan"] += 1
            return False
        prev_plan = self.plans.get(src)
        if prev_plan is None or plan.t_s > prev_plan.t_s:
            self.plans[src] = plan
        return True

    def _heard(self, src: int, compid: int, addr: tuple[str, int], now: float) -> None:
        """A peer's address is learnt from a frame that was used, not from any valid one."""
        if compid == COMPANION_COMPID and src != self.sysid:
            self.peer_heard[src] = now
            if src not in self.peer_addr:
                self.peer_addr[src] = addr
                self.next_subscribe = 0.0

    def drain(self, now: float) -> list[tuple[object, tuple[str, int]]]:
        """Every datagram waiting on the socket; returns what ``receive`` returns."""
        out = []
        for _ in range(MAX_DATAGRAMS_PER_PUMP):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from a peer that left
                self.counters["rx_errors"] += 1
                break
            out += self.receive(data, addr, now)
        return out

    def receive(self, data: bytes, addr: tuple[str, int], now: float) -> list[tuple[object, tuple[str, int]]]:
        """Handle one datagram: peers' states, subscriptions, ground-station
        heartbeats. Returns the (message, address) of the role commands and
        of the commands for this companion that the network does not answer
        itself, for the caller."""
        out = []
        fast = self.codec.peer_state(data)
        if fast is not None:  # a peer's usual state datagram: the loop's steps, without messages
            src, compid, (time_usec, *odometry), plan = fast
            if src != self.sysid:
                used = self._peer_state(src, time_usec, state_from_odometry(*odometry))
                if plan is not None:
                    used = self._peer_plan(src, plan_from_bezier(*plan, self.epoch_us)) or used
                if used:
                    self._heard(src, compid, addr, now)
            return out
        for m in self.codec.decode(data):
            src = m.get_srcSystem()
            kind = m.get_type()
            if kind == "ODOMETRY":
                if src == self.sysid or not self._peer_state(src, m.time_usec, odometry_to_state(m)):
                    continue
            elif (
                kind == "TRAJECTORY_REPRESENTATION_BEZIER"
                and src != self.sysid
                and not self._peer_plan(src, bezier_to_plan(m, self.epoch_us))
            ):
                continue
            self._heard(src, m.get_srcComponent(), addr, now)
            if kind == "COMMAND_LONG":
                if m.command == ROLE_COMMAND:
                    self.ground_station(addr, now)
                    out.append((m, addr))
                elif m.target_system == self.sysid and m.target_component == COMPANION_COMPID:
                    if m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                        self._interval(m, addr, now)
                    else:
                        out.append((m, addr))
                elif (
                    m.command == mav.MAV_CMD_REQUEST_MESSAGE
                    and m.target_system in (0, self.sysid)
                    and m.target_component in (0, COMPANION_COMPID)
                ):
                    out.append((m, addr))  # a readiness probe may be broadcast
            elif kind == "TIMESYNC" and m.get_srcComponent() == COMPANION_COMPID and src != self.sysid:
                out.append((m, addr))  # the group clock without GPS time (groupclock.TimeSync)
            elif kind == "HEARTBEAT" and m.type == mav.MAV_TYPE_GCS:
                if addr not in self.gcs_addrs and addr not in self.network and addr not in self.new_ground:
                    self.new_ground.append(addr)
                self.ground_station(addr, now)
            elif kind == "HEARTBEAT" and m.get_srcComponent() == COMPANION_COMPID and src != self.sysid:
                self.peer_cstate[src] = m.custom_mode
        return out

    def take_new_ground(self) -> list[tuple[str, int]]:
        """The ground stations first heard since the last call ('heliform-gcs
        status' asks with a HEARTBEAT and listens a moment: it must not wait
        for the next report of a clock that may stand still)."""
        new, self.new_ground = self.new_ground, []
        return new

    def ground_station(self, addr: tuple[str, int], now: float) -> None:
        self.gcs_addrs[addr] = now
        self.gcs_network.add(addr)

    def _interval(self, m, addr: tuple[str, int], now: float) -> None:
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if m.param1 != mav.MAVLINK_MSG_ID_ODOMETRY:  # a float field; NaN or inf is no message id
            self.send(ack(m.command, mav.MAV_RESULT_UNSUPPORTED, 0, src, comp), addr)
            return
        if m.param2 < 0:
            self.subscribers.pop(addr, None)
        else:
            fresh = addr not in self.subscribers
            self.subscribers[addr] = now + SUBSCRIPTION_S
            if fresh and self.own is not None:
                # A new follower gets the current state at once (lockstep: it may be
                # waiting for it), encoded anew: with signing, the same bytes again
                # would be a replay to a follower that had them before its lapse.
                x, t_us = self.own
                self.send_bytes(self._state_frames(x, t_us), addr)
        self.send(ack(m.command, mav.MAV_RESULT_ACCEPTED, 0, src, comp), addr)

    def alive(self, sysid: int, now: float, within_s: float) -> bool:
        """Whether the peer companion was heard (any valid frame) in the last ``within_s`` wall seconds."""
        return now - self.peer_heard.get(sysid, -math.inf) <= within_s


__all__ = ["GCS_TIMEOUT_S", "FormationNetwork"]
