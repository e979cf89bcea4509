"""The world every simulation flies: truth, wind, ground and autopilots, no sockets.

A small contract in the spirit of Gymnasium's environments:

* ``reset(seed)`` builds the world anew from the seed -- the helicopters at
  their initial states, their truth parameters drawn within the uncertainty
  (``draw_truth``), the wind's generator -- and returns the truth states;
* ``step(commands, dt)`` applies the companions' rotor commands, runs each
  autopilot (its modes, the failsafe hover-hold), integrates every truth
  plant over ``dt`` (Eq. (5), RK4 with the ground as a floor) under its wind,
  and returns the truth states.

States are an ``(n, 12)`` float64 array, one row per helicopter in the
order of the airframes (``companion.core.state``: NED position [m], NED
velocity [m/s], roll, pitch, yaw [rad], body rates [rad/s]). Commands are
an ``(n, 4)`` float64 array of rotor inputs ``[M_phi, M_theta, T_M, T_T]``
(``HeliParams`` units); a row of NaN means "no new command" (the last one
holds, and the failsafe clock runs on).

What the autopilots *report* is the sensors' business (``sensors.py``): in a
real fleet (the scenario's ``fleet:``, docs/fleet.md) each has its own board
clock, EKF origin, navigation errors, latency and faults, advanced after
every step from a random stream of its own; in an ideal fleet
(``sensors`` None) the telemetry is the truth on the world's clock.

The UDP simulator (``simulator.py``) and the in-process closed loop
(``inprocess.py``) both fly this one world; they differ only in how the
commands and mode changes reach it. ``checks.check_world`` tests the
contract (determinism for a seed, shapes, bounds, reset).

Flight modes (what drives the rotors; the SITL's HEARTBEAT custom_mode):

* ``STANDBY`` (0): disarmed, rotors off;
* ``HOVER_HOLD`` (1): the autopilot's own position hold (``hoverhold.py``);
  the failsafe, and where an air start begins;
* ``OFFBOARD`` (2): the companion's commands drive the rotors;
* ``LAND`` (3): hover-hold descending at 0.5 m/s, disarming on the ground.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from companion.config.fleet import FleetSpec
from companion.config.scenario import GustSpec, Scenario, TurbulenceSpec
from companion.core.params import HeliParams
from companion.core.perf import CpuPhases
from companion.core.state import NX
from companion.mav.protocol import HOVER_HOLD, LAND, OFFBOARD, STANDBY
from sim_backend.hoverhold import HoverHold
from sim_backend.plant import step_into
from sim_backend.sensors import Sensors
from sim_backend.wind import Wind

NU = 4  # rotor inputs per helicopter
MODE_NAMES = {STANDBY: "STANDBY", HOVER_HOLD: "HOVER_HOLD", OFFBOARD: "OFFBOARD", LAND: "LAND"}
LAND_SPEED_MPS = 0.5
STARTS = ("ground", "air", "offboard")


def draw_truth(nominal: HeliParams, pct: float, rng: np.random.Generator) -> HeliParams:
    """A helicopter's truth parameters: mass, inertia tensor and drag each
    scaled by a factor drawn from U(1 - pct/100, 1 + pct/100)."""
    if pct <= 0:
        return nominal
    a = pct / 100.0
    m, i, c = rng.uniform(1 - a, 1 + a, 3)
    drag = tuple(c * v for v in nominal.drag_nspm)
    return nominal.perturbed(m, i, drag_nspm=drag)


@dataclass(frozen=True, eq=False)  # an array inside: identity, not value, equality
class Airframe:
    """One helicopter as every ``reset`` builds it.

    ``nominal``: the parameters the autopilot (hover-hold, actuator mapping)
    and the companion's model assume. ``truth``: the plant's, if fixed;
    otherwise drawn on each reset within ``uncertainty_pct``. ``start``:
    ``"ground"`` (disarmed), ``"air"`` (armed, hover-hold) or
    ``"offboard"`` (armed, the companion's commands drive it from t = 0).
    ``gust`` / ``turbulence``: whether the world's wind acts on it.
    """

    nominal: HeliParams
    x0: np.ndarray
    start: str = "air"
    uncertainty_pct: float = 0.0
    truth: HeliParams | None = None
    gust: bool = False
    turbulence: bool = False

    def __post_init__(self) -> None:
        x0 = np.array(self.x0, dtype=float)
        if x0.shape != (NX,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"an airframe's initial state must be {NX} finite numbers, got shape {x0.shape}")
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {', '.join(STARTS)}, got {self.start!r}")
        if not (math.isfinite(self.uncertainty_pct) and 0 <= self.uncertainty_pct < 100):
            raise ValueError(f"uncertainty_pct must be in [0, 100), got {self.uncertainty_pct}")
        x0.flags.writeable = False
        object.__setattr__(self, "x0", x0)


class Autopilot:
    """One helicopter's flight modes and failsafe: what drives its rotors.

    A state machine over the world's clock ``t`` (no clock of its own, no
    sockets). Mode requests return ``None`` when accepted, else the reason
    (which is also queued in ``texts`` with its severity, for a ground
    station to read).
    """

    def __init__(self, nominal: HeliParams, x: np.ndarray, start: str, ground_down_m: float, failsafe_timeout_s: float):
        self.nominal = nominal
        self._x = x  # the world's row for this helicopter (a view)
        self.ground_down_m = ground_down_m
        self.failsafe_timeout_s = failsafe_timeout_s
        self.hoverhold = HoverHold(nominal)
        airborne = start != "ground"
        self.armed = airborne
        self.mode = (OFFBOARD if start == "offboard" else HOVER_HOLD) if airborne else STANDBY
        self.failsafe = False
        self.hold = np.array([x[0], x[1], x[2], x[8]], dtype=float)
        self.command = nominal.hover_input.copy()
        # An offboard start has its first command "now"; the others none yet.
        self.command_t = 0.0 if start == "offboard" else -math.inf
        self.applied = nominal.hover_input.copy() if airborne else np.zeros(NU)
        self.on_ground = bool(x[2] >= ground_down_m)
        self.counters: Counter[str] = Counter()
        self.texts: deque[tuple[str, str]] = deque(maxlen=32)  # (severity: info/notice/warning, text)
        # Every offboard-loss failsafe: (simulated time it fired, time of the
        # last command before it) [s], for the flight's record.
        self.failsafes: list[tuple[float, float]] = []

    # ------------------------------------------------------------ each step

    def control(self, t: float, dt: float) -> np.ndarray:
        """The input this step, after the failsafe logic."""
        if self.armed and self.mode == OFFBOARD and t - self.command_t > self.failsafe_timeout_s + 1e-9:
            self.failsafe = True
            self._enter(HOVER_HOLD)
            self.counters["failsafe_entries"] += 1
            self.failsafes.append((t, self.command_t))
            self._text("warning", f"failsafe: no commands for {self.failsafe_timeout_s:g} s, hover-hold")
        if not self.armed:
            u = np.zeros(NU)
        elif self.mode == OFFBOARD:
            u = self.command
        else:
            if self.mode == LAND:
                self.hold[2] = min(self.hold[2] + LAND_SPEED_MPS * dt, self.ground_down_m + 0.5)
            u = self.hoverhold.command(self._x, self.hold, dt)
        self.applied = np.asarray(u, dtype=float)
        return self.applied

    def settle(self, on_ground: bool) -> None:
        """After the plant's step: a landing that touched down disarms."""
        self.on_ground = on_ground
        if self.mode == LAND and on_ground and self.armed:
            self.armed = False
            self.mode = STANDBY
            self._text("info", "landed, disarmed")

    # ------------------------------------------------------------ requests

    def receive(self, u: np.ndarray, t: float) -> None:
        """A companion's rotor command, arriving at time t; it ends a failsafe."""
        self.command = u
        self.command_t = t
        if self.failsafe and self.armed:
            self.failsafe = False
            self.mode = OFFBOARD
            self._text("notice", "actuator commands back: offboard")

    def arm(self) -> str | None:
        self.armed = True
        if self.mode == STANDBY:
            self._enter(HOVER_HOLD)
        return None

    def disarm(self, force: bool = False) -> str | None:
        if not self.on_ground and not force:
            return self._refuse("disarm refused in flight (force: 21196)")
        self.armed = False
        self.mode = STANDBY
        self.failsafe = False
        return None

    def set_mode(self, mode: int, t: float) -> str | None:
        if mode not in MODE_NAMES:
            return self._refuse(f"unknown mode {mode}")
        if mode == OFFBOARD and not self.armed:
            return self._refuse("offboard refused: not armed")
        if mode == OFFBOARD and t - self.command_t > self.failsafe_timeout_s:
            return self._refuse("offboard refused: no actuator commands streaming")
        if mode == STANDBY and self.armed:
            return self._refuse("standby refused: armed (disarm)")
        self.failsafe = False
        self._enter(mode)
        return None

    def land(self) -> str | None:
        if not self.armed:
            return self._refuse("land refused: not armed")
        self.failsafe = False
        self._enter(LAND)
        return None

    def takeoff(self, height_m: float) -> str | None:
        """Hover-hold ``height_m`` above the ground."""
        if not self.armed:
            return self._refuse("takeoff refused: not armed")
        self._enter(HOVER_HOLD)
        self.hold[2] = self.ground_down_m - height_m
        return None

    def _enter(self, mode: int) -> None:
        x = self._x
        if mode in (HOVER_HOLD, LAND) and self.mode not in (HOVER_HOLD, LAND):
            self.hold = np.array([x[0], x[1], x[2], x[8]], dtype=float)
            self.hoverhold.reset()
        self.mode = mode

    def _text(self, severity: str, text: str) -> None:
        self.texts.append((severity, text))

    def _refuse(self, reason: str) -> str:
        self._text("warning", reason)
        return reason


class World:
    """Every helicopter of a flight: ``reset(seed)``, then ``step(commands, dt)``."""

    def __init__(
        self,
        airframes: Sequence[Airframe],
        *,
        gust: GustSpec | None = None,
        turbulence: TurbulenceSpec | None = None,
        ground_down_m: float = 0.0,
        failsafe_timeout_s: float = 0.3,
        max_plant_step_s: float = 0.002,
        seed: int = 0,
        fleet: FleetSpec | None = None,
        sysids: Sequence[int] | None = None,
        home: tuple[float, float, float] = (53.5232, -113.5263, 668.0),
        autopilot_factory: Callable[..., Autopilot] | None = None,
    ) -> None:
        if not airframes:
            raise ValueError("a world needs at least one airframe")
        if not (math.isfinite(max_plant_step_s) and max_plant_step_s > 0):
            raise ValueError(f"max_plant_step_s must be > 0, got {max_plant_step_s}")
        if not (math.isfinite(failsafe_timeout_s) and failsafe_timeout_s > 0):
            raise ValueError(f"failsafe_timeout_s must be > 0, got {failsafe_timeout_s}")
        self.airframes = tuple(airframes)
        self.n = len(self.airframes)
        self.gust = gust
        self.turbulence = turbulence if turbulence is not None else TurbulenceSpec(0.0)
        self.ground_down_m = float(ground_down_m)
        self.failsafe_timeout_s = float(failsafe_timeout_s)
        self.max_plant_step_s = float(max_plant_step_s)
        self.seed = seed
        # The fleet's clocks, origins and sensors (``sensors.py``); None or
        # an ideal fleet: the telemetry is the truth on the world's clock.
        self.fleet = fleet if fleet is not None and fleet.realism else None
        self.sysids = tuple(sysids) if sysids is not None else tuple(range(1, self.n + 1))
        self.home = home
        self.sensors: Sensors | None = None
        # What flies each helicopter: this module's Autopilot, or a firmware
        # profile's (sim_backend.autopilot), built anew on every reset.
        self.autopilot_factory = autopilot_factory or Autopilot
        self._k = np.empty((6, NX))
        self.perf = CpuPhases(enabled=False)  # the simulator hands in its own (CPU by phase)
        self._substeps: dict[float, int] = {}
        self.reset(seed)

    @classmethod
    def from_scenario(
        cls,
        scenario: Scenario,
        seed: int | None = None,
        failsafe_timeout_s: float = 0.3,
        max_plant_step_s: float = 0.002,
    ) -> World:
        """The scenario's helicopters (in its order), wind and ground, flown by
        its autopilot profile; ``seed`` overrides the scenario's."""
        from sim_backend.autopilot import autopilot_factory

        sysids = scenario.sysids
        gusty = scenario.targets(scenario.gust.targets) if scenario.gust else ()
        turbulent = scenario.targets(scenario.turbulence.targets)
        airframes = [
            Airframe(
                scenario.params,
                spec.initial_state(scenario.params),
                "air" if spec.start == "air" else "ground",
                scenario.uncertainty_leader_pct
                if spec.sysid == scenario.group_leader
                else scenario.uncertainty_followers_pct,
                gust=s in gusty,
                turbulence=s in turbulent,
            )
            for spec, s in zip(scenario.vehicles, sysids, strict=True)
        ]
        return cls(
            airframes,
            gust=scenario.gust,
            turbulence=scenario.turbulence,
            ground_down_m=scenario.ground_down_m,
            failsafe_timeout_s=failsafe_timeout_s,
            max_plant_step_s=max_plant_step_s,
            seed=scenario.seed if seed is None else seed,
            fleet=scenario.fleet,
            sysids=sysids,
            home=scenario.home,
            autopilot_factory=autopilot_factory(scenario.autopilot),
        )

    # ------------------------------------------------------------ contract

    def reset(self, seed: int | None = None) -> np.ndarray:
        """The world at t = 0 for ``seed`` (None: the last seed again); the truth states."""
        if seed is not None:
            self.seed = seed
        # One stream for the parameters, one for the wind: a change in how
        # much wind is drawn leaves the parameters of a seed as they were.
        params_seq, wind_seq = np.random.SeedSequence(self.seed).spawn(2)
        params_rng = np.random.default_rng(params_seq)
        self.truth = [
            a.truth if a.truth is not None else draw_truth(a.nominal, a.uncertainty_pct, params_rng)
            for a in self.airframes
        ]
        self._packed = [p.packed for p in self.truth]
        self.wind = Wind(
            self.n,
            self.gust,
            [a.gust for a in self.airframes],
            self.turbulence,
            [a.turbulence for a in self.airframes],
            np.random.default_rng(wind_seq),
        )
        self._x = np.array([a.x0 for a in self.airframes], dtype=float)
        self.autopilots = [
            self.autopilot_factory(a.nominal, self._x[i], a.start, self.ground_down_m, self.failsafe_timeout_s)
            for i, a in enumerate(self.airframes)
        ]
        self.t = 0.0
        self.steps = 0
        self._t_base, self._k_since, self._dt = 0.0, 0, None
        if self.fleet is not None:
            # Its own stream of the seed: the sensors' draws change neither
            # the parameters nor the wind of a seed.
            sensor_rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(2,)))
            self.sensors = Sensors(self.fleet, self.sysids, self.home, self._x, sensor_rng)
        return self._x.copy()

    def step(self, commands: np.ndarray | None, dt: float) -> np.ndarray:
        """Advance ``dt`` seconds under ``commands`` (``(n, 4)``, NaN rows: none
        new; None: none at all); the truth states after it."""
        if not (isinstance(dt, float | int) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number of seconds > 0, got {dt!r}")
        if commands is not None:
            u = np.asarray(commands, dtype=float)
            if u.shape != (self.n, NU):
                raise ValueError(
                    f"commands must have shape ({self.n}, {NU}): one row of rotor inputs per helicopter, got {u.shape}"
                )
            fresh = ~np.all(np.isnan(u), axis=1)
            for i in np.flatnonzero(fresh & ~np.all(np.isfinite(u), axis=1)):
                raise ValueError(f"commands[{i}] is not finite: {u[i].tolist()} (a row of NaN means no new command)")
            for i in np.flatnonzero(fresh):
                self.command(int(i), u[i])
        substeps = self._substeps.get(dt)
        if substeps is None:
            substeps = self._substeps[dt] = max(1, math.ceil(dt / self.max_plant_step_s - 1e-9))
        perf = self.perf
        left = perf.switch("wind")
        forces = self.wind.forces()
        perf.switch("plant")
        for i, ap in enumerate(self.autopilots):
            u_i = ap.control(self.t, dt)
            ap.settle(step_into(self._x[i], u_i, self._packed[i], forces[i], dt, substeps, self.ground_down_m, self._k))
        perf.switch("wind")
        self.wind.advance(dt)
        # t = k dt since the last change of dt, not a running sum: a constant
        # rate gives the exact grid (k * dt), however long the flight.
        if dt != self._dt:
            self._t_base, self._k_since, self._dt = self.t, 0, dt
        self._k_since += 1
        self.steps += 1
        self.t = self._t_base + self._k_since * dt
        if self.sensors is not None:
            perf.switch("sensors")
            self.sensors.sample(self.t, self._x)
        perf.switch(left)
        return self._x.copy()

    # ------------------------------------------------------------ state

    @property
    def states(self) -> np.ndarray:
        """The truth states now, ``(n, 12)`` (a read-only view)."""
        v = self._x.view()
        v.flags.writeable = False
        return v

    @property
    def applied(self) -> np.ndarray:
        """The inputs of the last step, ``(n, 4)``."""
        return np.array([ap.applied for ap in self.autopilots])

    # ------------------------------------------------------------ requests (at the world's time)

    def command(self, i: int, u: np.ndarray) -> None:
        """Helicopter i's companion command arrives now (finite, ``(4,)``);
        an autopilot that is rebooting hears none."""
        if self.sensors is not None and not self.sensors.online(i):
            return
        self.autopilots[i].receive(np.array(u, dtype=float), self.t)

    def arm(self, i: int) -> str | None:
        return self.autopilots[i].arm()

    def disarm(self, i: int, force: bool = False) -> str | None:
        return self.autopilots[i].disarm(force)

    def set_mode(self, i: int, mode: int) -> str | None:
        return self.autopilots[i].set_mode(mode, self.t)

    def land(self, i: int) -> str | None:
        return self.autopilots[i].land()

    def takeoff(self, i: int, height_m: float) -> str | None:
        return self.autopilots[i].takeoff(height_m)


def warm_up_world(scenario: Scenario, steps: int = 50) -> float:
    """Every kernel the simulator steps its vehicles with (the plant, the
    wind, the autopilot's hover-hold, the ground), once: a throwaway World
    of the scenario flown for ``steps`` control periods on the failsafe.
    Run before the simulator starts, so that its first steps do not compile
    (or load) them while companions wait. Returns the seconds it took."""
    t0 = time.perf_counter()
    world = World.from_scenario(scenario)
    dt = 1.0 / scenario.control_rate_hz
    world.reset()
    for _ in range(steps):
        world.step(None, dt)
    return time.perf_counter() - t0
