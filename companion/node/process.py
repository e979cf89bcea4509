"""The companion process: one helicopter, its controller, its links.

One thread, one loop (``Companion.run``). Each time the vehicle's state of a
new step arrives (ATTITUDE + LOCAL_POSITION_NED with the same time stamp):

1. publish it to the formation network (ODOMETRY, the vehicle's time);
2. in lockstep, wait (bounded) until every leader's state of the same step
   has arrived, so a whole flight is deterministic;
3. forecast the leaders over the horizon (constant velocity and yaw rate,
   shifted by the data's age), or sample the path for the group leader;
4. one controller update, and SET_ACTUATOR_CONTROL_TARGET stamped with the
   state's time -- never a command without a fresh state.

Around it: roles from the ground station (``protocol.py``), status at 5 Hz,
the takeover (stream, arm, OFFBOARD, with retries), and the faults of
issue 4: a leader's data too old -> the vehicle's own hover-hold until it
returns; a non-finite or exploding residual -> hover-hold, controller reset,
rejoin; the vehicle silent -> report and keep trying.
"""

from __future__ import annotations

import json
import math
import selectors
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from companion.config.scenario import Scenario
from companion.core.design import make_controller
from companion.core.formation import L_L, TRACK, error_into, formation_output
from companion.core.path import VirtualLeader
from companion.core.prediction import constant_velocity_forecast
from companion.core.target import FormationTarget
from companion.core.warmup import warm_up
from companion.mav.actuators import input_to_controls
from companion.mav.codec import Codec, mav
from companion.mav.link import Address, udp_socket
from companion.mav.protocol import (
    COMPANION_COMPID,
    FLYING,
    HOLD_LEADER_LOST,
    HOLD_REINIT,
    REASONS,
    ROLE_COMMAND,
    STATE_NAMES,
    VEHICLE_LOST,
    WAITING,
    Role,
    RoleError,
    ack,
    odometry_to_state,
    role_from_command,
    state_to_odometry,
    validate_role,
)
from companion.mav.signing import Signing

HOVER_HOLD, OFFBOARD = 1, 2  # the vehicle's custom modes (docs/sitl.md)
GCS_TIMEOUT_S = 5.0  # MAVProxy and QGC send heartbeats at 1 Hz


@dataclass
class CompanionOptions:
    sysid: int
    vehicle: Address
    listen: Address
    network: tuple[Address, ...]
    scenario: Scenario
    lockstep: bool = False
    leader_timeout_s: float = 0.5  # older leader data: hold
    lockstep_wait_s: float = 2.0  # wall seconds to wait for a leader's state of this step
    vehicle_timeout_s: float = 1.0  # no state for this long: report the link lost
    status_hz: float = 5.0
    residual_limit: float = 1e5  # |F| beyond this (or non-finite): re-initialize
    initial_role: Role | None = None
    known_sysids: tuple[int, ...] = ()
    collision_radius_m: float | None = None  # None: the controller config's
    signing: Signing | None = None  # MAVLink 2 signing on both links (docs/security.md)


def _float32(v: float) -> float:
    """A value a float32 field can carry: beyond its range, +-inf (a
    diverging residual of 1e76 made pack() raise and the companion exit)."""
    v = float(v)
    return math.copysign(math.inf, v) if math.isfinite(v) and abs(v) > FLOAT32_MAX else v


FLOAT32_MAX = 3.4028234663852886e38


@dataclass
class LeaderData:
    t_us: int
    x: np.ndarray
    wall: float


@dataclass
class LoopStats:
    latencies_us: list = field(default_factory=list)
    solve_us: list = field(default_factory=list)
    deadline_misses: int = 0

    def summary(self, period_s: float) -> dict:
        lat = np.array(self.latencies_us) if self.latencies_us else np.array([math.nan])
        sol = np.array(self.solve_us) if self.solve_us else np.array([math.nan])
        return {
            "updates": len(self.latencies_us),
            "latency_median_us": float(np.median(lat)),
            "latency_p99_us": float(np.percentile(lat, 99)),
            "solve_median_us": float(np.median(sol)),
            "solve_p99_us": float(np.percentile(sol, 99)),
            "deadline_misses": self.deadline_misses,
            "period_us": period_s * 1e6,
        }


class Companion:
    def __init__(self, options: CompanionOptions) -> None:
        self.o = options
        sc = options.scenario
        self.params = sc.params
        self.config = sc.controller
        self.period = 1.0 / sc.control_rate_hz
        self.codec = Codec(options.sysid, COMPANION_COMPID, options.signing)
        self.vehicle_sock = udp_socket(None)
        self.net_sock = udp_socket(options.listen.sockaddr)
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.vehicle_sock, selectors.EVENT_READ, "vehicle")
        self.sel.register(self.net_sock, selectors.EVENT_READ, "net")
        self.counters: Counter[str] = Counter()
        self.loop = LoopStats()
        self.path = VirtualLeader(sc.path) if sc.path is not None else None
        self.known = set(options.known_sysids or sc.sysids)
        # Vehicle side.
        self.pending: dict[int, list] = {}
        self.last_ms = -1
        self.x: np.ndarray | None = None
        self.t = 0.0
        self.state_wall = -math.inf
        self.link_wall = -math.inf
        self.vehicle_mode = -1
        self.vehicle_armed = False
        self.vehicle_heard = -math.inf
        self.want_mode = OFFBOARD
        self.last_request = -math.inf
        # Formation side.
        self.leaders: dict[int, LeaderData] = {}
        self.role: Role | None = None
        self.pending_role: Role | None = None
        self._retry_t: float | None = None
        self.role_t0 = 0.0  # the path's time origin for TRACK
        self.controller = None
        self.state = WAITING
        self.hold_since = -math.inf
        self.last_stats = None
        self.last_error = np.full(4, math.nan)
        self.last_update_t: float | None = None
        # Ground stations heard (heartbeat, role command), until silent for GCS_TIMEOUT_S.
        self.gcs_addrs: dict[tuple[str, int], float] = {}
        self._gcs_network: set[tuple[str, int]] = set()  # --network entries that turned out to be ground stations
        self.peer_addr: dict[int, tuple[str, int]] = {}  # companions heard on the network, by system id
        self.subscribers: dict[tuple[str, int], float] = {}  # who asked for our state stream, until when
        self._last_state_frame: bytes | None = None
        self._next_subscribe = 0.0
        self._stop = False
        self._next_heartbeat = 0.0
        self._next_status = 0.0
        self._u_trim = self.params.hover_input.copy()
        self.warmup_s = warm_up(self.params, self.config, self.period)
        if options.initial_role is not None:
            self.set_role(validate_role(options.initial_role, options.sysid, self.known))

    # ------------------------------------------------------------ roles

    def set_role(self, role: Role) -> None:
        """Fly ``role`` from now; a transition moves the desired values smoothly.

        A role with new leaders waits (``pending_role``) until their states
        have come in, so that its transition can start from the geometry
        flown now; the old role flies meanwhile."""
        if role.same_as(self.role):
            self.pending_role = None
            return
        new_leaders = self.role is None or role.leaders != self.role.leaders
        if new_leaders and role.transition_s > 0 and not all(s in self.leaders for s in role.leaders):
            # Also a first role with a transition (a restarted companion sent
            # back to its slot): the move starts from where it is, measured.
            self.pending_role = role
            self._next_subscribe = 0.0
            return
        self.pending_role = None
        desired = np.array(role.desired, dtype=float)
        sep = None
        if role.scheme == L_L:
            a, b = (self.leaders.get(s) for s in role.leaders)
            if a is not None and b is not None:
                sep = float(np.linalg.norm(a.x[:3] - b.x[:3]))
        if (
            self.controller is not None
            and self.role is not None
            and role.scheme == self.role.scheme
            and role.leaders == self.role.leaders
        ):
            target = self.controller.target.transition_to(desired, self.t, role.transition_s)
            problem = make_controller(self.params, self.config, role.scheme, desired, sep).ocp
            self.controller.set_problem(problem, target)
        else:
            self.controller = make_controller(self.params, self.config, role.scheme, desired, sep)
            if role.scheme == TRACK:
                self.role_t0 = self.t if self.x is not None else 0.0
            start = self._measure(role) if role.transition_s > 0 else None
            if start is not None:
                # A new scheme or new leaders: move from the geometry flown now,
                # measured in the new scheme, to the new desired values.
                target = FormationTarget(role.scheme, desired, start=start, t_start=self.t, duration=role.transition_s)
                self.controller.set_target(target)
        self.role = role
        self.counters["roles_taken"] += 1
        if self.x is not None and self.last_update_t is None:
            # The first role came after the first state: solve that state now.
            # While the clock stands still (a lockstep start gate) no new
            # state comes, and the vehicle will not go OFFBOARD before it
            # has a command: without this the start waited for its timeout.
            self._retry_t = self.t
        self.want_mode = OFFBOARD

    def _measure(self, role: Role) -> np.ndarray | None:
        """The role's outputs at the current state and leader data, if known."""
        if self.x is None or role.scheme == TRACK:
            return None
        leaders = [self.leaders.get(s) for s in role.leaders]
        if any(d is None for d in leaders):
            return None
        y, _ = formation_output(
            role.scheme, self.x, np.array([d.x for d in leaders]), self.params, self.config.yaw_relative
        )
        return y

    def _handle_role(self, msg, addr) -> None:
        if msg.target_system != self.o.sysid or msg.target_component not in (0, COMPANION_COMPID):
            self.counters["wrong_target"] += 1
            return
        try:
            role = validate_role(role_from_command(msg), self.o.sysid, self.known)
            if role.scheme == TRACK and self.path is None:
                raise RoleError("no path in the configuration")
            if self.pending_role is None or not role.same_as(self.pending_role):
                self.set_role(role)
            result, code = mav.MAV_RESULT_ACCEPTED, 0
        except RoleError as exc:
            result, code = mav.MAV_RESULT_DENIED, exc.code
            self.counters["roles_refused"] += 1
            self._text(mav.MAV_SEVERITY_WARNING, f"role refused: {exc}", addr)
        self._send(ack(ROLE_COMMAND, result, code, msg.get_srcSystem(), msg.get_srcComponent()), addr)

    # ------------------------------------------------------------ io

    def _send(self, msg, addr: tuple[str, int], sock=None) -> None:
        try:
            (sock or self.net_sock).sendto(self.codec.encode(msg), addr)
        except OSError:
            self.counters["tx_errors"] += 1

    def _to_vehicle(self, msg) -> None:
        try:
            self.vehicle_sock.sendto(self.codec.encode(msg), self.o.vehicle.sockaddr)
        except OSError:
            self.counters["tx_errors"] += 1

    def _broadcast(self, data: bytes, ground_only: bool = False) -> None:
        """To every --network entry and every ground station heard. With
        ``ground_only`` (status, texts) not to entries known to be other
        companions: a follower gets its leaders' states by subscription, and
        5 Hz of status to every peer would make the group's traffic grow as
        N^2 (the 48-helicopter benchmark decoded ~4,700 status messages per
        second per companion before this)."""
        peers = set(self.peer_addr.values()) - self._gcs_network if ground_only else set()
        sent = set()
        for a in [n.sockaddr for n in self.o.network] + list(self.gcs_addrs):
            if a in sent or a in peers:
                continue
            sent.add(a)
            try:
                self.net_sock.sendto(data, a)
            except OSError:
                self.counters["tx_errors"] += 1

    def _publish_state(self, data: bytes) -> None:
        """The state at the control rate, to whoever subscribed to it (its
        followers, neighbours for collision avoidance, a curious ground
        station) with SET_MESSAGE_INTERVAL for ODOMETRY."""
        self._last_state_frame = data
        now = time.monotonic()
        for addr, until in list(self.subscribers.items()):
            if now > until:
                del self.subscribers[addr]
                continue
            try:
                self.net_sock.sendto(data, addr)
            except OSError:
                self.counters["tx_errors"] += 1

    def _subscribe(self, now: float) -> None:
        """Ask each leader (and neighbour, for collision avoidance) for its
        state stream; renewed every second, it lapses 5 s after the last ask."""
        if (self.role is None and self.pending_role is None) or now < self._next_subscribe:
            return
        self._next_subscribe = now + 1.0
        wanted = set(self.role.leaders) if self.role is not None else set()
        if self.pending_role is not None:
            wanted |= set(self.pending_role.leaders)
        if self.config.collision_weight > 0:
            wanted |= set(self.peer_addr)
        for sysid in wanted:
            addr = self.peer_addr.get(sysid)
            if addr is not None:
                self._send(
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

    def _handle_interval(self, m, addr) -> None:
        if int(m.param1) != mav.MAVLINK_MSG_ID_ODOMETRY:
            self._send(ack(m.command, mav.MAV_RESULT_UNSUPPORTED, 0, m.get_srcSystem(), m.get_srcComponent()), addr)
            return
        if m.param2 < 0:
            self.subscribers.pop(addr, None)
        else:
            fresh = addr not in self.subscribers
            self.subscribers[addr] = time.monotonic() + 5.0
            if fresh and self._last_state_frame is not None:
                # A new follower gets the current state at once (lockstep: it may be
                # waiting for it), encoded anew: with signing, the same bytes again
                # would be a replay to a follower that had them before its lapse.
                try:
                    self.net_sock.sendto(self.codec.encode(state_to_odometry(self.x, round(self.t * 1e6))), addr)
                except OSError:
                    self.counters["tx_errors"] += 1
        self._send(ack(m.command, mav.MAV_RESULT_ACCEPTED, 0, m.get_srcSystem(), m.get_srcComponent()), addr)

    def _text(self, severity: int, text: str, addr=None) -> None:
        msg = mav.MAVLink_statustext_message(severity, text[:50].encode())
        if addr is not None:
            self._send(msg, addr)
        self._broadcast(self.codec.encode(msg), ground_only=True)

    def _pump(self, timeout: float) -> bool:
        """Handle what arrives within ``timeout``; True if a new own state came."""
        new_state = False
        for key, _ in self.sel.select(timeout=max(timeout, 0.0)):
            sock = key.fileobj
            for _ in range(256):
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self.counters["rx_errors"] += 1
                    break
                if key.data == "vehicle":
                    new_state |= self._from_vehicle(data, addr)
                else:
                    self._from_network(data, addr)
        return new_state

    def _from_vehicle(self, data: bytes, addr: tuple[str, int]) -> bool:
        new = False
        if addr != self.o.vehicle.sockaddr:  # the vehicle socket hears its vehicle only
            self.counters["rejected_not_vehicle"] += 1
            return False
        for m in self.codec.decode(data):
            if m.get_srcSystem() != self.o.sysid:
                continue
            kind = m.get_type()
            if kind in ("ATTITUDE", "LOCAL_POSITION_NED"):
                ms = m.time_boot_ms
                # The link is alive even when the simulated clock stands still
                # (a lockstep start gate repeats t = 0): only a new time is a new state.
                self.link_wall = time.monotonic()
                if ms <= self.last_ms:
                    continue
                slot = self.pending.setdefault(ms, [None, None])
                slot[0 if kind == "LOCAL_POSITION_NED" else 1] = m
                if slot[0] is not None and slot[1] is not None:
                    lpn, att = slot
                    x = np.array(
                        [
                            lpn.x,
                            lpn.y,
                            lpn.z,
                            lpn.vx,
                            lpn.vy,
                            lpn.vz,
                            att.roll,
                            att.pitch,
                            att.yaw,
                            att.rollspeed,
                            att.pitchspeed,
                            att.yawspeed,
                        ],
                        dtype=float,
                    )
                    if not np.all(np.isfinite(x)):
                        self.counters["rejected_state"] += 1
                        del self.pending[ms]
                        continue
                    self.x = x
                    self.t = ms / 1000.0
                    self.last_ms = ms
                    self.state_wall = time.monotonic()
                    self.pending = {k: v for k, v in self.pending.items() if k > ms}
                    new = True
            elif kind == "HEARTBEAT":
                self.vehicle_mode = m.custom_mode
                self.vehicle_armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self.vehicle_heard = time.monotonic()
            elif kind == "STATUSTEXT":
                self.counters["vehicle_texts"] += 1
        return new

    def _from_network(self, data: bytes, addr: tuple[str, int]) -> None:
        for m in self.codec.decode(data):
            src = m.get_srcSystem()
            kind = m.get_type()
            if kind == "ODOMETRY":
                if src == self.o.sysid:
                    continue
                x = odometry_to_state(m)
                if x is None:
                    self.counters["rejected_peer_state"] += 1
                    continue
                prev = self.leaders.get(src)
                if prev is None or m.time_usec > prev.t_us:
                    self.leaders[src] = LeaderData(int(m.time_usec), x, time.monotonic())
                self.known.add(src)
            # A peer's address is learnt from a frame that was used, not from any valid one.
            if m.get_srcComponent() == COMPANION_COMPID and src != self.o.sysid and src not in self.peer_addr:
                self.peer_addr[src] = addr
                self._next_subscribe = 0.0
            if kind == "ODOMETRY":
                continue
            if kind == "COMMAND_LONG":
                if m.command == ROLE_COMMAND:
                    self.gcs_addrs[addr] = time.monotonic()
                    self._gcs_network.add(addr)
                    self._handle_role(m, addr)
                elif m.target_system == self.o.sysid and m.target_component == COMPANION_COMPID:
                    if m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                        self._handle_interval(m, addr)
                    else:
                        self._send(ack(m.command, mav.MAV_RESULT_UNSUPPORTED, 0, src, m.get_srcComponent()), addr)
            elif kind == "HEARTBEAT" and m.type == mav.MAV_TYPE_GCS:
                self.gcs_addrs[addr] = time.monotonic()
                self._gcs_network.add(addr)

    # ------------------------------------------------------------ control

    def _leader_inputs(self, n_steps: int, dtau: float):
        """(nodes, rates, ages_s) of the role's leaders, or None if any is stale."""
        if self.role.scheme == TRACK:
            tp = self.t - self.role_t0
            nodes = self.path.states(tp + dtau * np.arange(n_steps + 1))[None]
            rates = np.zeros_like(nodes)
            rates[0, :, 0:3] = nodes[0, :, 3:6]
            rates[0, :, 8] = nodes[0, :, 11]
            return nodes, rates, [0.0]
        states, ages = [], []
        for s in self.role.leaders:
            d = self.leaders.get(s)
            if d is None:
                return None
            age = self.t - d.t_us * 1e-6
            if age > self.o.leader_timeout_s:
                return None
            states.append(d.x)
            ages.append(max(age, 0.0))
        nodes, rates = constant_velocity_forecast(np.array(states), n_steps, dtau, np.array(ages))
        return nodes, rates, ages

    def _leader_inputs_ready(self) -> bool:
        if self.role is None or self.role.scheme == TRACK:
            return True
        t_us = round(self.t * 1e6)
        return all(
            s in self.leaders and self.leaders[s].t_us >= t_us - self.o.leader_timeout_s * 1e6
            for s in self.role.leaders
        )

    def _wait_for_leaders(self) -> None:
        """Lockstep: each leader's state of this step, or give up after a bound."""
        if self.role is None or self.role.scheme == TRACK:
            return
        t_us = round(self.t * 1e6)
        end = time.monotonic() + self.o.lockstep_wait_s
        while True:
            missing = [s for s in self.role.leaders if self.leaders.get(s) is None or self.leaders[s].t_us < t_us]
            if not missing:
                return
            remaining = end - time.monotonic()
            if remaining <= 0:
                self.counters["lockstep_leader_misses"] += 1
                return
            self._subscribe(time.monotonic())  # the first step: the stream may not be asked for yet
            self._pump(min(remaining, 0.05))

    def _obstacles(self, n_steps: int, dtau: float) -> np.ndarray | None:
        if self.config.collision_weight <= 0:
            return None
        others = [d for s, d in self.leaders.items() if s != self.o.sysid and self.t - d.t_us * 1e-6 <= 1.0]
        if not others:
            return None
        ages = np.array([max(self.t - d.t_us * 1e-6, 0.0) for d in others])
        nodes, _ = constant_velocity_forecast(np.array([d.x for d in others]), n_steps, dtau, ages)
        return np.ascontiguousarray(nodes[:, :, :3])

    def _control(self, received: float) -> None:
        """One step from a fresh state: publish, wait, solve, command."""
        self._publish_state(self.codec.encode(state_to_odometry(self.x, round(self.t * 1e6))))
        if self.role is None:
            return
        if self.o.lockstep:
            self._wait_for_leaders()
        ocp = self.controller.ocp
        inputs = self._leader_inputs(ocp.n_steps, ocp.dtau)
        stamp_ms = round(self.t * 1000)
        if inputs is None:
            if self.state != WAITING or all(s in self.leaders for s in self.role.leaders):
                # Lost: data that came and then went stale. Before every leader
                # has been heard once (the subscription still crossing a slow or
                # lossy link) nothing was lost, and the takeover waits for them
                # (_housekeeping): the vehicle is still in its own hover-hold.
                self._hold(HOLD_LEADER_LOST)
            self._command(self._u_trim, stamp_ms)
            self._retry_t = self.t  # solve this step again if its leader data still comes
            return
        self._retry_t = None
        nodes, rates, ages = inputs
        if self.state in (HOLD_LEADER_LOST, HOLD_REINIT):
            if self.state == HOLD_LEADER_LOST or time.monotonic() - self.hold_since > 0.5:
                self._rejoin()
            else:
                self._command(self._u_trim, stamp_ms)
                return
        dt = self.period if self.last_update_t is None else max(self.t - self.last_update_t, 1e-4)
        # After lost states or a stalled process the step since the last update
        # is longer; the continuation U += dt dU contracts F by (1 - zeta dt)
        # (Eq. (28) discretized), which overshoots beyond zeta dt = 1 and
        # diverges beyond 2: a 0.2 s gap in a transient took |F| past 1e5.
        # One step of 1/zeta removes the whole residual, so none needs more
        # (nor more than the control period, where that is the longer). The
        # disturbance observer, which takes the same dt, then reads one longer
        # interval's velocity change as a larger acceleration, of which it
        # takes dt / its time constant (5 %) into its estimate: small, clamped.
        dt = min(dt, max(self.period, 1.0 / self.config.zeta))
        obstacles = self._obstacles(ocp.n_steps, ocp.dtau)
        u, stats = self.controller.update(self.t, self.x, nodes, dt, leader_rates=rates, obstacles=obstacles)
        self.last_update_t = self.t
        self.last_stats = stats
        self.ages = ages
        if not stats.ok or stats.f_norm > self.o.residual_limit:
            self.counters["reinits"] += 1
            self.controller.reset()
            self._hold(HOLD_REINIT)
            self._text(mav.MAV_SEVERITY_WARNING, f"residual {stats.f_norm:.3g}: re-init, hold")
            self._command(self._u_trim, stamp_ms)
            return
        if self.state == WAITING:
            self.state = FLYING
        self._command(u, stamp_ms)
        self._error(nodes)
        lat = (time.monotonic() - received) * 1e6
        self.loop.latencies_us.append(lat)
        self.loop.solve_us.append(stats.solve_time_s * 1e6)
        if lat > self.period * 1e6:
            self.loop.deadline_misses += 1

    def _error(self, nodes: np.ndarray) -> None:
        y, _ = formation_output(self.role.scheme, self.x, nodes[:, 0], self.params, self.config.yaw_relative)
        e = np.empty(4)
        error_into(self.role.scheme, y, self.controller.target.at(self.t), e)
        self.last_error = e

    def _command(self, u: np.ndarray, stamp_ms: int) -> None:
        """SET_ACTUATOR_CONTROL_TARGET for step ``stamp_ms`` (docs/actuators.md)."""
        controls = input_to_controls(u, self.params)
        self._to_vehicle(
            mav.MAVLink_set_actuator_control_target_message(stamp_ms * 1000, 0, self.o.sysid, 1, controls.tolist())
        )
        self.counters["commands"] += 1

    def _hold(self, why: int) -> None:
        if self.state != why:
            self.state = why
            self.hold_since = time.monotonic()
            self.want_mode = HOVER_HOLD
            self.last_request = -math.inf
            self.counters["holds"] += 1
            self._text(mav.MAV_SEVERITY_WARNING, STATE_NAMES[why])

    def _rejoin(self) -> None:
        self.controller.reset()
        self.last_update_t = None
        self.state = FLYING
        self.want_mode = OFFBOARD
        self.last_request = -math.inf
        self._text(mav.MAV_SEVERITY_INFO, "rejoining the formation")

    # ------------------------------------------------------------ housekeeping

    def _housekeeping(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            hb = mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, self.state, mav.MAV_STATE_ACTIVE, 3
            )
            self._to_vehicle(hb)
            self._broadcast(self.codec.encode(hb))
        if self.x is not None and now - self.link_wall > self.o.vehicle_timeout_s:
            if self.state != VEHICLE_LOST:
                self.state = VEHICLE_LOST
                self.counters["vehicle_lost"] += 1
                self._text(mav.MAV_SEVERITY_ERROR, "vehicle link lost: no state")
        elif self.state == VEHICLE_LOST:
            self.state = FLYING if self.role is not None else WAITING
            self._text(mav.MAV_SEVERITY_INFO, "vehicle link back")
        self._subscribe(now)
        for a in [a for a, heard in self.gcs_addrs.items() if now - heard > GCS_TIMEOUT_S]:
            # A ground station that went away (every 'heliform-gcs status' is a new port).
            del self.gcs_addrs[a]
        if self.pending_role is not None and all(s in self.leaders for s in self.pending_role.leaders):
            self.set_role(self.pending_role)
        # Takeover and mode changes, retried until the vehicle confirms; not
        # before every leader's state has come in at least once.
        have_leaders = self.role is not None and all(s in self.leaders for s in self.role.leaders)
        if (
            self.role is not None
            and self.x is not None
            and now - self.link_wall < self.o.vehicle_timeout_s
            and (have_leaders or self.want_mode != OFFBOARD)
        ):
            ok = self.vehicle_mode == self.want_mode and (self.vehicle_armed or self.want_mode != OFFBOARD)
            if not ok and now - self.last_request > 0.5:
                self.last_request = now
                if not self.vehicle_armed:
                    self._to_vehicle(
                        mav.MAVLink_command_long_message(
                            self.o.sysid, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                        )
                    )
                self._to_vehicle(
                    mav.MAVLink_command_long_message(
                        self.o.sysid,
                        1,
                        mav.MAV_CMD_DO_SET_MODE,
                        0,
                        mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        self.want_mode,
                        0,
                        0,
                        0,
                        0,
                        0,
                    )
                )
        # Status on the vehicle's clock: 5 Hz of simulated time in lockstep too.
        if self.x is not None and self.t >= self._next_status - 1e-9:
            self._next_status = self.t + 1.0 / self.o.status_hz
            self._status()

    def _status(self) -> None:
        st = self.last_stats
        e = self.last_error
        ms = round(self.t * 1000) & 0xFFFFFFFF
        lever = 1.0
        if self.role is not None and self.role.scheme != TRACK:
            lever = float(self.role.desired[0])
        ferr = math.nan
        if np.all(np.isfinite(e)) and self.role is not None:
            if self.role.scheme == TRACK:
                ferr = float(np.linalg.norm(e[:3]))
            elif self.role.scheme == L_L:
                ferr = float(math.sqrt(e[0] ** 2 + e[1] ** 2 + (lever * e[2]) ** 2))
            else:
                ferr = float(math.sqrt(e[0] ** 2 + (lever * e[1]) ** 2 + e[2] ** 2))
        ages = getattr(self, "ages", [])
        lat = self.loop.latencies_us[-1] if self.loop.latencies_us else math.nan
        d = self.controller.target.at(self.t) if self.controller is not None else np.full(4, math.nan)
        floats = {
            "ferr_m": ferr,
            "e1": e[0],
            "e2": e[1],
            "e3": e[2],
            "e4": e[3],
            "d1": d[0],
            "d2": d[1],
            "d3": d[2],
            "d4": d[3],
            "fnorm": st.f_norm if st else math.nan,
            "solve_us": st.solve_time_s * 1e6 if st else math.nan,
            "lat_us": lat,
            "age1_ms": ages[0] * 1e3 if len(ages) > 0 else math.nan,
            "age2_ms": ages[1] * 1e3 if len(ages) > 1 else math.nan,
        }
        lead = ((*self.role.leaders, 0, 0))[:2] if self.role else (0, 0)
        ints = {
            "cstate": self.state,
            "gm_iter": st.gmres_iterations if st else 0,
            "role": self.role.scheme if self.role else -1,
            "lead1": lead[0],
            "lead2": lead[1],
            "misses": self.loop.deadline_misses,
        }
        frames = [
            self.codec.encode(mav.MAVLink_named_value_float_message(ms, k.encode(), _float32(v)))
            for k, v in floats.items()
        ]
        frames += [
            self.codec.encode(mav.MAVLink_named_value_int_message(ms, k.encode(), int(v))) for k, v in ints.items()
        ]
        self._broadcast(b"".join(frames), ground_only=True)

    # ------------------------------------------------------------ loop

    def run(self, duration_s: float | None = None, wall_limit_s: float | None = None) -> dict:
        start = time.monotonic()
        self._to_vehicle(
            mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
            )
        )
        while not self._stop:
            now = time.monotonic()
            if wall_limit_s is not None and now - start > wall_limit_s:
                break
            # The simulator stops at t = duration without sending that state: the
            # last one a companion sees is one period earlier.
            if duration_s is not None and self.t >= duration_s - 1.5 * self.period:
                break
            if self._pump(min(self._next_heartbeat - now, 0.05) if self.x is not None else 0.1):
                self._control(self.state_wall)
            elif self._retry_t == self.t and self._leader_inputs_ready():
                # The clock stands still (a lockstep start gate) and the leader
                # data for this step has now come: solve it.
                self._control(self.state_wall)
            self._housekeeping(time.monotonic())
        return self.summary()

    def stop(self) -> None:
        self._stop = True

    def summary(self) -> dict:
        return {
            "sysid": self.o.sysid,
            "t": self.t,
            "cpu_s": time.process_time(),
            "warmup_s": self.warmup_s,
            "state": STATE_NAMES[self.state],
            "role": None
            if self.role is None
            else {"scheme": self.role.scheme, "leaders": self.role.leaders, "desired": list(self.role.desired)},
            "loop": self.loop.summary(self.period),
            "counters": dict(self.counters),
            "codec": dict(self.codec.counters),
        }

    def write_summary(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.summary(), f, indent=1)

    def close(self) -> None:
        self.sel.close()
        self.vehicle_sock.close()
        self.net_sock.close()


__all__ = ["REASONS", "Companion", "CompanionOptions"]
