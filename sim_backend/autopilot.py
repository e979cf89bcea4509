"""Autopilot profiles of the SITL: each helicopter behaves towards its
companion as PX4 or ArduPilot does (docs/autopilots.md).

A profile fixes what the MAVLink side of a vehicle says and accepts (the
HEARTBEAT's autopilot and custom modes, the set-points of its offboard
mode, its parameters and capability bits; ``vehicle.py``) and how its
autopilot flies (``FirmwareAutopilot``, the world's ``Autopilot`` with
attitude set-points and the firmware's offboard-loss behaviour):

* ``px4``: OFFBOARD takes SET_ACTUATOR_CONTROL_TARGET group 0 (as PX4 up to
  v1.13) and SET_ATTITUDE_TARGET; set-points must stream before OFFBOARD is
  accepted; ``COM_OF_LOSS_T`` (1 s) without one, then ``COM_OBL_RC_ACT``
  (0: Position mode, a position hold; 4: Land; 5: Hold).
* ``ardupilot``: GUIDED takes SET_ATTITUDE_TARGET only (actuator controls
  are ignored, as ArduCopter has no handler for them); entered, it holds
  its position until a target comes; ``GUID_TIMEOUT`` (3 s) without one,
  it levels, stops rotating and holds its altitude, still in GUIDED
  (ArduCopter's ``ModeGuided::angle_control_run``).

Internally the world keeps its four modes (``world.py``); a profile maps
them to and from the firmware's custom modes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.core.params import HeliParams
from companion.mav.autopilots import (
    ARDUPILOT,
    DEFAULT_PROFILE,
    HOLD,
    LAND,
    OFFBOARD,
    PX4,
    STANDBY,
    AutopilotProfile,
    profile_named,
)
from companion.mav.codec import mav
from sim_backend.attitude_loop import ARDUPILOT_GAINS, PX4_GAINS, AttitudeLoop, AttitudeSetpoint, LevelHold, LoopGains
from sim_backend.world import HOVER_HOLD as W_HOLD
from sim_backend.world import LAND as W_LAND
from sim_backend.world import NU, Autopilot
from sim_backend.world import OFFBOARD as W_OFFBOARD

ACTUATORS, ATTITUDE = "actuators", "attitude"  # what drives the rotors in offboard

PX4_POSCTL = PX4.custom_mode_named("POSCTL")
PX4_LOITER = PX4.mode(HOLD)
PX4_LAND = PX4.mode(LAND)
# COM_OBL_RC_ACT: the mode that follows an offboard loss (of PX4's values,
# those the SITL flies: Position mode, Land, Hold).
PX4_LOSS_ACTIONS = {0: PX4_POSCTL, 4: PX4_LAND, 5: PX4_LOITER}

_CAPS = (
    mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)


def _version(major: int, minor: int, patch: int) -> int:
    """flight_sw_version: major.minor.patch, release type 255 (official)."""
    return (major << 24) | (minor << 16) | (patch << 8) | 0xFF


@dataclass(frozen=True)
class Firmware:
    """One profile: the wire numbers (``profile``), the attitude loop's
    gains, what an offboard loss does, the position holds a ground station
    may ask for, and AUTOPILOT_VERSION's fields."""

    profile: AutopilotProfile
    gains: LoopGains
    loss_action: str  # "mode": a failsafe mode (COM_OBL_RC_ACT); "level": level and hold altitude in GUIDED
    holds: tuple[int, ...]  # custom modes flown as the world's position hold
    capabilities: int
    version: int
    attitude_param_names: tuple[str, str, str]
    sysid_param: str
    # Stay in offboard without set-points streaming first (GUIDED holds position).
    offboard_needs_stream: bool

    @property
    def name(self) -> str:
        return self.profile.name

    def world_mode(self, custom_mode: int) -> int | None:
        """The world's mode that flies a custom mode, None if not emulated."""
        p = self.profile
        if custom_mode == p.mode(OFFBOARD):
            return W_OFFBOARD
        if custom_mode in self.holds:
            return W_HOLD
        if custom_mode == p.mode(LAND):
            return W_LAND
        return None


PX4_FIRMWARE = Firmware(
    PX4,
    PX4_GAINS,
    "mode",
    (PX4_LOITER, PX4_POSCTL),
    # PX4 up to v1.13 (the actuator-control set-point); no FTP, no mission.
    _CAPS,
    _version(1, 13, 3),
    ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P"),
    "MAV_SYS_ID",
    True,
)
ARDUPILOT_FIRMWARE = Firmware(
    ARDUPILOT,
    ARDUPILOT_GAINS,
    "level",
    tuple(ARDUPILOT.custom_mode_named(n) for n in ("LOITER", "POSHOLD", "BRAKE")),
    _CAPS | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    _version(4, 5, 7),
    ("ATC_ANG_RLL_P", "ATC_ANG_PIT_P", "ATC_ANG_YAW_P"),
    "SYSID_THISMAV",
    False,
)
FIRMWARES = {f.name: f for f in (PX4_FIRMWARE, ARDUPILOT_FIRMWARE)}
DEFAULT_FIRMWARE = FIRMWARES[DEFAULT_PROFILE.name]


def firmware_named(name: str) -> Firmware:
    """The profile called ``name``; ValueError naming the choices."""
    return FIRMWARES[profile_named(name).name]


class FirmwareAutopilot(Autopilot):
    """The world's autopilot as one firmware flies it: rotor commands or
    attitude set-points in offboard, and that firmware's offboard loss.

    With actuator commands (PX4) it is the world's ``Autopilot`` unchanged:
    the same inputs, step for step."""

    def __init__(
        self,
        nominal: HeliParams,
        x: np.ndarray,
        start: str,
        ground_down_m: float,
        failsafe_timeout_s: float,
        firmware: Firmware = DEFAULT_FIRMWARE,
    ) -> None:
        super().__init__(nominal, x, start, ground_down_m, failsafe_timeout_s)
        self.firmware = firmware
        self.loop = AttitudeLoop(nominal, firmware.gains, firmware.profile.hover_thrust_default)
        self.level = LevelHold(self.loop)
        self.setpoint: AttitudeSetpoint | None = None
        # An offboard start flies the hover command it was given (PX4), or
        # GUIDED's position hold until a target comes (ArduPilot).
        self.source: str | None = ACTUATORS if firmware.offboard_needs_stream else None
        self.leveling = False
        self.hold_custom = firmware.profile.mode(HOLD)  # which position hold the HEARTBEAT shows
        self.loss_action_code = 0  # PX4 COM_OBL_RC_ACT

    # ------------------------------------------------------------ the wire's view

    @property
    def custom_mode(self) -> int:
        p = self.firmware.profile
        if self.mode == W_OFFBOARD:
            return p.mode(OFFBOARD)
        if self.mode == W_HOLD:
            return self.hold_custom
        if self.mode == W_LAND:
            return p.mode(LAND)
        return p.mode(STANDBY)

    def request_custom(self, custom_mode: int, t: float) -> str | None:
        """A ground station's or companion's mode request, in the firmware's numbers."""
        mode = self.firmware.world_mode(custom_mode)
        if mode is None:
            return self._refuse(f"mode {self.firmware.profile.mode_name(custom_mode)} is not emulated")
        if mode == W_LAND:
            return self.land()
        refused = self.set_mode(mode, t)
        if refused is None and mode == W_HOLD:
            self.hold_custom = custom_mode
        return refused

    # ------------------------------------------------------------ each step

    def control(self, t: float, dt: float) -> np.ndarray:
        fw = self.firmware
        stale = t - self.command_t > self.failsafe_timeout_s + 1e-9
        if self.armed and self.mode == W_OFFBOARD and stale and fw.loss_action == "mode" and self.source is not None:
            self.failsafe = True
            lost_to = PX4_LOSS_ACTIONS[self.loss_action_code]
            self._enter(W_LAND if lost_to == PX4_LAND else W_HOLD)
            if lost_to != PX4_LAND:
                self.hold_custom = lost_to
            self.counters["failsafe_entries"] += 1
            self.failsafes.append((t, self.command_t))
            self._text(
                "warning",
                f"failsafe: offboard lost for {self.failsafe_timeout_s:g} s, {fw.profile.mode_name(lost_to)}",
            )
        if not self.armed:
            u = np.zeros(NU)
        elif self.mode == W_OFFBOARD:
            if self.source == ACTUATORS:
                u = self.command
            elif self.source == ATTITUDE:
                if stale:
                    if not self.leveling:
                        self.leveling = True
                        self.level.start(float(self._x[8]))
                        self.counters["guided_timeouts"] += 1
                        self.failsafes.append((t, self.command_t))  # GUIDED's own offboard loss
                        self._text("warning", f"no target for {self.failsafe_timeout_s:g} s: level, hold altitude")
                    u = self.level.command(self._x, dt)
                else:
                    u = self.loop.command(self._x, self.setpoint, dt)
            else:
                u = self.hoverhold.command(self._x, self.hold, dt)
        else:
            if self.mode == W_LAND:
                self.hold[2] = min(self.hold[2] + 0.5 * dt, self.ground_down_m + 0.5)
            u = self.hoverhold.command(self._x, self.hold, dt)
        self.applied = np.asarray(u, dtype=float)
        return self.applied

    # ------------------------------------------------------------ requests

    def receive(self, u: np.ndarray, t: float) -> None:
        if self.source != ACTUATORS:
            self.source = ACTUATORS
        super().receive(u, t)

    def receive_attitude(self, sp: AttitudeSetpoint, t: float) -> None:
        """A SET_ATTITUDE_TARGET arriving at time t."""
        if self.source != ATTITUDE or self.leveling:
            self.loop.reset()
        self.source = ATTITUDE
        self.setpoint = sp
        self.leveling = False
        self.command_t = t
        if self.failsafe and self.armed:
            self.failsafe = False
            self.mode = W_OFFBOARD
            self._text("notice", "set-points back: offboard")

    def set_mode(self, mode: int, t: float) -> str | None:
        if mode == W_OFFBOARD and not self.firmware.offboard_needs_stream:
            # GUIDED: entered at once; it holds position until a target comes.
            if not self.armed:
                return self._refuse("guided refused: not armed")
            if self.mode != W_OFFBOARD:
                x = self._x
                self.hold = np.array([x[0], x[1], x[2], x[8]], dtype=float)
                self.hoverhold.reset()
                self.source = None
                self.setpoint = None
                self.leveling = False
            self.failsafe = False
            self.mode = W_OFFBOARD
            return None
        return super().set_mode(mode, t)


def autopilot_factory(name: str) -> Callable[..., FirmwareAutopilot]:
    """The world's autopilot constructor for the profile ``name``."""
    fw = firmware_named(name)

    def make(nominal, x, start, ground_down_m, failsafe_timeout_s) -> FirmwareAutopilot:
        return FirmwareAutopilot(nominal, x, start, ground_down_m, failsafe_timeout_s, fw)

    return make


# ---------------------------------------------------------------- parameters


@dataclass(frozen=True)
class Param:
    """One parameter: its value now, and how a PARAM_SET within [lo, hi] changes it (None: read-only)."""

    name: str
    get: Callable[[], float]
    set: Callable[[float], None] | None = None
    lo: float = -math.inf
    hi: float = math.inf
    choices: tuple[float, ...] = ()

    def accepts(self, value: float) -> bool:
        if self.set is None or not math.isfinite(value):
            return False
        if self.choices:
            return value in self.choices
        return self.lo <= value <= self.hi


def firmware_params(fw: Firmware, ap: FirmwareAutopilot, sysid: int, truth: HeliParams) -> list[Param]:
    """The parameters a vehicle of profile ``fw`` answers, by the firmware's
    names, then the simulator's own (``SIM_*``, ``FS_TIMEOUT_S``)."""

    def set_timeout(v: float) -> None:
        ap.failsafe_timeout_s = float(v)

    def set_hover(v: float) -> None:
        ap.loop.hover_thrust = float(v)

    def set_loss(v: float) -> None:
        ap.loss_action_code = int(v)

    gains = fw.gains.att_p
    out: list[Param] = []
    if fw.profile is PX4:
        out += [
            Param("COM_OF_LOSS_T", lambda: ap.failsafe_timeout_s, set_timeout, 0.0, 60.0),
            Param("COM_OBL_RC_ACT", lambda: float(ap.loss_action_code), set_loss, choices=(0.0, 4.0, 5.0)),
            Param("MPC_THR_HOVER", lambda: ap.loop.hover_thrust, set_hover, 0.1, 0.8),
        ]
    else:
        out += [
            Param("GUID_TIMEOUT", lambda: ap.failsafe_timeout_s, set_timeout, 0.1, 5.0),
            Param("MOT_THST_HOVER", lambda: ap.loop.hover_thrust, set_hover, 0.125, 0.6875),
            Param("FRAME_CLASS", lambda: 6.0),  # Heli
            Param("ARMING_CHECK", lambda: 1.0),  # all checks on: the SITL's arming has none to skip
        ]
    out += [Param(n, lambda g=g: g) for n, g in zip(fw.attitude_param_names, gains, strict=True)]
    out += [
        Param(fw.sysid_param, lambda: float(sysid)),
        Param("SIM_MASS_KG", lambda: truth.mass_kg),
        Param("SIM_IXX", lambda: float(truth.inertia[0, 0])),
        Param("SIM_IYY", lambda: float(truth.inertia[1, 1])),
        Param("SIM_IZZ", lambda: float(truth.inertia[2, 2])),
        # The offboard-loss timeout under the simulator's own name (the
        # same value as the firmware's parameter above).
        Param("FS_TIMEOUT_S", lambda: ap.failsafe_timeout_s, set_timeout, 0.05, 10.0),
    ]
    return out


__all__ = [
    "ACTUATORS",
    "ATTITUDE",
    "DEFAULT_FIRMWARE",
    "FIRMWARES",
    "Firmware",
    "FirmwareAutopilot",
    "Param",
    "autopilot_factory",
    "firmware_named",
    "firmware_params",
]
