"""What PX4 and ArduPilot mean by their MAVLink modes and parameters.

A companion speaks to a real flight controller in that firmware's own
numbers: a "hold" must be the autopilot's position hold, never a manual or
acro mode that happens to share heliform's old number. The SITL's profiles
emulate the same numbers, so one table serves both sides.

Sources: PX4's ``px4_custom_mode.h`` (main mode in bits 16-23, sub-mode in
bits 24-31 of ``custom_mode``) and ArduCopter's mode numbers (helicopter
frames fly the Copter modes); pymavlink's ``mavutil.px4_map`` and
``mavutil.mode_mapping_acm`` hold the same values (a test checks it).
PX4 ``COM_OF_LOSS_T`` (1 s, then the ``COM_OBL_RC_ACT`` action, Position by
default) and ArduPilot ``GUID_TIMEOUT`` (3 s) are the offboard-loss
timeouts; ``MPC_THR_HOVER`` and ``MOT_THST_HOVER`` the hover-thrust
estimates by which both normalize SET_ATTITUDE_TARGET's thrust.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.mav.codec import mav

# The modes a companion asks for, by what they mean.
OFFBOARD, HOLD, LAND, STANDBY = "offboard", "hold", "land", "standby"


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode for a main mode and sub-mode."""
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class AutopilotProfile:
    """One firmware's view of a companion: its HEARTBEAT autopilot id, the
    custom modes for what the companion asks, the set-points its offboard
    mode accepts and its offboard-loss failsafe."""

    name: str
    autopilot: int  # HEARTBEAT.autopilot (MAV_AUTOPILOT_*)
    modes: dict[str, int]  # OFFBOARD/HOLD/LAND/STANDBY -> custom_mode
    names: dict[int, str]  # custom_mode -> the name ground stations show
    accepts_actuator_controls: bool  # SET_ACTUATOR_CONTROL_TARGET in offboard
    accepts_attitude_target: bool  # SET_ATTITUDE_TARGET in offboard
    offboard_loss_param: str
    offboard_loss_default_s: float
    hover_thrust_param: str
    hover_thrust_default: float  # the parameter's firmware default (normalized thrust that hovers)
    # SET_ATTITUDE_TARGET from the controller's plan: how far along the plan
    # the set-point is taken (about the lag of the firmware's attitude loop),
    # and whether the plan's body rates go with it (else marked ignored).
    attitude_lookahead_s: float = 0.15
    attitude_rates: bool = True

    def mode(self, meaning: str) -> int:
        return self.modes[meaning]

    def meaning(self, custom_mode: int) -> str | None:
        """OFFBOARD, HOLD, LAND or STANDBY for a custom mode, None for any other."""
        for k, v in self.modes.items():
            if v == custom_mode:
                return k
        return None

    def mode_name(self, custom_mode: int) -> str:
        return self.names.get(custom_mode, f"Mode({custom_mode})")

    def custom_mode_named(self, name: str) -> int:
        """The custom mode a ground station shows as ``name`` (KeyError if none)."""
        for mode, n in self.names.items():
            if n == name:
                return mode
        raise KeyError(name)

    def set_mode_params(self, custom_mode: int) -> tuple[int, int]:
        """MAV_CMD_DO_SET_MODE's param2 and param3 for a custom mode: PX4
        takes the main mode and the sub-mode apart (as QGroundControl and
        MAVSDK send them), ArduPilot the mode number in param2."""
        if self.autopilot == mav.MAV_AUTOPILOT_PX4:
            return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return custom_mode, 0

    def custom_mode_of(self, param2: float, param3: float) -> int | None:
        """The custom mode a MAV_CMD_DO_SET_MODE asks for (None: not a number).
        PX4: a main mode in param2 (0..255) and its sub-mode in param3; a
        larger param2 is taken as an already packed custom_mode."""
        if not (math.isfinite(param2) and math.isfinite(param3)) or param2 < 0 or param3 < 0:
            return None
        p2, p3 = int(param2), int(param3)
        if self.autopilot == mav.MAV_AUTOPILOT_PX4 and p2 <= 0xFF:
            return px4_mode(p2, p3 if p2 == _PX4_MAIN["AUTO"] else 0)
        return p2


_PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
_PX4_AUTO = {"TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}

PX4 = AutopilotProfile(
    name="px4",
    autopilot=mav.MAV_AUTOPILOT_PX4,
    modes={
        OFFBOARD: px4_mode(_PX4_MAIN["OFFBOARD"]),
        HOLD: px4_mode(_PX4_MAIN["AUTO"], _PX4_AUTO["LOITER"]),  # QGroundControl and MAVSDK call it HOLD
        LAND: px4_mode(_PX4_MAIN["AUTO"], _PX4_AUTO["LAND"]),
        STANDBY: px4_mode(_PX4_MAIN["AUTO"], _PX4_AUTO["LOITER"]),
    },
    names={
        **{px4_mode(v): k for k, v in _PX4_MAIN.items() if k != "AUTO"},
        **{px4_mode(_PX4_MAIN["AUTO"], v): k for k, v in _PX4_AUTO.items()},
    },
    # SET_ACTUATOR_CONTROL_TARGET: accepted in OFFBOARD up to v1.13, removed in v1.14.
    accepts_actuator_controls=True,
    accepts_attitude_target=True,
    offboard_loss_param="COM_OF_LOSS_T",
    offboard_loss_default_s=1.0,
    hover_thrust_param="MPC_THR_HOVER",
    hover_thrust_default=0.5,
    # With an attitude PX4 flies it alone (the rates only when it is
    # ignored): 1/MC_ROLL_P (0.15 s) ahead.
    attitude_lookahead_s=0.15,
    attitude_rates=True,
)

_ACM = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
_ACM |= {"POSHOLD": 16, "BRAKE": 17, "GUIDED_NOGPS": 20}

ARDUPILOT = AutopilotProfile(
    name="ardupilot",
    autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={OFFBOARD: _ACM["GUIDED"], HOLD: _ACM["LOITER"], LAND: _ACM["LAND"], STANDBY: _ACM["LOITER"]},
    names={v: k for k, v in _ACM.items()},
    # ArduPilot has no handler for SET_ACTUATOR_CONTROL_TARGET; GUIDED takes attitude targets.
    accepts_actuator_controls=False,
    accepts_attitude_target=True,
    offboard_loss_param="GUID_TIMEOUT",
    offboard_loss_default_s=3.0,
    hover_thrust_param="MOT_THST_HOVER",
    hover_thrust_default=0.35,
    # GUIDED adds a target's body rates to its attitude loop's rate
    # set-point: the plan's rates 0.15 s ahead on top of the P on the gap
    # to the plan's attitude there drove every rotation twice (a follower
    # metres off its slot pitched past 50 degrees in half a second and its
    # solve diverged). Attitude alone, 1/ATC_ANG_P (0.22 s) and the rate
    # loop's lag ahead.
    attitude_lookahead_s=0.25,
    attitude_rates=False,
)

PROFILES = {p.name: p for p in (PX4, ARDUPILOT)}
# The SITL's and the companion's default: PX4's OFFBOARD is the one mode of a
# current autopilot that took the paper's rotor commands as actuator controls.
DEFAULT_PROFILE = PX4


def profile_named(name: str) -> AutopilotProfile:
    """The profile called ``name`` (px4, ardupilot); ValueError naming the choices."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"autopilot {name!r}: must be one of {', '.join(PROFILES)}") from None


def profile_of(autopilot: int) -> AutopilotProfile | None:
    """The profile for a HEARTBEAT's autopilot id (None: not an autopilot we know)."""
    for p in PROFILES.values():
        if p.autopilot == autopilot:
            return p
    return None
