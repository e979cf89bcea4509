"""The companion process: one helicopter, its controller, its links.

One thread, one loop (``Companion.run``). Each time the vehicle's state of a
new step arrives (ATTITUDE + LOCAL_POSITION_NED with the same time stamp):

1. publish it to the formation network (ODOMETRY, the vehicle's time, and
   with it the plan of the last solve, ``controller.leader_forecast: horizon``);
2. in lockstep, wait until every leader's state of the same step has
   arrived (for as long as that leader is alive), so a whole flight is
   deterministic;
3. one control step (``control_step``): the leaders forecast over the
   horizon (from their shared plans, else at constant velocity), one
   controller update, and its set-point stamped with the state's time --
   never a command without a fresh state: the rotor
   commands (SET_ACTUATOR_CONTROL_TARGET, ``output = "actuators"``) or the
   attitude, body rates and thrust the controller plans (SET_ATTITUDE_TARGET,
   ``output = "attitude"``, for autopilots without the actuator message).

Around it: roles, holds and faults (``supervisor``), status at 5 Hz of the
vehicle's clock (``status``), the takeover when told to (arm, OFFBOARD in
the autopilot's own numbers, with retries).
The sockets are opened by the caller (``open_sockets``) and handed in; the
kernels are loaded before ``run`` (``readiness.Loading`` answers meanwhile).
"""

from __future__ import annotations

import json
import math
import selectors
import socket
import time
from dataclasses import dataclass

import numpy as np

from companion.config.scenario import Scenario
from companion.core.dynamics import hover_trim
from companion.core.formation import TRACK
from companion.core.jit import CompileWatch
from companion.core.path import VirtualLeader
from companion.core.perf import CpuPhases
from companion.mav.autopilots import OFFBOARD, profile_named
from companion.mav.codec import Codec, mav
from companion.mav.link import Address, AddressError, Link, open_link, udp_socket
from companion.mav.protocol import (
    COMPANION_COMPID,
    REASONS,
    ROLE_COMMAND,
    STATE_NAMES,
    VEHICLE_LOST,
    Role,
    RoleError,
    ack,
    role_from_command,
)
from companion.mav.signing import Signing
from companion.node.control_step import ControlStep
from companion.node.network import FormationNetwork
from companion.node.readiness import answer_request, heartbeat
from companion.node.status import ReportClock, Status, status_frames
from companion.node.supervisor import Supervisor
from companion.node.vehicle_link import VehicleLink


@dataclass
class CompanionOptions:
    sysid: int
    vehicle: Address
    listen: Address
    network: tuple[Address, ...]
    scenario: Scenario
    lockstep: bool = False
    leader_timeout_s: float = 0.5  # older leader data (simulated s): hold
    lockstep_wait_s: float = 2.0  # lockstep: wait for a leader's state while it was heard this recently (wall s)
    # A leader whose first state has not come this long (wall s) after the
    # role was taken, and that is not heard now: hold (a lost leader), so a
    # start never waits for a process that died or never started.
    first_state_timeout_s: float = 10.0
    vehicle_timeout_s: float = 1.0  # no state for this long: report the link lost
    status_hz: float = 5.0
    residual_limit: float = 1e5  # |F| beyond this (or non-finite): re-initialize
    initial_role: Role | None = None
    known_sysids: tuple[int, ...] = ()
    signing: Signing | None = None  # MAVLink 2 signing on both links (docs/security.md)
    timed_roles: tuple[tuple[float, Role], ...] = ()  # (simulated s, role) in time order: a planned schedule
    arm: bool = False  # arm the vehicle for the takeover (--arm)
    take_control: bool = False  # ask for the autopilot's offboard mode (--take-control)
    output: str = "actuators"  # or "attitude": SET_ATTITUDE_TARGET from the controller's plan
    autopilot: str | None = None  # the firmware (px4, ardupilot); None: from its HEARTBEAT


# Attitude output: the plan's state this far ahead is the set-point. The
# autopilot's attitude loop follows a set-point with a lag of about 1/P
# (PX4 MC_ROLL_P 6.5: 0.15 s); a set-point that far along the plan makes
# the attitude flown the one the controller planned for now. Each firmware's
# own is its profile's (``AutopilotProfile.attitude_lookahead_s``); this one
# serves until the firmware is known.
ATTITUDE_LOOKAHEAD_S = 0.15
# The last stretch of a flight with a known duration in which states that stop
# coming end the run quietly (its end, not a lost link).
END_WINDOW_S = 0.5
HOVER_THRUST_RETRY_S = 1.0  # wall seconds between reads of the hover-thrust parameter
# Lockstep: after this long (wall) waiting for live leaders' states in one
# step, a STATUSTEXT says whose (the ground station's watchdog reads it).
LEADER_WAIT_REPORT_S = 2.0
LEADER_WAIT_TEXT = "lockstep waits for"


def open_sockets(options: CompanionOptions) -> tuple[Link, socket.socket]:
    """(vehicle link, network socket); AddressError naming the address that
    cannot be bound, connected or opened."""
    try:
        net = udp_socket(options.listen.sockaddr)
    except AddressError as exc:
        raise AddressError(f"--listen {options.listen}: {exc}") from None
    try:
        vehicle = open_link(options.vehicle)
    except AddressError as exc:
        net.close()
        raise AddressError(f"--vehicle {options.vehicle}: {exc}") from None
    return vehicle, net


@dataclass
class LoopStats:
    latencies_us: list
    solve_us: list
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
    """The loop around a vehicle link, a formation network, a supervisor and a control step."""

    def __init__(self, options: CompanionOptions, vehicle_link: Link, net_sock: socket.socket) -> None:
        self.o = o = options
        sc = o.scenario
        self.params = sc.params
        self.period = 1.0 / sc.control_rate_hz
        self.codec = Codec(o.sysid, COMPANION_COMPID, o.signing)
        if o.output not in ("actuators", "attitude"):
            raise ValueError(f"output {o.output!r}: must be actuators or attitude")
        profile = profile_named(o.autopilot) if o.autopilot is not None else None
        fleet = sc.fleet
        self.vehicle = VehicleLink(
            vehicle_link,
            o.sysid,
            self.codec,
            profile,
            frame=fleet.companion,
            home=sc.home,
            epoch_unix_s=fleet.epoch_unix_s,
            period_s=self.period,
        )
        self._next_param_read = 0.0
        self._told_output = False
        epoch_us = round(fleet.epoch_unix_s * 1e6) if fleet.companion.clock == "gps" else 0
        self.net = FormationNetwork(net_sock, self.codec, o.sysid, o.network, self.period, epoch_us=epoch_us)
        path = VirtualLeader(sc.path) if sc.path is not None else None
        known = set(o.known_sysids or sc.sysids)
        self.sup = Supervisor(o.sysid, known, path is not None, o.residual_limit)
        self.sup.may_arm, self.sup.may_take_control = o.arm, o.take_control
        self.net.known = known  # a peer heard publishing its state may lead
        self.step = ControlStep(sc.params, sc.controller, self.period, path, o.leader_timeout_s)
        self.loop = LoopStats([], [])
        self.solved_ms = -1  # the vehicle time [ms] of the last step the controller ran for
        self.own_plan = None  # what the last solve planned (shared with the next state)
        self.warmup_s = math.nan  # set by the caller that loaded the kernels
        self.compiles = CompileWatch()  # marked by the caller once the kernels are loaded
        self._sel = selectors.DefaultSelector()
        self.perf = CpuPhases()  # CPU by phase, when HELIFORM_CPU_PHASES=1
        self._vehicle_fd = vehicle_link.fileno()
        self._sel.register(self._vehicle_fd, selectors.EVENT_READ, "vehicle")
        self._sel.register(net_sock, selectors.EVENT_READ, "net")
        # The lockstep wait for leaders reads the network alone: with the
        # vehicle's socket in its selector, a vehicle datagram left for later
        # (a start gate's repeated t = 0 states) kept the wait spinning.
        self._net_sel = selectors.DefaultSelector()
        self._net_sel.register(net_sock, selectors.EVENT_READ, "net")
        self._stop = False
        self._duration_s: float | None = None
        # Lockstep's wait for leaders (``_leader_current``): what each leader
        # had published at our previous step, and how far two vehicles'
        # stamps of one step may differ (0: one clock for all).
        self._step_us: int | None = None  # the step of the last wait, and its leaders' stamps
        self._step_seen: dict[int, int] = {}
        self._prev_seen: dict[int, int] = {}  # the leaders' stamps at the step before
        self._skew_us = round(0.5 * self.period * 1e6) if fleet.realism else 0
        self._next_heartbeat = 0.0
        self._reports = ReportClock(o.status_hz)
        self._timed = list(o.timed_roles)
        self._next_sync = 0.0
        self.ended: str | None = None  # why run() returned: duration, vehicle powered off, ...
        self._role_wall = -math.inf  # wall time the last role was taken (a new leader's grace)

    # ------------------------------------------------------------ loop

    def run(self, duration_s: float | None = None, wall_limit_s: float | None = None) -> dict:
        start = time.monotonic()
        self._duration_s = duration_s
        if self.o.initial_role is not None:
            self._take(self.sup.offer(self.sup.validate(self.o.initial_role), self.net.peers))
        self.ended = "stopped"  # unless the loop ends on its own
        perf = self.perf
        perf.begin("loop")
        while not self._stop:
            perf.switch("loop")
            now = time.monotonic()
            if wall_limit_s is not None and now - start > wall_limit_s:
                self.ended = "wall limit"
                break
            # The simulator stops at t = duration without sending that state: the
            # last one a companion sees is one period earlier.
            if duration_s is not None and self.vehicle.t >= duration_s - 1.5 * self.period:
                self.ended = "duration"
                break
            # A vehicle that says it powers off (MAV_STATE_POWEROFF: the
            # simulator's end, with or without a --duration here) ends the run:
            # the flight is over, its silence from now on no lost link.
            if self.vehicle.powered_off:
                self.ended = "vehicle powered off"
                break
            # In a real fleet the last state's stamp falls short of the end by
            # the autopilot's estimator latency and its clock's error: near the
            # end, states that stop coming end the run too (not a lost link).
            if self._ending(duration_s) and not self.vehicle.alive(now, self.o.vehicle_timeout_s):
                self.ended = "vehicle silent"
                break
            if self._pump(min(self._next_heartbeat - now, 0.05) if self.vehicle.x is not None else 0.1):
                perf.switch("publish")
                self.net.plan = self._plan_to_share()
                self.net.publish(self.vehicle.x, self.vehicle.t_us, time.monotonic())
                self._control()
            elif self.vehicle.repeated and self.vehicle.repeat_command():
                # The simulator repeats a step it still waits for (lockstep, a
                # datagram lost): the same command again, and our state again
                # for followers that may have lost it. Nothing is solved twice.
                perf.switch("publish")
                self.net.publish(self.vehicle.x, self.vehicle.t_us, time.monotonic())
            elif self._unsolved() and self._leaders_fresh():
                # The clock stands still (a lockstep start gate) and this step's
                # leader data has now come, or its first role: solve it now.
                self._control()
            self.vehicle.repeated = False
            perf.switch("housekeeping")
            self._housekeeping(time.monotonic())
        perf.switch("end")
        return self.summary()

    def _ending(self, duration_s: float | None) -> bool:
        """Within the flight's last END_WINDOW_S of vehicle time."""
        return duration_s is not None and self.vehicle.x is not None and self.vehicle.t >= duration_s - END_WINDOW_S

    def _control(self) -> None:
        """One step from a fresh state: wait (lockstep), solve, command."""
        sup, step, v = self.sup, self.step, self.vehicle
        self.perf.switch("control")
        self.own_plan = None  # nothing to share unless this step solves
        if self._timed and sup.role is not None:
            self._timed_role()
        if sup.role is None:
            return
        if self.o.lockstep:
            self._wait_for_leaders()
            if step.avoiding(v.t) and step.role.scheme != TRACK:
                # The potential reads every peer's state: this step's, as for leaders.
                self._wait_for_leaders(Role(step.role.scheme, tuple(sorted(self.net.peer_addr)), step.role.desired))
        stamp_ms = v.last_ms
        inputs = step.leader_inputs(v.t, self.net.peers, self.net.plans)
        if inputs is None:
            sup.leaders_missing(v.t, self.net.peers)
            self._send(step.u_trim, stamp_ms, planned=False)
            return  # unsolved: solved again if its leader data still comes
        self.solved_ms = stamp_ms
        if sup.in_hold():
            if not sup.may_solve(v.t):
                self._send(step.u_trim, stamp_ms, planned=False)
                return
            step.rejoin(v.t, v.x, self.net.peers)
            sup.rejoin()
        result = self._update(inputs)
        if result.error is not None:
            step.reset()
            sup.crashed(v.t, result.error)
        elif sup.solved(v.t, result.stats.ok, result.stats.f_norm):
            self._send(result.u, stamp_ms, planned=True)
            self.own_plan = step.own_plan(v.t, v.x)
            step.track_error(v.t, v.x, inputs)
            self._timing(result.stats.solve_time_s)
            return
        else:
            step.reset()
        self._send(step.u_trim, stamp_ms, planned=False)

    def _send(self, u: np.ndarray, stamp_ms: int, planned: bool) -> None:
        """The step's set-point: the rotor command ``u``, or (attitude
        output) the attitude and body rates of the controller's plan
        ``ATTITUDE_LOOKAHEAD_S`` ahead with ``u``'s main thrust. Without a
        plan (``planned`` False: a hold, a failed or skipped solve) the
        hover trim's attitude at the heading flown, no rotation."""
        v = self.vehicle
        left = self.perf.switch("command")
        if self.o.output == "actuators":
            v.command(u, stamp_ms, self.params)
        else:
            x = self._planned_state() if planned else None
            if x is None:
                x = hover_trim(self.params, float(v.x[8])).state.copy()
                x[8] = v.x[8]
            rates = x[9:12] if v.profile is None or v.profile.attitude_rates else None
            v.attitude(stamp_ms, x[6:9], rates, float(u[2]), self.params)
        self.perf.switch(left)

    def _planned_state(self) -> np.ndarray | None:
        """The controller's predicted state the firmware's attitude lag
        ahead (``AutopilotProfile.attitude_lookahead_s``;
        ``ATTITUDE_LOOKAHEAD_S`` while the firmware is not known): its last
        rollout over the horizon (Eq. (18)), between its nodes."""
        ctrl = self.step.controller
        xs = ctrl.predicted_states
        dtau = ctrl.horizon_dt
        if not (dtau > 0 and np.all(np.isfinite(xs))):
            return None
        profile = self.vehicle.profile
        ahead = profile.attitude_lookahead_s if profile is not None else ATTITUDE_LOOKAHEAD_S
        s = min(ahead / dtau, xs.shape[0] - 1.0)
        i = min(int(s), xs.shape[0] - 2)
        f = s - i
        return xs[i] + f * (xs[i + 1] - xs[i])

    # ------------------------------------------------------------ steps of the loop

    def _update(self, inputs):
        obstacles = self.step.obstacles(self.vehicle.t, self.o.sysid, self.net.peers)
        left = self.perf.switch("controller")
        result = self.step.update(self.vehicle.t, self.vehicle.x, inputs, obstacles)
        self.perf.switch(left)
        return result

    def _plan_to_share(self):
        """The last solve's plan, on every k-th step of the vehicle's clock
        (``controller.horizon_share_every``; the others carry none)."""
        every = self.step.config.horizon_share_every
        if self.own_plan is None or (every > 1 and round(self.vehicle.t / self.period) % every != 0):
            return None
        return self.own_plan

    def _unsolved(self) -> bool:
        return self.sup.role is not None and self.vehicle.x is not None and self.solved_ms != self.vehicle.last_ms

    def _leaders_fresh(self) -> bool:
        """Every leader's data young enough for a solve (the lockstep wait then asks for this step's)."""
        return self.step.leader_inputs(self.vehicle.t, self.net.peers, self.net.plans) is not None

    def _timed_role(self) -> None:
        """The roles a planned schedule gives this helicopter from this step's
        time on (``--timed-roles``), taken before the step is solved and, in
        lockstep, once the new leaders' states of this step are in: the same
        step and the same numbers on every run."""
        v = self.vehicle
        while self._timed and v.t >= self._timed[0][0] - 0.5e-3:
            _, role = self._timed.pop(0)
            if self.o.lockstep:
                self._wait_for_leaders(role)
            try:
                self._take(self.sup.offer(self.sup.validate(role), self.net.peers))
            except RoleError as exc:
                self.sup.refuse(exc)

    def _wait_for_leaders(self, role: Role | None = None) -> None:
        """Lockstep: each leader's state of this step, for as long as that leader
        is alive (heard within ``lockstep_wait_s``). A wall-clock bound on the
        wait would let a slow start change the numbers; liveness does not."""
        timed = role is not None
        role, t_us, net = role or self.sup.role, self.vehicle.t_us, self.net
        if role.scheme == TRACK:
            return
        if t_us != self._step_us:  # a new step (the wait may run more than once in one)
            # The stamps seen at our previous step tell this step's states
            # only if that step was the one just before: a companion whose
            # vehicle was in its own hold (the simulator did not wait for it)
            # or that lost states comes back steps behind its leaders.
            follows = self._step_us is not None and 0 < t_us - self._step_us <= 1.5 * self.period * 1e6
            self._prev_seen = self._step_seen if follows else {}
            self._step_us, self._step_seen = t_us, {}
        seen = self._prev_seen
        began, told = time.monotonic(), False
        while not self._stop:
            missing = [s for s in role.leaders if not self._leader_current(s, t_us, seen)]
            if not missing:
                self._step_seen.update({s: net.peers[s].t_us for s in role.leaders if s in net.peers})
                return
            if self._skew_us and any(net.peer_cstate.get(s) == VEHICLE_LOST for s in missing):
                # A real fleet's leader with no vehicle state to publish (its
                # autopilot silent, e.g. rebooting): its data ages and the hold
                # decides. (An ideal fleet's lockstep waits on liveness alone,
                # as a lost datagram there must not change a bit.)
                self.sup.counters["lockstep_leader_lost"] += 1
                self._step_seen.update({s: net.peers[s].t_us for s in role.leaders if s in net.peers})
                return
            now = time.monotonic()
            # A leader heard is waited for while it is heard; one not heard
            # yet for lockstep_wait_s after the role was taken (its process
            # may be a moment behind ours, its first frames lost before our
            # socket existed), so that the first steps do not depend on which
            # process came up first.
            wait_s = self.o.lockstep_wait_s
            just_taken = now - self._role_wall <= wait_s
            if not all(net.alive(s, now, wait_s) or (just_taken and s not in net.peer_heard) for s in missing):
                self.sup.counters["lockstep_leader_misses"] += 1
                return
            if not told and now - began > LEADER_WAIT_REPORT_S:
                # Live leaders whose state does not come hold the whole
                # lockstep flight: say whom we wait for (the ground station's
                # watchdog names it).
                told = True
                who = ",".join(str(s) for s in missing)
                self.net.text(mav.MAV_SEVERITY_NOTICE, f"{LEADER_WAIT_TEXT} {who}'s state of t={self.vehicle.t:.2f} s")
            # The stream may not be asked for yet (the first step; a timed role's new leaders: now).
            net.subscribe(self.sup.wanted_leaders() | set(role.leaders), now, force=timed)
            self._heartbeat(now)  # alive to those who wait for us in turn
            self._pump(0.05, network_only=True)

    def _leader_current(self, s: int, t_us: int, seen: dict[int, int]) -> bool:
        """Lockstep: has leader s published its state of this step? Each leader
        publishes one state a step. On the group clock two vehicles' states
        of one step differ by their sampling and clock errors, so: newer than
        the one seen at our previous step, if we saw one then (the step just
        before this one) and it was older than ours; else not older than
        ours by half a period. A leader two and a half periods
        behind has no state of this step to come (it is not waited for)."""
        d = self.net.peers.get(s)
        if d is None:
            return False
        if self._skew_us and d.t_us < t_us - 5 * self._skew_us:
            return True
        # A leader already at this step (or beyond) when we saw it last has no
        # newer state to come before we answer this one: waiting for one
        # would hold the whole lockstep for ever.
        if s in seen and seen[s] < t_us:
            return d.t_us > seen[s]
        return d.t_us >= t_us - self._skew_us

    def _pump(self, timeout: float, network_only: bool = False) -> bool:
        """Handle what arrives within ``timeout``; True if a new own state came."""
        new_state = False
        fd = self.vehicle.link.fileno()
        if fd != self._vehicle_fd:  # a TCP link that reconnected has a new socket
            if self._vehicle_fd >= 0:
                self._sel.unregister(self._vehicle_fd)
            if fd >= 0:
                self._sel.register(fd, selectors.EVENT_READ, "vehicle")
            self._vehicle_fd = fd
        left = self.perf.switch("wait")
        for key, _ in (self._net_sel if network_only else self._sel).select(timeout=max(timeout, 0.0)):
            now = time.monotonic()
            if key.data == "vehicle":
                self.perf.switch("vehicle in")
                new_state |= self.vehicle.drain(now)
            else:
                self.perf.switch("network in")
                for m, addr in self.net.drain(now):
                    if m.get_type() == "TIMESYNC":
                        self._timesync(m, addr)
                    else:
                        self._command_long(m, addr)
        self.perf.switch(left)
        return new_state

    def _timesync(self, m, addr: tuple[str, int]) -> None:
        """A peer companion's TIMESYNC: a request (tc1 = 0) is answered with
        our GPS time if our vehicle has it; an answer to us goes to the
        vehicle's clock."""
        if m.tc1 == 0:
            now_ns = self.vehicle.gps_now_ns()
            if now_ns is not None:
                self.net.send(mav.MAVLink_timesync_message(now_ns, m.ts1), addr)
                self.sup.counters["timesync_answered"] += 1
        elif not self.vehicle.sync_reply(m.tc1, m.ts1):
            # Every companion with GPS time answers a broadcast request: the
            # first answer is taken, the others (and answers to others) not.
            self.sup.counters["timesync_unasked"] += 1

    def _sync_clock(self, now: float) -> None:
        """Without GPS time on our vehicle: ask the group for theirs, ten
        times a second until the first answer, then once a second (the
        board's drift, tens of ppm, moves the offset by tens of µs a second)."""
        v = self.vehicle
        if not v.needs_sync() or now < self._next_sync:
            return
        self._next_sync = now + (1.0 if v.sync.samples else 0.1)
        self.net.broadcast(self.codec.encode(mav.MAVLink_timesync_message(0, v.sync.request())))
        self.sup.counters["timesync_requests"] += 1

    def _command_long(self, m, addr: tuple[str, int]) -> None:
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if m.command != ROLE_COMMAND:
            if not answer_request(self.net, m, addr, self._heartbeat_msg()):
                self.net.send(ack(m.command, mav.MAV_RESULT_UNSUPPORTED, 0, src, comp), addr)
            return
        if m.target_system != self.o.sysid or m.target_component not in (0, COMPANION_COMPID):
            self.sup.counters["wrong_target"] += 1
            return
        try:
            role = role_from_command(m)
        except RoleError as exc:
            answer = self.sup.refuse(exc)
        else:
            answer = self.sup.command(role, self.net.peers)
        self._texts(addr)
        self._take(answer.take)
        self.net.next_subscribe = 0.0  # a pending role's leaders: ask for their states now
        result = mav.MAV_RESULT_ACCEPTED if answer.accepted else mav.MAV_RESULT_DENIED
        self.net.send(ack(ROLE_COMMAND, result, answer.code, src, comp), addr)

    def _take(self, role: Role | None) -> None:
        if role is not None:
            self._role_wall = time.monotonic()
            v = self.vehicle
            self.step.set_role(role, v.t, v.x, self.net.peers)
            self.sup.taken(role)
            self.net.next_subscribe = 0.0

    def _housekeeping(self, now: float) -> None:
        sup, v, net = self.sup, self.vehicle, self.net
        self._heartbeat(now)
        self._sync_clock(now)
        if v.x is not None and not self._ending(self._duration_s):
            sup.vehicle_link(v.alive(now, self.o.vehicle_timeout_s))
        if sup.role is not None or sup.pending_role is not None:
            neighbours = set(net.peer_addr) if self.step.avoiding(v.t) else set()
            net.subscribe(sup.wanted_leaders() | neighbours, now)
        net.expire(now)
        self._take(sup.pending_ready(net.peers))
        if sup.role is not None and now - self._role_wall > self.o.first_state_timeout_s:
            gone = [s for s in sup.role.leaders if s not in net.peers and not net.alive(s, now, self.o.lockstep_wait_s)]
            sup.leaders_never_heard(v.t, gone, self.o.first_state_timeout_s)
        if v.x is not None and v.alive(now, self.o.vehicle_timeout_s):
            mode = sup.mode_request(now, v.meaning(), v.armed, net.peers, v.streaming(), v.paused_lately())
            if mode is not None:
                if mode == OFFBOARD and not v.armed:
                    v.arm()  # only asked for when told to arm (Supervisor.may_arm)
                v.request_mode(mode)
            profile = v.profile
            ignored = profile is not None and self.o.output == "actuators" and not profile.accepts_actuator_controls
            if ignored and not self._told_output:  # once: the firmware will ignore every rotor command
                self._told_output = True
                self.sup.counters["output_not_accepted"] += 1
                self.sup.texts.append(
                    (mav.MAV_SEVERITY_WARNING, f"{profile.name} takes no actuator controls: use --output attitude")
                )
            # The hover thrust is asked for once the firmware is known (its
            # HEARTBEAT), again a second later if no answer came.
            wanted = self.o.output == "attitude" and v.hover_thrust is None and now >= self._next_param_read
            if wanted and v.request_hover_thrust():
                self._next_param_read = now + HOVER_THRUST_RETRY_S
        self._report(now)
        self._texts()

    def _report(self, now: float) -> None:
        v = self.vehicle
        if v.x is not None and self._reports.due(v.t, now, self.sup.role is not None, not self._unsolved()):
            self.net.broadcast(status_frames(self.codec, self._status()), ground_only=True)
        for addr in self.net.take_new_ground():
            # At once, to that station alone (the reports of the flight's
            # record keep their clock): a lockstep flight paced slow, or a
            # clock that stands still (the start gate), sends its next one
            # seconds later.
            if v.x is not None:
                self.net.send_bytes(status_frames(self.codec, self._status()), addr)

    def _heartbeat_msg(self):
        """STANDBY without a role, ACTIVE with one; custom_mode: the cstate."""
        status = mav.MAV_STATE_ACTIVE if self.sup.role is not None else mav.MAV_STATE_STANDBY
        return heartbeat(self.sup.state, status)

    def _heartbeat(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            hb = self._heartbeat_msg()
            self.vehicle.send(hb)
            self.net.broadcast(self.codec.encode(hb))

    def _texts(self, addr: tuple[str, int] | None = None) -> None:
        for severity, text in self.sup.take_texts():
            self.net.text(severity, text, addr)

    def _timing(self, solve_s: float) -> None:
        lat = (time.monotonic() - self.vehicle.received) * 1e6
        self.loop.latencies_us.append(lat)
        self.loop.solve_us.append(solve_s * 1e6)
        if lat > self.period * 1e6:
            self.loop.deadline_misses += 1

    def _status(self) -> Status:
        step, t = self.step, self.vehicle.t
        lat = self.loop.latencies_us[-1] if self.loop.latencies_us else math.nan
        return Status(
            t,
            self.sup.state,
            self.sup.role,
            step.last_error,
            step.desired(t),
            step.last_stats,
            step.ages,
            lat,
            self.loop.deadline_misses,
        )

    # ------------------------------------------------------------ the end

    def stop(self) -> None:
        self._stop = True

    @property
    def stopped(self) -> bool:
        return self._stop

    def summary(self) -> dict:
        role = self.sup.role
        counters = self.sup.counters + self.net.counters + self.vehicle.counters
        return {
            "sysid": self.o.sysid,
            "t": self.vehicle.t,
            "cpu_s": time.process_time(),
            "warmup_s": self.warmup_s,
            "numba": self.compiles.summary(),
            "state": STATE_NAMES[self.sup.state],
            "role": None
            if role is None
            else {"scheme": role.scheme, "leaders": role.leaders, "desired": list(role.desired)},
            "loop": self.loop.summary(self.period),
            "counters": dict(counters),
            "codec": dict(self.codec.counters),
            "clock": self._clock_summary(),
            "ended": self.ended,
        } | ({"cpu_phases_s": self.perf.totals()} if self.perf.enabled else {})

    def _clock_summary(self) -> dict | None:
        """Where the group clock came from and, by TIMESYNC, its offset and round trip."""
        v = self.vehicle
        if not v.gps_clock:
            return None
        c = v.clock
        out = {"source": c.source, "offset_us": c.offset}
        if v.sync.samples:
            out["timesync_rtt_us"] = v.sync.rtt_ns / 1000
            out["timesync_samples"] = len(v.sync.samples)
        return out

    def write_summary(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.summary(), f, indent=1)

    def close(self) -> None:
        self._sel.close()
        self._net_sel.close()
        self.vehicle.link.close()
        self.net.sock.close()


__all__ = ["REASONS", "Companion", "CompanionOptions", "open_sockets"]
