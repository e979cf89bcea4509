"""Scenario files: who flies, from where, in what weather, along which path.

One loader for every process: the simulator takes the vehicles, the
uncertainty and the wind; the companions take the path and the controller
settings; the ground station takes the formation and the duration. The
formation itself (``formation:``) is a mapping or a file name that the
ground station validates (``groundstation.formation``); here it is carried
as read.

See ``configs/paper_triangle6.yaml`` for the paper's scenario, documented.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.config.fleet import IDEAL, FleetSpec, parse_fleet
from companion.config.loader import CONFIG_DIR, ConfigError, Section, finite_float, load_heli_params, load_yaml
from companion.core.design import LEADER_FORECASTS, ControllerConfig
from companion.core.dynamics import hover_trim
from companion.core.params import HeliParams
from companion.core.path import PathSpec

SCHEMA = "heliform/scenario/1"
AUTOPILOTS = ("px4", "ardupilot")  # the SITL's autopilot profiles (companion.mav.autopilots)
OUTPUTS = ("actuators", "attitude")  # SET_ACTUATOR_CONTROL_TARGET or SET_ATTITUDE_TARGET
DEFAULT_SCENARIO = CONFIG_DIR / "paper_triangle6.yaml"
# A formation file without ``min_separation_m`` keeps its helicopters this far
# apart (the ground station's formation loader uses the same default).
DEFAULT_MIN_SEPARATION_M = 1.5


@dataclass(frozen=True)
class VehicleSpec:
    """One helicopter's MAVLink system id and where it starts (NED, m; yaw deg)."""

    sysid: int
    north_m: float
    east_m: float
    down_m: float
    yaw_deg: float = 0.0
    start: str = "air"  # "air": at rest in the air, in the simulator's hover-hold; "ground": disarmed on it

    def initial_state(self, params: HeliParams) -> np.ndarray:
        x = hover_trim(params, math.radians(self.yaw_deg)).state.copy() if self.start == "air" else np.zeros(12)
        x[0:3] = (self.north_m, self.east_m, self.down_m if self.start == "air" else 0.0)
        x[8] = math.radians(self.yaw_deg)
        return x


@dataclass(frozen=True)
class GustSpec:
    """A force on the chosen helicopters between start_s and end_s, with
    raised-cosine ramps of ramp_s at both ends [N, inertial NED]."""

    start_s: float
    end_s: float
    force_n: tuple[float, float, float]
    ramp_s: float = 1.0
    targets: str | tuple[int, ...] = "followers"  # "followers", "all", or system ids


@dataclass(frozen=True)
class TurbulenceSpec:
    """Gauss-Markov force per helicopter: standard deviation and correlation time."""

    std_n: float = 0.0
    time_constant_s: float = 2.0
    targets: str | tuple[int, ...] = "all"


@dataclass(frozen=True)
class ScheduleEntry:
    """A formation change at simulated time ``at_s``: from then on the group
    moves to ``formation`` (a file, found as the scenario's own formation is)
    over ``transition_s``. The ground station plans it before the flight."""

    at_s: float
    formation: str
    transition_s: float = 10.0
    keep_order: bool = False  # the file's helicopters to the file's slots (no reassignment)


@dataclass(frozen=True)
class CampaignSpec:
    """What a flight campaign (``heliform-gcs campaign``) varies beyond the
    seed, which already draws the uncertainty and the turbulence: each
    vehicle's start is moved by up to ``start_offset_m`` along north, east
    and down (uniform, independently) and turned by up to ``start_yaw_deg``;
    errors count as converged from ``settle_s`` of simulated time on (None:
    10 s, or half the flight when it is shorter than 20 s)."""

    start_offset_m: float = 0.0
    start_yaw_deg: float = 0.0
    settle_s: float | None = None

    def settle_for(self, duration_s: float) -> float:
        return self.settle_s if self.settle_s is not None else min(10.0, duration_s / 2)


@dataclass(frozen=True)
class Scenario:
    name: str
    file: str
    params: HeliParams
    params_file: str
    seed: int
    duration_s: float
    control_rate_hz: float
    home: tuple[float, float, float]  # lat deg, lon deg, alt m (AMSL)
    group_leader: int  # the system id that tracks the path
    vehicles: tuple[VehicleSpec, ...]
    path: PathSpec
    uncertainty_leader_pct: float = 0.0
    uncertainty_followers_pct: float = 0.0
    gust: GustSpec | None = None
    turbulence: TurbulenceSpec = field(default_factory=TurbulenceSpec)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    formation: Any = None  # mapping or file name, validated by the ground station
    ground_down_m: float = 0.0
    fleet: FleetSpec = IDEAL  # clocks, origins, sensors, faults (companion/config/fleet.py)
    schedule: tuple[ScheduleEntry, ...] = ()
    autopilot: str = "px4"  # the SITL's autopilot profile (docs/autopilots.md)
    output: str = "actuators"  # what the companions send: rotor commands or attitude targets
    campaign: CampaignSpec = field(default_factory=CampaignSpec)

    @property
    def sysids(self) -> tuple[int, ...]:
        return tuple(v.sysid for v in self.vehicles)

    def vehicle(self, sysid: int) -> VehicleSpec:
        for v in self.vehicles:
            if v.sysid == sysid:
                return v
        raise KeyError(sysid)

    def targets(self, spec: str | tuple[int, ...]) -> tuple[int, ...]:
        if spec == "all":
            return self.sysids
        if spec == "followers":
            return tuple(s for s in self.sysids if s != self.group_leader)
        if spec == "none":
            return ()
        return tuple(spec)

    def with_changes(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)


def _targets(s: Section, name: str, default: str, sysids: set[int]) -> str | tuple[int, ...]:
    v = s.raw(name, default)
    if isinstance(v, str):
        if v not in ("all", "followers", "none"):
            raise s.error(f"must be all, followers, none or a list of system ids; got {v!r}", name)
        return v
    if isinstance(v, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in v):
        # The simulator would silently leave an unknown id out.
        for i in v:
            if i not in sysids:
                raise s.error(f"system id {i} is not one of the vehicles", name)
        return tuple(v)
    raise s.error("must be all, followers, none or a list of system ids", name)


_CONTROLLER_DEFAULTS = ControllerConfig()


def _controller(s: Section) -> ControllerConfig:
    # Every field is read (with its default), so a typo is an unknown key
    # that lists the real ones.
    values: dict[str, Any] = {}
    for f in dataclasses.fields(ControllerConfig):
        default = getattr(_CONTROLLER_DEFAULTS, f.name)
        if isinstance(default, bool):
            values[f.name] = s.boolean(f.name, default)
        elif f.name == "leader_forecast":
            values[f.name] = s.string(f.name, default, choices=LEADER_FORECASTS)
        elif isinstance(default, int):
            values[f.name] = s.integer(f.name, default, minimum=1)
        elif isinstance(default, tuple):
            values[f.name] = s.numbers(f.name, len(default), default)
        else:
            values[f.name] = s.number(f.name, default)
    s.done()
    # The defaults are valid, so a value that fails on its own is the one at
    # fault: name its key ("controller.zeta: must be ...").
    for key in s.data:
        try:
            ControllerConfig(**{key: values[key]})
        except ValueError as exc:
            message = str(exc)
            raise s.error(message.removeprefix(f"{key} "), key) from None
    try:
        return ControllerConfig(**values)
    except ValueError as exc:
        raise s.error(str(exc)) from None


def _referenced_file(s: Section, name: str, path: Path) -> Path:
    """``path`` if it exists; else an error at the key that names it (the
    file's own errors name that file)."""
    if not path.exists():
        raise s.error(f"{path}: no such file", name)
    return path


def parse_scenario(data: Any, file: str | Path) -> Scenario:
    file = Path(file)
    top = Section(data, file)
    top.string("schema", choices=(SCHEMA,))
    name = top.string("name")
    params_name = top.string("helicopter", "ikarus_eco.yaml")
    params_path = (file.parent / params_name) if not Path(params_name).is_absolute() else Path(params_name)
    params = load_heli_params(_referenced_file(top, "helicopter", params_path))
    seed = top.integer("seed", 1, minimum=0)
    duration = top.number("duration_s", above=0.0)
    rate = top.number("control_rate_hz", 100.0, above=0.0, maximum=1000.0)
    hm = top.section("home", {"lat_deg": 53.5232, "lon_deg": -113.5263, "alt_m": 668.0})
    home = (
        hm.number("lat_deg", minimum=-90, maximum=90),
        hm.number("lon_deg", minimum=-180, maximum=180),
        hm.number("alt_m"),
    )
    hm.done()
    ground = top.number("ground_down_m", 0.0)

    vehicles = []
    seen: set[int] = set()
    raw_vehicles = top.raw("vehicles")
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise top.error("must be a non-empty list of vehicles", "vehicles")
    for i, item in enumerate(raw_vehicles):
        v = Section(item, file, f"vehicles[{i}]")
        sysid = v.integer("sysid", minimum=1, maximum=250)
        if sysid in seen:
            raise v.error(f"system id {sysid} appears twice", "sysid")
        seen.add(sysid)
        start = v.string("start", "air", choices=("air", "ground"))
        down = v.number("down_m", -10.0)
        if start == "air" and down >= ground:
            raise v.error(f"an air start must be above the ground (down_m < {ground:g})", "down_m")
        vehicles.append(
            VehicleSpec(sysid, v.number("north_m"), v.number("east_m"), down, v.number("yaw_deg", 0.0), start)
        )
        v.done()
    leader = top.integer("group_leader", vehicles[0].sysid)
    if leader not in seen:
        raise top.error(f"system id {leader} is not one of the vehicles", "group_leader")

    ps = top.section("path")
    wps = ps.raw("waypoints_m")
    if not isinstance(wps, list) or not wps:
        raise ps.error("must be a list of [north, east, down] points", "waypoints_m")
    points = []
    for j, w in enumerate(wps):
        if not isinstance(w, list) or len(w) != 3:
            got = f"a list of {len(w)}" if isinstance(w, list) else repr(w)
            raise ps.error(f"point {j} must be [north, east, down] in m, got {got}", "waypoints_m")
        coords = [None if isinstance(c, bool) or not isinstance(c, int | float) else finite_float(c) for c in w]
        if None in coords:
            raise ps.error(f"point {j} must be [north, east, down] in m, finite numbers; got {w!r}", "waypoints_m")
        points.append(tuple(coords))
    yaw = ps.raw("yaw_deg", "along")
    if yaw != "along" and (isinstance(yaw, bool) or not isinstance(yaw, int | float)):
        raise ps.error("must be 'along' or a heading in degrees", "yaw_deg")
    path = PathSpec(
        tuple(points),
        ps.number("speed_mps", 2.0, above=0.0),
        ps.number("corner_radius_m", 10.0, minimum=0.0),
        ps.number("ramp_s", 5.0, minimum=0.0),
        None if yaw == "along" else float(yaw),
    )
    ps.done()

    un = top.section("uncertainty", {})
    unc_leader = un.number("leader_pct", 0.0, minimum=0.0, maximum=50.0)
    unc_followers = un.number("followers_pct", 0.0, minimum=0.0, maximum=50.0)
    un.done()

    wind = top.section("wind", {})
    gust = None
    if wind.has("gust"):
        g = wind.section("gust")
        start_s, end_s = g.number("start_s", minimum=0.0), g.number("end_s", minimum=0.0)
        if end_s <= start_s:
            raise g.error(f"end_s ({end_s:g}) must be after start_s ({start_s:g})", "end_s")
        gust = GustSpec(
            start_s,
            end_s,
            g.numbers("force_n", 3),
            g.number("ramp_s", 1.0, minimum=0.0),
            _targets(g, "targets", "followers", seen),
        )
        g.done()
    turb = TurbulenceSpec()
    if wind.has("turbulence"):
        tb = wind.section("turbulence")
        turb = TurbulenceSpec(
            tb.number("std_n", minimum=0.0),
            tb.number("time_constant_s", 2.0, above=0.0),
            _targets(tb, "targets", "all", seen),
        )
        tb.done()
    wind.done()

    autopilot = top.string("autopilot", "px4", choices=AUTOPILOTS)
    output = top.string("output", "actuators", choices=OUTPUTS)
    if autopilot == "ardupilot" and output == "actuators":
        raise top.error("autopilot ardupilot takes no actuator controls (GUIDED flies attitude targets)", "output")
    controller = _controller(top.section("controller", {}))
    formation = top.raw("formation", None)
    if formation is not None and not isinstance(formation, str | dict):
        raise top.error("must be a formation file name or a formation mapping", "formation")
    if isinstance(formation, str):
        # Found as groundstation.formation.load_formation finds it; its
        # contents are validated there, against the vehicles.
        fp = Path(formation)
        _referenced_file(top, "formation", fp if fp.is_absolute() or fp.exists() else file.parent / fp)
    fleet = parse_fleet(top.raw("fleet", None), str(file), seen)
    schedule = _schedule(top, file, duration)
    if formation is not None:
        _check_start_separation(vehicles, _formation_limit(top, formation, file), file)
    campaign = _campaign(top.section("campaign", {}), vehicles, ground, duration)
    top.done()
    return Scenario(
        name=name,
        file=str(file),
        params=params,
        params_file=str(params_path),
        seed=seed,
        duration_s=duration,
        control_rate_hz=rate,
        home=home,
        group_leader=leader,
        vehicles=tuple(vehicles),
        path=path,
        uncertainty_leader_pct=unc_leader,
        uncertainty_followers_pct=unc_followers,
        gust=gust,
        turbulence=turb,
        controller=controller,
        formation=formation,
        ground_down_m=ground,
        fleet=fleet,
        schedule=schedule,
        autopilot=autopilot,
        output=output,
        campaign=campaign,
    )


def _campaign(s: Section, vehicles: list[VehicleSpec], ground: float, duration: float) -> CampaignSpec:
    spec = CampaignSpec(
        s.number("start_offset_m", 0.0, minimum=0.0, maximum=10.0),
        s.number("start_yaw_deg", 0.0, minimum=0.0, maximum=180.0),
        s.number("settle_s", minimum=0.0) if s.has("settle_s") else None,
    )
    s.done()
    if spec.settle_s is not None and spec.settle_s >= duration:
        raise s.error(f"must be before the end of the flight (duration_s {duration:g})", "settle_s")
    for v in vehicles:
        # An offset must never start an air start in (or under) the ground.
        if v.start == "air" and v.down_m + spec.start_offset_m >= ground:
            raise s.error(
                f"vehicle {v.sysid} at down_m {v.down_m:g} could start at or below the ground "
                f"(ground_down_m {ground:g})",
                "start_offset_m",
            )
    return spec


def _formation_file(file: Path, name: str) -> Path:
    fp = Path(name)
    return fp if fp.is_absolute() or fp.exists() else file.parent / fp


def _schedule(top: Section, file: Path, duration: float) -> tuple[ScheduleEntry, ...]:
    """``schedule:``: a list of {at_s, formation, transition_s}, in time order,
    each change over before the next begins and begun before the flight ends."""
    raw = top.raw("schedule", [])
    if not isinstance(raw, list):
        raise top.error("must be a list of {at_s, formation, transition_s, keep_order} entries", "schedule")
    out: list[ScheduleEntry] = []
    for i, item in enumerate(raw):
        e = Section(item, file, f"schedule[{i}]")
        at_s = e.number("at_s", minimum=0.0)
        if at_s >= duration:
            raise e.error(f"{at_s:g} s is not before the flight's end (duration_s = {duration:g})", "at_s")
        name = e.string("formation")
        _referenced_file(e, "formation", _formation_file(file, name))
        transition = e.number("transition_s", 10.0, minimum=0.0)
        if out and at_s < out[-1].at_s + out[-1].transition_s:
            prev = out[-1]
            raise e.error(
                f"{at_s:g} s is before the previous change ends ({prev.at_s:g} + {prev.transition_s:g} s)", "at_s"
            )
        keep = e.boolean("keep_order", False)
        e.done()
        out.append(ScheduleEntry(at_s, name, transition, keep))
    return tuple(out)


def _formation_limit(top: Section, formation: Any, file: Path) -> float:
    """The formation's ``min_separation_m`` as written (its other keys are
    the ground station's to validate)."""
    data = formation if isinstance(formation, dict) else load_yaml(_formation_file(file, formation))
    value = data.get("min_separation_m", DEFAULT_MIN_SEPARATION_M) if isinstance(data, dict) else None
    if isinstance(value, bool) or not isinstance(value, int | float) or not finite_float(value) or value <= 0:
        return DEFAULT_MIN_SEPARATION_M  # the formation's own loader names the bad value
    return float(value)


def _check_start_separation(vehicles: list[VehicleSpec], limit: float, file: Path) -> None:
    """Two helicopters starting closer than the formation's limit would start
    in a breach: refused here, with the pair and the distance."""
    for j, b in enumerate(vehicles):
        pb = np.array([b.north_m, b.east_m, b.down_m if b.start == "air" else 0.0])
        for a in vehicles[:j]:
            pa = np.array([a.north_m, a.east_m, a.down_m if a.start == "air" else 0.0])
            d = float(np.linalg.norm(pa - pb))
            if d < limit:
                raise ConfigError(
                    f"{file}: vehicles[{j}]: helicopter {b.sysid} starts {d:.2f} m from helicopter {a.sysid}, "
                    f"closer than the formation's min_separation_m = {limit:g}"
                )


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load and validate a scenario (default: the paper's six helicopters)."""
    p = DEFAULT_SCENARIO if path is None else Path(path)
    if not p.exists() and not p.is_absolute() and (CONFIG_DIR / p).exists():
        p = CONFIG_DIR / p
    try:
        return parse_scenario(load_yaml(p), p)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{p}: {exc}") from None


def scenario_with(scenario: Scenario, changes: dict[str, Any], path: str | Path) -> Scenario:
    """The scenario with some of its top-level keys given other values
    (``changes``, e.g. ``{"fleet": "ideal"}``), written to ``path`` for the
    simulator and the companions to read (its helicopter and formation
    files named by absolute path, as they were relative to its own
    folder), and loaded."""
    import yaml

    src = Path(scenario.file)
    data = load_yaml(src)
    data["helicopter"] = str(Path(scenario.params_file).resolve())
    if isinstance(data.get("formation"), str):
        data["formation"] = str(_formation_file(src, data["formation"]).resolve())
    data.update(changes)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_scenario(path)
