"""The fleet as it is: separate clocks, separate EKF origins, noisy navigation, faults.

A scenario's ``fleet:`` key says how far the simulated fleet departs from
the ideal one (one clock, one origin, perfect sensors), and how the
companions bring their vehicles' telemetry into the group's frame and time:

* ``fleet: ideal`` (also the default when the key is absent): the ideal
  world; the companions use time since boot and LOCAL_POSITION_NED as they
  come, as all boards shared one clock and one origin.
* ``fleet: real``: every default below on.
* a mapping: ``real`` with the keys given changed (see
  ``configs/paper_triangle6.yaml`` and docs/fleet.md).

The simulator draws each vehicle's boot age, drift, Unix-time error and EKF
origin from the seed (``sim_backend/sensors.py``); a vehicle's entry under
``vehicles:`` fixes any of them. Everything here is a frozen record; the
random draws happen in the simulator.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from companion.config.loader import Section


@dataclass(frozen=True)
class NavNoise:
    """Position and velocity error of an autopilot's navigation output, per axis.

    ``pos_white_m``: white noise (horizontal, vertical) [m] at the stream
    rate; ``pos_bias_m``: a first-order Gauss-Markov bias (stationary
    standard deviation, horizontal and vertical) [m] with correlation time
    ``bias_tau_s`` -- the slow random walk of a GNSS solution;
    ``vel_white_mps``: white velocity noise (horizontal, vertical) [m/s].
    """

    name: str
    pos_white_m: tuple[float, float] = (0.0, 0.0)
    pos_bias_m: tuple[float, float] = (0.0, 0.0)
    bias_tau_s: float = 60.0
    vel_white_mps: tuple[float, float] = (0.0, 0.0)

    @property
    def perfect(self) -> bool:
        return not any((*self.pos_white_m, *self.pos_bias_m, *self.vel_white_mps))


# Presets. The receiver figures are the manufacturers' published ones; CEP
# (50 % of fixes within) is 1.1774 standard deviations of one horizontal axis,
# a vertical R50 is 0.6745 standard deviations.
NAV_PRESETS = {
    "perfect": NavNoise("perfect"),
    # RTK fixed: u-blox ZED-F9P data sheet (UBX-17051259), "Position accuracy
    # RTK 0.01 m + 1 ppm CEP" horizontal, "0.01 m + 1 ppm R50" vertical,
    # velocity accuracy 0.05 m/s. 1 cm CEP is 0.85 cm per axis, split here
    # into white noise (0.5 cm) and a slow multipath bias (0.7 cm, 60 s);
    # vertical 1.5 cm likewise. The autopilot's EKF fuses the receiver's
    # 0.05 m/s with the IMU; its output is taken as 0.03 m/s white.
    "rtk": NavNoise("rtk", (0.005, 0.008), (0.007, 0.012), 60.0, (0.03, 0.03)),
    # Standalone GNSS: the same receiver without corrections, "PVT 1.5 m CEP"
    # (u-blox ZED-F9P data sheet), velocity 0.05 m/s. A standalone fix's error
    # is mostly slow (ionosphere, orbits, multipath): a bias of 1.25 m per
    # axis (with the white part, 1.5 m CEP) correlated over 300 s, and 0.1 m
    # of white noise left after the EKF's smoothing. The data sheet gives no
    # vertical figure: 1.6 times the horizontal (2 m), the usual ratio of
    # vertical to horizontal dilution of precision (chosen).
    "gnss": NavNoise("gnss", (0.1, 0.15), (1.25, 2.0), 300.0, (0.05, 0.08)),
}

FAULT_KINDS = ("glitch", "origin_reset", "reboot")


@dataclass(frozen=True)
class Fault:
    """One scheduled fault on one vehicle at simulated time ``at_s``.

    ``glitch``: the navigation solution jumps by ``jump_m`` (NED) for
    ``duration_s``, reached with the EKF's fusion time constant ``tau_s``
    (a jump inside ArduPilot's ``EK3_GLITCH_RAD``, 25 m by default, is fused,
    not rejected). ``origin_reset``: the EKF origin moves to the vehicle's
    position (LOCAL_POSITION_NED jumps; GPS_GLOBAL_ORIGIN says where).
    ``reboot``: the autopilot is silent for ``duration_s``, then its boot
    clock starts again from 0 and it sets a new EKF origin where it is.
    """

    kind: str
    sysid: int
    at_s: float
    duration_s: float = 5.0
    jump_m: tuple[float, float, float] = (5.0, 0.0, 0.0)
    tau_s: float = 0.5


@dataclass(frozen=True)
class VehicleOverrides:
    """Fixed values for one vehicle (None: drawn from the seed, or the fleet's)."""

    boot_age_s: float | None = None
    drift_ppm: float | None = None
    unix_error_ms: float | None = None
    origin_offset_m: tuple[float, float, float] | None = None
    nav: str | None = None
    gps_time: bool = True  # False: SYSTEM_TIME carries no Unix time (its companion syncs by TIMESYNC)


@dataclass(frozen=True)
class CompanionFrame:
    """How companions bring telemetry to the group's frame and time.

    ``clock``: ``gps`` (SYSTEM_TIME's Unix time; TIMESYNC with the
    companions that have it where a vehicle has none) or ``boot`` (time since
    boot as it comes: all boards one clock). ``frame``: ``group`` (every
    position converted to the frame at the scenario's ``home``) or ``local``
    (LOCAL_POSITION_NED as it comes: all origins one). ``position_gain`` /
    ``velocity_gain``: the state filter's constant gains per sample (0 and 1:
    no filter; docs/fleet.md gives their lag).
    """

    clock: str = "gps"
    frame: str = "group"
    position_gain: float = 0.2
    velocity_gain: float = 0.3

    @property
    def filtered(self) -> bool:
        return self.position_gain < 1.0 or self.velocity_gain < 1.0


@dataclass(frozen=True)
class FleetSpec:
    """The simulated fleet's departures from the ideal one, and the companions' answer to them."""

    realism: bool = True
    epoch_unix_s: float = 1_781_006_400.0  # 2026-06-09 12:00 UTC: the Unix time of the flight's t = 0
    clocks: bool = True
    boot_age_s: tuple[float, float] = (20.0, 600.0)  # drawn uniformly: booted seconds to minutes before t = 0
    drift_ppm: float = 20.0  # standard deviation of a board clock's rate error
    unix_error_ms: float = 1.0  # standard deviation of SYSTEM_TIME's Unix time against true time
    origins: bool = True
    origin_offset_m: tuple[float, float] = (3.0, 30.0)  # horizontal distance from home, drawn uniformly
    origin_alt_m: float = 0.5  # standard deviation of the origin's altitude
    nav: str = "rtk"
    attitude_noise_deg: float = 0.1
    yaw_noise_deg: float = 0.3
    rate_noise_dps: float = 0.3
    estimator_latency_ms: float = 5.0
    link_delay_ms: float = 3.0
    link_jitter_ms: float = 2.0
    faults: tuple[Fault, ...] = ()
    vehicles: dict[int, VehicleOverrides] = field(default_factory=dict)
    companion: CompanionFrame = field(default_factory=CompanionFrame)

    def nav_for(self, sysid: int) -> NavNoise:
        o = self.vehicles.get(sysid)
        name = o.nav if o is not None and o.nav is not None else self.nav
        return NAV_PRESETS[name]


IDEAL = FleetSpec(
    realism=False,
    clocks=False,
    origins=False,
    nav="perfect",
    attitude_noise_deg=0.0,
    yaw_noise_deg=0.0,
    rate_noise_dps=0.0,
    estimator_latency_ms=0.0,
    link_delay_ms=0.0,
    link_jitter_ms=0.0,
    companion=CompanionFrame("boot", "local", 1.0, 1.0),
)
REAL = FleetSpec()


def parse_fleet(raw: Any, file: str, sysids: set[int]) -> FleetSpec:
    """``fleet:`` of a scenario: ``ideal``, ``real`` or a mapping over ``real``."""
    if raw is None or raw == "ideal":
        return IDEAL
    if raw == "real":
        return REAL
    if isinstance(raw, str):
        raise Section({}, file, "fleet").error(f"must be ideal, real or a mapping; got {raw!r}")
    s = Section(raw, file, "fleet")
    d = REAL
    base = s.string("base", "real", choices=("real", "ideal"))
    if base == "ideal":
        d = IDEAL
    values: dict[str, Any] = {}
    values["realism"] = True
    values["epoch_unix_s"] = s.number("epoch_unix_s", d.epoch_unix_s, minimum=0.0)
    values["clocks"] = s.boolean("clocks", d.clocks)
    values["boot_age_s"] = _range(s, "boot_age_s", d.boot_age_s)
    values["drift_ppm"] = s.number("drift_ppm", d.drift_ppm, minimum=0.0, maximum=1000.0)
    values["unix_error_ms"] = s.number("unix_error_ms", d.unix_error_ms, minimum=0.0, maximum=10_000.0)
    values["origins"] = s.boolean("origins", d.origins)
    values["origin_offset_m"] = _range(s, "origin_offset_m", d.origin_offset_m)
    values["origin_alt_m"] = s.number("origin_alt_m", d.origin_alt_m, minimum=0.0, maximum=100.0)
    values["nav"] = s.string("nav", d.nav, choices=tuple(NAV_PRESETS))
    values["attitude_noise_deg"] = s.number("attitude_noise_deg", d.attitude_noise_deg, minimum=0.0, maximum=10.0)
    values["yaw_noise_deg"] = s.number("yaw_noise_deg", d.yaw_noise_deg, minimum=0.0, maximum=10.0)
    values["rate_noise_dps"] = s.number("rate_noise_dps", d.rate_noise_dps, minimum=0.0, maximum=50.0)
    values["estimator_latency_ms"] = s.number(
        "estimator_latency_ms", d.estimator_latency_ms, minimum=0.0, maximum=200.0
    )
    values["link_delay_ms"] = s.number("link_delay_ms", d.link_delay_ms, minimum=0.0, maximum=200.0)
    values["link_jitter_ms"] = s.number("link_jitter_ms", d.link_jitter_ms, minimum=0.0, maximum=50.0)
    faults = []
    raw_faults = s.raw("faults", [])
    if not isinstance(raw_faults, list):
        raise s.error("must be a list of faults", "faults")
    for i, item in enumerate(raw_faults):
        f = Section(item, file, f"fleet.faults[{i}]")
        kind = f.string("kind", choices=FAULT_KINDS)
        sysid = f.integer("sysid")
        if sysid not in sysids:
            raise f.error(f"system id {sysid} is not one of the vehicles", "sysid")
        default_duration = 3.0 if kind == "reboot" else 5.0
        faults.append(
            Fault(
                kind,
                sysid,
                f.number("at_s", minimum=0.0),
                f.number("duration_s", default_duration, above=0.0, maximum=600.0),
                f.numbers("jump_m", 3, Fault.jump_m),
                f.number("tau_s", Fault.tau_s, minimum=0.0, maximum=60.0),
            )
        )
        f.done()
    values["faults"] = tuple(faults)
    overrides: dict[int, VehicleOverrides] = {}
    if s.has("vehicles"):
        for key, v in s.sections("vehicles"):
            try:
                sysid = int(key)
            except ValueError:
                raise s.error(f"{key!r} is not a system id", "vehicles") from None
            if sysid not in sysids:
                raise s.error(f"system id {sysid} is not one of the vehicles", "vehicles")
            overrides[sysid] = VehicleOverrides(
                v.number("boot_age_s", None, minimum=0.0) if v.has("boot_age_s") else None,
                v.number("drift_ppm", None, minimum=-1000.0, maximum=1000.0) if v.has("drift_ppm") else None,
                v.number("unix_error_ms", None) if v.has("unix_error_ms") else None,
                v.numbers("origin_offset_m", 3) if v.has("origin_offset_m") else None,
                v.string("nav", choices=tuple(NAV_PRESETS)) if v.has("nav") else None,
                v.boolean("gps_time", True),
            )
            v.done()
    values["vehicles"] = overrides
    c = s.section("companion", {})
    dc = d.companion
    gains_default = "off" if not dc.filtered else None
    filt = c.raw("filter", gains_default)
    if filt == "off":
        pos_gain, vel_gain = 1.0, 1.0
    elif filt is None:
        pos_gain, vel_gain = dc.position_gain, dc.velocity_gain
    else:
        fs = Section(filt, file, "fleet.companion.filter")
        pos_gain = fs.number("position_gain", CompanionFrame.position_gain, above=0.0, maximum=1.0)
        vel_gain = fs.number("velocity_gain", CompanionFrame.velocity_gain, above=0.0, maximum=1.0)
        fs.done()
    values["companion"] = CompanionFrame(
        c.string("clock", dc.clock, choices=("gps", "boot")),
        c.string("frame", dc.frame, choices=("group", "local")),
        pos_gain,
        vel_gain,
    )
    c.done()
    s.done()
    return dataclasses.replace(d, **values)


def _range(s: Section, name: str, default: tuple[float, float]) -> tuple[float, float]:
    if not s.has(name):
        s.raw(name, None)
        return default
    v = s.raw(name)
    if isinstance(v, int | float) and not isinstance(v, bool):
        lo = hi = float(v)
    else:
        lo, hi = s.numbers(name, 2)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
        raise s.error(f"must be a number >= 0 or a range [low, high] with 0 <= low <= high; got {v!r}", name)
    return (lo, hi)


__all__ = [
    "FAULT_KINDS",
    "IDEAL",
    "NAV_PRESETS",
    "REAL",
    "CompanionFrame",
    "Fault",
    "FleetSpec",
    "NavNoise",
    "VehicleOverrides",
    "parse_fleet",
]
