"""The SITL: every helicopter of a scenario as a MAVLink vehicle over UDP.

One process, one thread, one loop (``Simulator.run``); per step it

1. sends each vehicle's telemetry due at simulated time t,
2. receives: in **lockstep** until every vehicle that a companion flies
   (armed, OFFBOARD) has sent its command for step t, or the wait times out
   (a counted miss, the last command held); in **real time** until the
   wall-clock end of the period (zero-order hold, deadline misses counted),
3. steps the ``World`` (``world.py``) over the control period: the
   autopilots' modes and failsafe, every truth plant with its own RK4
   substeps, the ground, the wind. This module only adapts the world to
   MAVLink over UDP and keeps the clock (lockstep or real time).

Vehicle i listens on ``BIND:(base_port + sysid)``; ``--out`` endpoints get
every vehicle's telemetry from that vehicle's own socket, so a ground station
sees one system per helicopter. Runs with the same seed are identical, bit
for bit, in the state log (lockstep with deterministic clients).
"""

from __future__ import annotations

import contextlib
import math
import selectors
import threading
import time
from collections import Counter
from dataclasses import dataclass

from companion.config.scenario import Scenario
from companion.config.statelog import StateLog
from companion.core.jit import CompileWatch
from companion.core.perf import CpuPhases
from companion.mav.link import Address, udp_socket
from companion.mav.signing import Signing
from sim_backend.vehicle import SimVehicle, VehicleOptions
from sim_backend.world import OFFBOARD, World

MAX_DATAGRAMS_PER_PUMP = 256  # per socket: a flood cannot stall a step


# A companion sends heartbeats at 1 Hz (also while it loads its kernels or
# waits for its leaders): silent for 2.5 of them, it is gone.
COMPANION_LIVENESS_S = 2.5
# Lockstep repeats a step's states after this long at the earliest (then
# twice as long each time) while a live companion's command is missing.
REPEAT_MIN_S = 0.5
# Lockstep says whose command it still waits for after this long (wall) in one step.
WAIT_REPORT_S = 2.0
# Lockstep waits this long (wall) at most for a companion that came back
# (restarted) and has loaded its kernels to be given its role again.
RETURN_ROLE_WAIT_S = 10.0


@dataclass(frozen=True)
class SimOptions:
    clock: str = "lockstep"  # or "realtime"
    bind_host: str = "127.0.0.1"
    base_port: int = 14560
    outs: tuple[Address, ...] = ()
    # Lockstep waits for a vehicle's command as long as its companion is
    # alive (heard within COMPANION_LIVENESS_S), and this long (wall) for one
    # that is silent: a machine's speed never decides a step's numbers.
    lockstep_timeout_s: float = 0.5
    start_gate: bool = False  # lockstep: hold t = 0 until every vehicle is OFFBOARD
    # ... while any vehicle not yet OFFBOARD has a live companion; with none
    # heard, give up after this long (wall) and fly without them.
    start_timeout_s: float = 120.0
    ready_timeout_s: float = 20.0  # the start gate's wait for the others once a companion died before the start
    failsafe_timeout_s: float = 0.3
    seed: int | None = None  # overrides the scenario's
    state_log: str | None = None
    max_plant_step_s: float = 0.002
    signing: Signing | None = None  # MAVLink 2 signing on every vehicle (docs/security.md)
    # Lockstep paced at this many times real time, as ArduPilot's SIM_SPEEDUP
    # paces its SITL (None: as fast as the companions answer). The pacing only
    # waits: a step's numbers are those of an unpaced flight.
    speedup: float | None = None

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {self.clock!r}")
        if self.speedup is not None:
            if self.clock != "lockstep":
                raise ValueError("speedup paces a lockstep clock; a real-time clock runs at 1x")
            if not (math.isfinite(self.speedup) and self.speedup > 0):
                raise ValueError(f"speedup must be a number > 0, got {self.speedup!r}")
        if not 0 < self.base_port < 65536 - 250:
            raise ValueError(f"base port {self.base_port} leaves no room for the vehicles' ports")


class Simulator:
    """The scenario's world, its vehicles on UDP, and the loop that flies them (``run``)."""

    def __init__(self, scenario: Scenario, options: SimOptions | None = None) -> None:
        self.scenario = scenario
        self.options = options or SimOptions()
        opts = self.options
        # Everything ``close`` releases exists before anything can fail.
        self.vehicles: list[SimVehicle] = []
        self._selector = selectors.DefaultSelector()
        self.log: StateLog | None = None
        self.world = World.from_scenario(scenario, opts.seed, opts.failsafe_timeout_s, opts.max_plant_step_s)
        self.perf = self.world.perf = CpuPhases()  # CPU by phase, when HELIFORM_CPU_PHASES=1
        seed = self.world.seed
        self.dt = 1.0 / scenario.control_rate_hz
        self.counters: Counter[str] = Counter()
        # numba compilations from here on (or from the caller's mark, once it
        # has warmed the world's kernels up: ``world.warm_up_world``).
        self.compiles = CompileWatch()
        # An ideal fleet's SYSTEM_TIME: Unix time at t = 0 is the group epoch
        # in lockstep (simulated time, as a real fleet's boards report it),
        # the wall clock's in real time. Nothing a lockstep flight computes
        # then reads the wall clock.
        lockstep = opts.clock == "lockstep"
        epoch_us = round(scenario.fleet.epoch_unix_s * 1e6) if lockstep else int(time.time() * 1e6)
        vopts = VehicleOptions(home=scenario.home, wall_epoch_us=epoch_us, signing=opts.signing)
        try:
            for i, spec in enumerate(scenario.vehicles):
                sock = udp_socket((opts.bind_host, opts.base_port + spec.sysid))
                try:
                    v = SimVehicle(spec.sysid, self.world, i, sock, list(opts.outs), vopts)
                except BaseException:
                    sock.close()
                    raise
                self.vehicles.append(v)
                self._selector.register(sock, selectors.EVENT_READ, v)
            if opts.state_log:
                header = {"seed": seed, "dt": self.dt, "scenario": scenario.name}
                self.log = StateLog(opts.state_log, scenario.sysids, header)
        except BaseException:
            self.close()
            raise
        self._stop = threading.Event()
        self._gate_open = not (opts.start_gate and opts.clock == "lockstep")
        self._ready_wall: float | None = None  # the start gate: since when no companion is loading
        self.wall_start = time.monotonic()
        self.wall_flying = 0.0  # wall seconds spent after the start gate opened
        self._pace_origin: float | None = None  # paced lockstep (speedup): wall time of step 0
        self._log_pending = False  # a step flown whose states are not in the state log yet

    @property
    def t(self) -> float:
        """Simulated time [s] (the world's)."""
        return self.world.t

    @property
    def step_index(self) -> int:
        return self.world.steps

    # ------------------------------------------------------------ receiving

    def _pump(self, timeout: float) -> int:
        """Handle what arrives within ``timeout`` s (0: only what is there)."""
        handled = 0
        left = self.perf.switch("wait")
        for key, _ in self._selector.select(timeout=max(timeout, 0.0)):
            self.perf.switch("commands in")
            sock, vehicle = key.fileobj, key.data
            for _ in range(MAX_DATAGRAMS_PER_PUMP):
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # e.g. ICMP port unreachable from a peer that left
                    self.counters["rx_errors"] += 1
                    break
                vehicle.handle(data, addr, self.t)
                handled += 1
            else:
                self.counters["pump_caps_hit"] += 1
        self.perf.switch(left)
        return handled

    # ------------------------------------------------------------ stepping

    def _physics(self, defer_log: bool = False) -> None:
        """One step of the world; its states go to the state log now, or
        with ``defer_log`` once the next telemetry is out (``_write_log``):
        in lockstep every companion waits for that telemetry, and the log's
        record is the same either way (nothing changes the world between)."""
        left = self.perf.switch("world")
        self.world.step(None, self.dt)  # the commands reached the world as they arrived
        self.perf.switch(left)
        self._log_pending = True
        if not defer_log:
            self._write_log()

    def _write_log(self) -> None:
        if self.log is not None and self._log_pending:
            left = self.perf.switch("log")
            world = self.world
            states = world.states
            self.log.write(world.t, [(states[i], ap.applied) for i, ap in enumerate(world.autopilots)])
            self.perf.switch(left)
        self._log_pending = False

    def _lockstep_step(self) -> None:
        t_us = round(self.t * 1e6)
        clock = None if self._gate_open else time.monotonic() - self.wall_start
        self.perf.switch("telemetry")
        for v in self.vehicles:
            v.telemetry(self.t, clock)
        self.perf.switch("loop")
        self._write_log()  # the last step's record, while the companions solve this one
        start = time.monotonic()
        repeat_every = max(self.options.lockstep_timeout_s, REPEAT_MIN_S)
        next_repeat = start + repeat_every
        self._pump(0.0)
        waiting = [v for v in self.vehicles if v.awaiting(t_us)]
        for v in waiting:
            if v.lockstep_dropped:  # its companion is known silent: the step goes on without its command
                v.counters["lockstep_misses"] += 1
        waiting = [v for v in waiting if not v.lockstep_dropped]
        reported = False
        while waiting:
            now = time.monotonic()
            # A live companion is waited for however long its step takes; a
            # silent one (gone, or never heard) for lockstep_timeout_s, and
            # then not again until it commands again: a dead companion costs
            # one wait, not one per step, and its vehicle's offboard-loss
            # failsafe follows in simulated time. One that says it has no
            # role (just restarted) commands nothing: not waited for.
            late = [
                v
                for v in waiting
                if v.companion_idle
                or (now - v.companion_heard >= COMPANION_LIVENESS_S and now - start > self.options.lockstep_timeout_s)
            ]
            for v in late:
                v.counters["lockstep_misses"] += 1
                v.drop_from_lockstep()
            waiting = [v for v in waiting if v not in late]
            if not waiting:
                break
            if not reported and now - start > WAIT_REPORT_S:
                # A live companion that does not answer holds the whole
                # flight: say whose command is missing (the ground station's
                # watchdog names it).
                reported = True
                for v in waiting:
                    v.report_wait(self.t)
            if now >= next_repeat and any(now - v.companion_heard < COMPANION_LIVENESS_S for v in waiting):
                # Still waiting for a live companion: a datagram may have been
                # lost (the state, a command, or a leader's state a follower
                # waits for). Every vehicle's state of this step goes out
                # again; a companion that solved it already answers with the
                # same command and publishes its state again, so nothing
                # numeric changes. Backing off keeps a stalled client's
                # socket from filling with repeats.
                repeat_every *= 2.0
                next_repeat = now + repeat_every
                for v in self.vehicles:
                    v.repeat_state()
            self._pump(0.05)
            waiting = [v for v in waiting if v.awaiting(t_us)]
        if self._gate_open:
            self._hold_for_returning()
        if not self._gate_open:
            now = time.monotonic()
            pending = [v for v in self.vehicles if v.mode != OFFBOARD]
            heard = [v for v in pending if now - v.companion_heard < COMPANION_LIVENESS_S]
            # A companion that is heard is waited for however long it takes
            # to load its kernels or to be given control (a user's ground
            # station may switch the modes), and so is one not heard yet (a
            # follower may start before its leader's process exists). But
            # when a companion was heard and fell silent before the start
            # (its process died), the companions that wait for its state
            # would hold t = 0 for ever: once none is loading, the others
            # are waited for ready_timeout_s more, and the vehicles not in
            # OFFBOARD then start in their hover-hold.
            gone = any(-math.inf < v.companion_heard <= now - COMPANION_LIVENESS_S for v in pending)
            if not gone or any(v.companion_booting for v in heard) or self._ready_wall is None:
                self._ready_wall = now
            stuck = bool(heard) and now - self._ready_wall > self.options.ready_timeout_s
            # Companions that hold for a leader whose first state never came
            # (gone, or never started: companion.node.process) take no
            # control until it comes: with only those heard, start now.
            given_up = bool(heard) and all(v.companion_holding for v in heard)
            timed_out = (now - self.wall_start > self.options.start_timeout_s and not heard) or stuck or given_up
            if all(v.mode == OFFBOARD for v in self.vehicles) or timed_out:
                self._gate_open = True
                self._gate_wall = time.monotonic()
                self.counters["start_gate_timeouts"] += int(timed_out)
                for v in self.vehicles:
                    v.restart_streams()
                return  # the first step's telemetry goes out on the simulated clock
            self._pump(self.dt)  # hold t = 0: telemetry keeps flowing at ~the control rate
            return
        self._physics(defer_log=True)
        if self.options.speedup is not None:
            self._pace()

    def _hold_for_returning(self) -> None:
        """Lockstep: a companion that comes back after a drop (restarted) is
        waited for while it loads its kernels, and then for up to
        RETURN_ROLE_WAIT_S while it has no role yet (a ground station gives
        it its role again; a flight without one must not wait for ever), as
        the start gate waits at t = 0: how fast a process restarts on a
        machine does not decide how much simulated time passes meanwhile."""
        start = time.monotonic()
        reported = False
        while not self._stop.is_set():
            now = time.monotonic()
            back = [v for v in self.vehicles if v.returning(now, COMPANION_LIVENESS_S, RETURN_ROLE_WAIT_S)]
            if not back:
                return
            if not reported and now - start > WAIT_REPORT_S:
                reported = True
                for v in back:
                    v.report_wait(self.t, loading=True)
            self._pump(0.05)

    # Paced lockstep: this far behind its pace (wall s), a flight takes the
    # new pace from where it is instead of racing to catch up.
    PACE_SLIP_S = 0.5

    def _pace(self) -> None:
        """Wait (handling what arrives) until this step's wall time at the pace."""
        period = self.dt / self.options.speedup
        if self._pace_origin is None:
            self._pace_origin = time.monotonic() - self.step_index * period
        target = self._pace_origin + self.step_index * period
        now = time.monotonic()
        if now > target + self.PACE_SLIP_S:
            self.counters["pace_slips"] += 1
            self._pace_origin = now - self.step_index * period
            return
        while (remaining := target - time.monotonic()) > 0:
            self._pump(remaining)

    def _realtime_step(self) -> None:
        now = time.monotonic()
        target = self._rt_origin + self.step_index * self.dt
        if now > target + self.dt:
            self.counters["deadline_misses"] += 1
            if now > target + 10 * self.dt:  # far behind: drop the backlog instead of racing to catch up
                self._rt_origin = now - self.step_index * self.dt
        self._physics()
        self.perf.switch("telemetry")
        for v in self.vehicles:
            v.telemetry(self.t)
        self.perf.switch("loop")
        end = self._rt_origin + self.step_index * self.dt
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                break
            self._pump(remaining)

    def run(self, duration_s: float | None = None, on_step=None) -> dict:
        """Fly until ``duration_s`` simulated seconds (None: until ``stop``).
        ``on_step(sim)`` is called after each step (progress, tests)."""
        self.wall_start = time.monotonic()
        self._gate_wall = self.wall_start if self._gate_open else None
        self._rt_origin = time.monotonic() - self.t
        self._pace_origin = None  # paced lockstep: set at the first step flown
        realtime = self.options.clock == "realtime"
        if realtime:
            for v in self.vehicles:
                v.telemetry(self.t)
        self.perf.begin("loop")
        try:
            while not self._stop.is_set():
                if duration_s is not None and self.t >= duration_s - 1e-9:
                    break
                if realtime:
                    self._realtime_step()
                else:
                    self._lockstep_step()
                if on_step is not None:
                    on_step(self)
                if self.log is not None and self.step_index % 100 == 0:
                    left = self.perf.switch("log")
                    self.log.flush()
                    self.perf.switch(left)
            for v in self.vehicles:
                v.power_off()
        finally:
            self._write_log()  # the last step's record: no telemetry follows it
            if self.log is not None:
                self.log.flush()
            self.perf.switch("end")
        return self.summary()

    def stop(self) -> None:
        self._stop.set()

    def summary(self) -> dict:
        wall = time.monotonic() - self.wall_start
        flying = time.monotonic() - self._gate_wall if self._gate_wall is not None else 0.0
        per_vehicle = {}
        for v in self.vehicles:
            c = Counter(v.counters)
            c.update(v.autopilot.counters)
            c.update(v.codec.counters)
            per_vehicle[v.sysid] = dict(c)
        return {
            "clock": self.options.clock,
            "sim_time_s": self.t,
            "wall_time_s": wall,
            "sim_to_wall": self.t / flying if flying > 0 else math.nan,
            "flying_wall_s": flying,
            "speedup": self.options.speedup,
            "steps": self.step_index,
            "cpu_s": time.process_time(),
            "counters": dict(self.counters),
            "numba": self.compiles.summary(),
            "vehicles": per_vehicle,
            # In simulated seconds: each offboard-loss failsafe and the last
            # command before it; each stretch flown without a silent companion.
            "failsafes": {
                v.sysid: [{"t_s": t, "last_command_t_s": c} for t, c in v.autopilot.failsafes] for v in self.vehicles
            },
            "lockstep_drops": {v.sysid: list(v.lockstep_drops) for v in self.vehicles},
        } | ({"cpu_phases_s": self.perf.totals()} if self.perf.enabled else {})

    def close(self) -> None:
        for v in self.vehicles:
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(v.sock)
            v.sock.close()
        self._selector.close()
        if self.log is not None:
            self.log.close()
            self.log = None

    def ports(self) -> dict[int, int]:
        return {v.sysid: self.options.base_port + v.sysid for v in self.vehicles}


class SimulatorThread:
    """Run a simulator in a background thread (tests, tools): ``with
    SimulatorThread(sim) as st: ...``; the loop stops and sockets close on exit."""

    def __init__(self, sim: Simulator, duration_s: float | None = None) -> None:
        self.sim = sim
        self.summary: dict | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(duration_s,), daemon=True)

    def _run(self, duration_s: float | None) -> None:
        try:
            self.summary = self.sim.run(duration_s)
        except BaseException as exc:
            self.error = exc

    def __enter__(self) -> SimulatorThread:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.sim.stop()
        self._thread.join(timeout=10)
        self.sim.close()
        if self.error is not None and exc[0] is None:
            raise self.error
