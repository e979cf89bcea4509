"""One simulated helicopter as a MAVLink vehicle: what it sends and accepts.

The vehicle is the MAVLink face of one helicopter of the ``World`` (its
truth, modes and failsafe live there): system id N, component 1
(``MAV_COMP_ID_AUTOPILOT1``), its own UDP socket. Wire types are translated
to the world's domain values here and nowhere else (docs/sitl.md lists
every message, rate and unit; docs/actuators.md the actuator mapping).
The vehicle speaks as its autopilot profile's firmware (``autopilot.py``,
docs/autopilots.md): HEARTBEAT's autopilot and custom_mode are PX4's or
ArduPilot's, and so are the modes MAV_CMD_DO_SET_MODE and SET_MODE take,
the set-points its offboard mode accepts and the parameters' names.

In a real fleet the telemetry is the world's sensor readings
(``sensors.Reading``): stamped on the autopilot's own board clock, positions
from its own EKF origin (GPS_GLOBAL_ORIGIN, HOME_POSITION; sent at once on
boot and on every change, before the state they change), SYSTEM_TIME with
its GPS Unix time; a rebooting autopilot is silent.
"""

from __future__ import annotations

import math
import socket
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from companion.core.geodesy import GeoPoint, LocalFrame
from companion.mav.actuators import controls_to_input, input_to_controls
from companion.mav.codec import REJECTIONS, Codec, mav
from companion.mav.link import Address
from companion.mav.protocol import COMPANION_COMPID, HOLD_LEADER_LOST, euler_to_quaternion, state_to_odometry
from companion.mav.signing import Signing
from sim_backend.attitude_loop import AttitudeSetpoint
from sim_backend.autopilot import FirmwareAutopilot, Param, firmware_params
from sim_backend.world import HOVER_HOLD, LAND, MODE_NAMES, OFFBOARD, STANDBY, World

__all__ = ["HOVER_HOLD", "LAND", "MODE_NAMES", "OFFBOARD", "STANDBY", "SimVehicle", "VehicleOptions"]
SEVERITY = {"info": mav.MAV_SEVERITY_INFO, "notice": mav.MAV_SEVERITY_NOTICE, "warning": mav.MAV_SEVERITY_WARNING}
FORCE_DISARM = 21196  # MAVLink's magic number for a forced disarm
PEER_TIMEOUT_S = 10.0  # a peer not heard for this long gets no more telemetry
MAX_PEERS = 8

# Default stream rates [Hz]: to peers (the companion and anyone else that
# talks to the vehicle's port) and to the --out endpoints (ground stations).
PEER_RATES = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "ATTITUDE": 100.0,
    "LOCAL_POSITION_NED": 100.0,
    "ATTITUDE_QUATERNION": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
    "ACTUATOR_CONTROL_TARGET": 10.0,
}
OUT_RATES = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "ATTITUDE": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "ATTITUDE_QUATERNION": 4.0,
    "GLOBAL_POSITION_INT": 10.0,
    "ACTUATOR_CONTROL_TARGET": 4.0,
}
MSG_IDS = {
    "HEARTBEAT": mav.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mav.MAVLINK_MSG_ID_SYS_STATUS,
    "SYSTEM_TIME": mav.MAVLINK_MSG_ID_SYSTEM_TIME,
    "ATTITUDE": mav.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE_QUATERNION": mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "GLOBAL_POSITION_INT": mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "ACTUATOR_CONTROL_TARGET": mav.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
    "ODOMETRY": mav.MAVLINK_MSG_ID_ODOMETRY,
    "GPS_GLOBAL_ORIGIN": mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    "HOME_POSITION": mav.MAVLINK_MSG_ID_HOME_POSITION,
    "AUTOPILOT_VERSION": mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}
# A real fleet's vehicles also say where their EKF origin and home are (1 Hz,
# and at once after a change): ArduPilot and PX4 both send GPS_GLOBAL_ORIGIN
# and HOME_POSITION when they are set.
FLEET_RATES = {"GPS_GLOBAL_ORIGIN": 1.0, "HOME_POSITION": 1.0}
EARTH_RADIUS_M = 6_378_137.0
# SET_ATTITUDE_TARGET.type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK_*).
IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE, IGNORE_THROTTLE, IGNORE_ATTITUDE = 1, 2, 4, 64, 128
# MAVLink FTP (FILE_TRANSFER_PROTOCOL): the NAK opcode and its error FileNotFound.
FTP_NAK, FTP_FILE_NOT_FOUND = 129, 10
MISSION_TYPES = (
    mav.MAV_MISSION_TYPE_MISSION,
    mav.MAV_MISSION_TYPE_FENCE,
    mav.MAV_MISSION_TYPE_RALLY,
)
_REPORTED: set[str] = set()
# What a vehicle says when lockstep waits long for its companion's command
# (the ground station's watchdog reads it).
LOCKSTEP_WAIT_TEXT = "lockstep waits for its command of"
LOCKSTEP_LOAD_TEXT = "lockstep waits for its companion back at"


@dataclass
class Streams:
    """Per-message intervals [s] (0: off) and when each is next due."""

    rates_hz: dict[str, float]
    interval: dict[str, float] = field(default_factory=dict)
    due: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, hz in self.rates_hz.items():
            self.interval[name] = 1.0 / hz if hz > 0 else 0.0
            self.due[name] = 0.0
        self._reschedule()

    def set_interval(self, name: str, seconds: float) -> None:
        self.interval[name] = seconds
        self.due[name] = 0.0
        self._reschedule()

    def _reschedule(self) -> None:
        """After a change of intervals: everything may be due, and the
        streams that are on, in the order they were first set."""
        self._earliest = 0.0
        self._on = [(n, iv) for n, iv in self.interval.items() if iv > 0]

    def reset_default(self, name: str) -> None:
        hz = self.rates_hz.get(name, 0.0)
        self.set_interval(name, 1.0 / hz if hz > 0 else 0.0)

    def take_due(self, t: float) -> list[str]:
        """The streams due at time t, each then due again one interval on.
        Every vehicle calls it twice a step: plain comparisons, no builtins."""
        eps = 1e-9
        if t + eps < self._earliest:
            return []
        out = []
        earliest = math.inf
        due = self.due
        for name, iv in self._on:
            d = due[name]
            if t + eps >= d:
                out.append(name)
                # Stay on the grid of the interval (no drift from late steps).
                if d > 0:
                    d += iv
                    late = t + iv - eps
                    if late > d:
                        d = late
                else:
                    d = t + iv
                due[name] = d
            if d < earliest:
                earliest = d
        self._earliest = earliest
        return out


# Actuator commands beyond these are refused, not saturated: a normalized
# control of more than ten times full scale, or stamped for a time far ahead
# of the vehicle's clock, is a corrupt or hostile frame, not a controller's.
ABSURD_CONTROL = 10.0
MAX_STAMP_AHEAD_S = 1.0


@dataclass
class VehicleOptions:
    home: tuple[float, float, float] = (53.5232, -113.5263, 668.0)
    wall_epoch_us: int = 0  # SYSTEM_TIME's Unix time at simulated t = 0
    signing: Signing | None = None  # MAVLink 2 signing (docs/security.md)


class SimVehicle:
    """Helicopter ``index`` of a world as a MAVLink endpoint (its own socket)."""

    def __init__(
        self,
        sysid: int,
        world: World,
        index: int,
        sock: socket.socket,
        outs: list[Address],
        options: VehicleOptions,
    ) -> None:
        self.sysid = sysid
        self.world = world
        self.index = index
        self.nominal = world.airframes[index].nominal
        self.options = options
        self.codec = Codec(sysid, mav.MAV_COMP_ID_AUTOPILOT1, options.signing)
        self.sock = sock
        self.outs = list(outs)
        self._out_addrs = {a.sockaddr for a in outs}
        self.peers: dict[tuple[str, int], float] = {}
        fleet = FLEET_RATES if world.fleet is not None else {}
        self.peer_streams = Streams({**PEER_RATES, **fleet})
        self.out_streams = Streams({**OUT_RATES, **fleet})
        # What the adapter last announced of the vehicle's sensors (a reboot,
        # a new origin), and the stamp of the state it sent last [µs].
        self._versions: tuple[int, int] | None = None  # None: nothing announced yet (the boot)
        self._announced: set = set()  # the peers that have the announcement of these versions
        self.state_stamp_us = -1
        self._origin_frame: tuple[int, LocalFrame] | None = None
        self.counters: Counter[str] = Counter()
        self.command_stamp_us = -1
        self.companion_heard = -math.inf  # wall time of the last frame from this vehicle's companion
        self._x_list: list[float] | None = None  # the state of the last telemetry, as sent
        self.companion_booting = False  # its last HEARTBEAT said MAV_STATE_BOOT: still loading its kernels
        # Its last HEARTBEAT said it has no role (BOOT or STANDBY: a companion
        # just restarted) and no command came since: it commands nothing, and
        # lockstep does not wait for it.
        self.companion_idle = False
        # Lockstep stepped without this vehicle's command (its companion fell
        # silent): later steps do not wait for it until a command comes again.
        self.lockstep_dropped = False
        self.lockstep_drops: list[dict] = []  # each drop: from when, back when (simulated s)
        # After a drop: wall time its companion was last heard loading (BOOT),
        # or first heard at all (a restarted companion).
        self.returned_wall: float | None = None
        # Its last HEARTBEAT's custom_mode (the companion's state) said it
        # holds for a leader lost: it takes no control now.
        self.companion_holding = False

    # ------------------------------------------------------------ the world's view

    @property
    def autopilot(self) -> FirmwareAutopilot:
        return self.world.autopilots[self.index]

    @property
    def firmware(self):
        """The autopilot profile this vehicle speaks as (``autopilot.Firmware``)."""
        return self.autopilot.firmware

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT's custom_mode: the world's mode in the firmware's numbers."""
        return self.autopilot.custom_mode

    @property
    def x(self) -> np.ndarray:
        """The truth state (a read-only view)."""
        return self.world.states[self.index]

    @property
    def t(self) -> float:
        return self.world.t

    @property
    def truth(self):
        return self.world.truth[self.index]

    @property
    def mode(self) -> int:
        return self.autopilot.mode

    @property
    def armed(self) -> bool:
        return self.autopilot.armed

    @property
    def failsafe(self) -> bool:
        return self.autopilot.failsafe

    @property
    def command(self) -> np.ndarray:
        return self.autopilot.command

    @property
    def applied(self) -> np.ndarray:
        return self.autopilot.applied

    @property
    def reading(self):
        """The autopilot's report now (``sensors.Reading``), or None in an ideal fleet."""
        sensors = self.world.sensors
        return sensors.readings[self.index] if sensors is not None else None

    def boot_us(self, t: float) -> int:
        """The autopilot's board clock at simulated time t [µs] (the world's clock in an ideal fleet)."""
        sensors = self.world.sensors
        return sensors.boot_us(self.index, t) if sensors is not None else round(t * 1e6)

    def awaiting(self, t_us: int) -> bool:
        """Lockstep: does this vehicle still wait for its command of step t?
        In a real fleet: for the command answering the state it sent last
        (stamped on its own board clock), unless it is rebooting."""
        ap = self.autopilot
        if not (ap.armed and ap.mode == OFFBOARD):
            return False
        r = self.reading
        if r is None:
            return self.command_stamp_us < t_us
        return r.online and self.command_stamp_us < self.state_stamp_us

    # ------------------------------------------------------------ input

    def handle(self, data: bytes, addr: tuple[str, int], t: float) -> None:
        """One datagram from ``addr``; anything invalid is counted, never raised."""
        fast = self.codec.actuator_command(data)
        if fast is not None:  # a rotor command, every step: the loop's steps, without a message
            src, comp, values = fast
            self._heard(src, comp, addr, t)
            self._guarded("SET_ACTUATOR_CONTROL_TARGET", self._actuator_values, *values, t)
            return
        for msg in self.codec.decode(data):
            ours = self._heard(msg.get_srcSystem(), msg.get_srcComponent(), addr, t)
            if ours and msg.get_type() == "HEARTBEAT":
                self.companion_booting = msg.system_status == mav.MAV_STATE_BOOT
                self.companion_idle = msg.system_status in (mav.MAV_STATE_BOOT, mav.MAV_STATE_STANDBY)
                if self.lockstep_dropped and (self.companion_booting or self.returned_wall is None):
                    self.returned_wall = self.companion_heard
                self.companion_holding = msg.custom_mode == HOLD_LEADER_LOST
            self._guarded(msg.get_type(), self._dispatch, msg, addr, t)

    def _heard(self, src: int, comp: int, addr: tuple[str, int], t: float) -> bool:
        """A valid frame from ``addr``: a peer to stream to, and its
        companion's liveness; True if it came from this vehicle's companion."""
        ours = src == self.sysid and comp == COMPANION_COMPID
        if ours:
            # Liveness, on the wall clock: a companion still loading its
            # kernels or waiting for its leaders sends heartbeats, and the
            # lockstep waits for it as long as it does.
            self.companion_heard = time.monotonic()
        if addr not in self._out_addrs:
            new = addr not in self.peers
            if new and len(self.peers) >= MAX_PEERS:
                oldest = min(self.peers, key=self.peers.__getitem__)
                del self.peers[oldest]
            self.peers[addr] = t
            if new and ours and t > 0.0:
                self._greet(addr)
        return ours

    def _greet(self, addr: tuple[str, int]) -> None:
        """A companion that appears mid-flight (restarted) gets at once what
        its first state needs -- the clock and origin a real fleet's states
        are read against -- and this step's state: in lockstep its
        followers may wait for that state, and the 1 Hz streams of a
        simulated clock that waits send nothing meanwhile."""
        r = self.reading
        if self._x_list is None or (r is not None and not r.online):
            return  # no state sent yet: the telemetry brings it
        frames = [self._frame(n) for n in ("SYSTEM_TIME", "GPS_GLOBAL_ORIGIN", "HOME_POSITION")] if r else []
        self._send(b"".join([*frames, self._frame("ATTITUDE"), self._frame("LOCAL_POSITION_NED")]), (addr,))
        self.counters["companions_greeted"] += 1

    def _guarded(self, kind: str, handler, *args) -> None:
        """``handler(*args)`` for a message of ``kind``; what it raises is counted, never raised."""
        try:
            handler(*args)
        except (ValueError, TypeError, OverflowError):
            self.counters["rejected_fields"] += 1  # a valid frame with unusable values
        except Exception:
            self.counters["internal_errors"] += 1
            if kind not in _REPORTED:
                _REPORTED.add(kind)
                traceback.print_exc()

    def _dispatch(self, msg, addr: tuple[str, int], t: float) -> None:
        kind = msg.get_type()
        if kind == "SET_ACTUATOR_CONTROL_TARGET":
            self._actuators(msg, t)
        elif kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg)
        elif kind == "COMMAND_LONG":
            self._command(
                msg, addr, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            )
        elif kind == "COMMAND_INT":
            # x, y are int32 (degrees * 1e7 for positions), z a float: as the
            # commands answered here take them, plain numbers.
            self._command(msg, addr, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z])
        elif kind == "SET_MODE":
            if msg.target_system == self.sysid:
                self._set_mode(msg.base_mode, msg.custom_mode)
        elif kind in ("MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_ITEM_INT", "MISSION_ITEM"):
            if self._for_me(msg):
                self._mission_upload(msg, kind, addr)
        elif kind == "FILE_TRANSFER_PROTOCOL":
            if self._for_me(msg):
                self._ftp_nak(msg, addr)
        elif kind == "PARAM_REQUEST_LIST":
            if self._for_me(msg):
                for i in range(len(self._params())):
                    self._send_param(i, addr)
        elif kind == "PARAM_REQUEST_READ":
            if self._for_me(msg):
                self._param_read(msg, addr)
        elif kind == "PARAM_SET":
            if self._for_me(msg):
                self._param_set(msg, addr)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self.send_to(mav.MAVLink_timesync_message(self.boot_us(self.t) * 1000, msg.ts1), addr)
        elif kind == "MISSION_REQUEST_LIST":
            # No mission, fence or rally points: an empty list of the type asked for.
            if self._for_me(msg):
                self.send_to(
                    mav.MAVLink_mission_count_message(
                        msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)
                    ),
                    addr,
                )
        elif kind == "HEARTBEAT":
            pass
        else:
            self.counters["ignored_messages"] += 1

    def _for_me(self, msg) -> bool:
        if msg.target_system not in (0, self.sysid):
            self.counters["wrong_target"] += 1
            return False
        return True

    def _actuators(self, msg, t: float) -> None:
        self._actuator_values(msg.time_usec, msg.group_mlx, msg.target_system, msg.target_component, msg.controls, t)

    def _actuator_values(
        self, time_usec: int, group_mlx: int, target_system: int, target_component: int, controls, t: float
    ) -> None:
        """SET_ACTUATOR_CONTROL_TARGET's values, arriving at simulated time t."""
        if target_system != self.sysid or target_component not in (0, mav.MAV_COMP_ID_AUTOPILOT1):
            self.counters["wrong_target"] += 1
            return
        if group_mlx != 0:
            self.counters["rejected_group"] += 1
            return
        c0, c1, c2, c3 = controls[0], controls[1], controls[2], controls[3]
        isfinite = math.isfinite  # every vehicle, every step: no generators
        if not (isfinite(c0) and isfinite(c1) and isfinite(c2) and isfinite(c3)):
            self.counters["rejected_nonfinite"] += 1
            return
        if abs(c0) > ABSURD_CONTROL or abs(c1) > ABSURD_CONTROL or abs(c2) > ABSURD_CONTROL or abs(c3) > ABSURD_CONTROL:
            self.counters["rejected_absurd"] += 1  # no controller means ten times full scale
            return
        if time_usec > self.boot_us(self.t) + MAX_STAMP_AHEAD_S * 1e6:
            self.counters["rejected_stamp"] += 1  # would satisfy the lockstep wait for steps to come
            return
        if time_usec < self.command_stamp_us:
            self.counters["stale_commands"] += 1  # reordered or duplicated on the way: the newer one stays
            return
        if not self.firmware.profile.accepts_actuator_controls:
            # As the firmware (no handler): ignored. The step counts as
            # answered, so that lockstep does not wait for a command that
            # can never come.
            self._answered(int(time_usec))
            self.counters["ignored_actuator_controls"] += 1
            return
        u, saturated = controls_to_input(controls, self.nominal)
        if saturated:
            self.counters["saturated"] += 1
        self._answered(int(time_usec))
        self.counters["actuator_commands"] += 1
        self.world.command(self.index, u)

    def _answered(self, stamp_us: int) -> None:
        """A set-point that answers a step (stamped ``stamp_us``): the
        companion commands, and lockstep waits for it again."""
        self.command_stamp_us = stamp_us
        self.companion_idle = False
        if self.lockstep_dropped:
            self.lockstep_dropped = False
            self.lockstep_drops[-1]["back_t_s"] = self.t
            self.counters["lockstep_rejoins"] += 1

    def drop_from_lockstep(self) -> None:
        """Lockstep stepped without this vehicle's command: its companion is
        silent (or says it commands nothing). Not waited for again until a
        command comes (``_answered``)."""
        if not self.lockstep_dropped:
            self.lockstep_dropped = True
            self.returned_wall = None
            self.lockstep_drops.append({"t_s": self.t, "back_t_s": None})
            self.counters["lockstep_drops"] += 1

    def returning(self, now: float, liveness_s: float, role_wait_s: float) -> bool:
        """Lockstep: is this vehicle's companion coming back after a drop
        -- alive and loading its kernels (BOOT), or ready without a role yet
        (STANDBY) for less than ``role_wait_s`` since it finished loading?"""
        if not self.lockstep_dropped or now - self.companion_heard >= liveness_s or self.returned_wall is None:
            return False
        return self.companion_booting or (self.companion_idle and now - self.returned_wall < role_wait_s)

    def _attitude_target(self, msg) -> None:
        """SET_ATTITUDE_TARGET: the attitude loop's set-point (``attitude_loop.py``)."""
        if msg.target_system != self.sysid or msg.target_component not in (0, mav.MAV_COMP_ID_AUTOPILOT1):
            self.counters["wrong_target"] += 1
            return
        # The stamp is the lockstep's answer to a step: a companion stamps
        # the state's time. Other senders (MAVSDK's Offboard, a script)
        # stamp their own clock, which the firmwares ignore: a stamp ahead
        # of the vehicle's clock flies, but answers no step.
        stamp_us = int(msg.time_boot_ms) * 1000
        stamped = stamp_us <= self.boot_us(self.t) + MAX_STAMP_AHEAD_S * 1e6
        if stamped and stamp_us < self.command_stamp_us:
            self.counters["stale_commands"] += 1
            return
        if not stamped:
            self.counters["unstamped_setpoints"] += 1
        mask = int(msg.type_mask)
        q = None
        if not mask & IGNORE_ATTITUDE:
            q = tuple(float(v) for v in msg.q)
            norm = math.sqrt(sum(v * v for v in q))
            if not (math.isfinite(norm) and 0.5 < norm < 1.5):
                self.counters["rejected_attitude"] += 1  # not a rotation
                return
            q = tuple(v / norm for v in q)
        rates = tuple(
            None if mask & bit else float(r)
            for bit, r in (
                (IGNORE_ROLL_RATE, msg.body_roll_rate),
                (IGNORE_PITCH_RATE, msg.body_pitch_rate),
                (IGNORE_YAW_RATE, msg.body_yaw_rate),
            )
        )
        thrust = None if mask & IGNORE_THROTTLE else float(msg.thrust)
        if any(r is not None and not (math.isfinite(r) and abs(r) < 100.0) for r in rates) or (
            thrust is not None and not math.isfinite(thrust)
        ):
            self.counters["rejected_nonfinite"] += 1
            return
        if thrust is not None and not 0.0 <= thrust <= 1.0:
            self.counters["saturated"] += 1
        if stamped:
            self._answered(stamp_us)
        if not self.firmware.offboard_needs_stream and self.mode != OFFBOARD:
            self.counters["ignored_setpoints"] += 1  # ArduPilot takes attitude targets in GUIDED only
            return
        self.counters["attitude_targets"] += 1
        self.autopilot.receive_attitude(AttitudeSetpoint(q, rates, thrust), self.world.t)

    def _set_mode(self, base_mode: float, custom: int | None) -> int:
        """A mode request in the firmware's numbers; MAV_RESULT_*."""
        if not int(base_mode) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or custom is None:
            return mav.MAV_RESULT_DENIED
        if self.autopilot.request_custom(custom, self.world.t) is not None:
            return mav.MAV_RESULT_DENIED
        return mav.MAV_RESULT_ACCEPTED

    def _mission_upload(self, msg, kind: str, addr: tuple[str, int]) -> None:
        """No mission is flown: an upload is refused at once (a client then
        stops instead of timing out); clearing what is not there succeeds."""
        kind_of = getattr(msg, "mission_type", 0)
        if kind == "MISSION_CLEAR_ALL" or (kind == "MISSION_COUNT" and msg.count == 0):
            result = mav.MAV_MISSION_ACCEPTED
        else:
            result = mav.MAV_MISSION_UNSUPPORTED
            self.counters["missions_refused"] += 1
        self.send_to(
            mav.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result, kind_of), addr
        )

    def _ftp_nak(self, msg, addr: tuple[str, int]) -> None:
        """MAVLink FTP is not served: every request is answered with a NAK
        (FileNotFound), so a ground station falls back to the parameter
        protocol at once instead of waiting for its FTP time-out."""
        req = bytes(msg.payload[:12]) if msg.payload else b""
        if len(req) < 12:
            return
        seq = int.from_bytes(req[0:2], "little")
        payload = bytearray(251)
        payload[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        payload[2] = req[2]  # session
        payload[3] = FTP_NAK
        payload[4] = 1  # size: one error byte
        payload[5] = req[3]  # the request's opcode
        payload[12] = FTP_FILE_NOT_FOUND
        self.counters["ftp_refused"] += 1
        self.send_to(
            mav.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)),
            addr,
        )

    def _command(self, msg, addr: tuple[str, int], p: list[float]) -> None:
        # The autopilot's commands only: a router forwards a command for the
        # companion (component 191) to every component of the system.
        if msg.target_system != self.sysid or msg.target_component not in (0, mav.MAV_COMP_ID_AUTOPILOT1):
            self.counters["wrong_target"] += 1
            return
        cmd = msg.command
        result = mav.MAV_RESULT_ACCEPTED
        world, i = self.world, self.index
        refused: str | None = None
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                refused = world.arm(i)
            elif p[0] == 0.0:
                refused = world.disarm(i, force=math.isfinite(p[1]) and int(p[1]) == FORCE_DISARM)
            else:
                result = mav.MAV_RESULT_DENIED
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            base = int(p[0]) if math.isfinite(p[0]) else 0
            result = self._set_mode(base, self.firmware.profile.custom_mode_of(p[1], p[2]))
        elif cmd == mav.MAV_CMD_NAV_LAND:
            refused = world.land(i)
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            refused = world.takeoff(i, p[6] if math.isfinite(p[6]) and p[6] > 0 else 5.0)
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), p[1], addr)
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            name = MSG_NAMES.get(int(p[0]))
            if name is None:
                result = mav.MAV_RESULT_UNSUPPORTED
            else:
                self.send_to(self._build(name), addr)
        elif cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.send_to(self._build("AUTOPILOT_VERSION"), addr)
        else:
            result = mav.MAV_RESULT_UNSUPPORTED
        if refused is not None:
            result = mav.MAV_RESULT_DENIED
        self.send_to(
            mav.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), addr
        )

    def _set_interval(self, msg_id: int, interval_us: float, addr: tuple[str, int]) -> int:
        name = MSG_NAMES.get(msg_id)
        if name is None or name == "AUTOPILOT_VERSION" or not math.isfinite(interval_us):
            return mav.MAV_RESULT_UNSUPPORTED
        streams = self.out_streams if addr in self._out_addrs else self.peer_streams
        if interval_us == 0:
            streams.reset_default(name)
        elif interval_us < 0:
            streams.set_interval(name, 0.0)
        else:
            streams.set_interval(name, max(interval_us * 1e-6, 0.001))
        return mav.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------ parameters

    def _params(self) -> list[Param]:
        """The profile's parameters by the firmware's names, then the simulator's (``autopilot.firmware_params``)."""
        return firmware_params(self.firmware, self.autopilot, self.sysid, self.truth)

    def _send_param(self, index: int, addr: tuple[str, int]) -> None:
        params = self._params()
        p = params[index]
        self.send_to(
            mav.MAVLink_param_value_message(
                p.name.encode(), float(p.get()), mav.MAV_PARAM_TYPE_REAL32, len(params), index
            ),
            addr,
        )

    def _param_read(self, msg, addr: tuple[str, int]) -> None:
        params = self._params()
        name = _param_name(msg.param_id)
        for i, p in enumerate(params):
            if (msg.param_index >= 0 and i == msg.param_index) or (msg.param_index < 0 and p.name == name):
                self._send_param(i, addr)
                return
        self.counters["unknown_param"] += 1

    def _param_set(self, msg, addr: tuple[str, int]) -> None:
        name = _param_name(msg.param_id)
        for i, p in enumerate(self._params()):
            if p.name == name:
                if p.accepts(msg.param_value):
                    p.set(float(msg.param_value))
                else:
                    self.counters["rejected_param_set"] += 1
                self._send_param(i, addr)  # the value now, set or not (the protocol's answer)
                return
        self.counters["unknown_param"] += 1

    # ------------------------------------------------------------ output

    def send_to(self, msg, addr: tuple[str, int]) -> None:
        self._send(self.codec.encode(msg), (addr,))

    def _send(self, data: bytes, dests) -> None:
        """One datagram to each of ``dests``; a failed send is counted, never raised."""
        for d in dests:
            try:
                self.sock.sendto(data, d)
            except OSError:
                self.counters["tx_errors"] += 1

    def restart_streams(self) -> None:
        """Every stream due now (the stream clock jumped, e.g. a start gate opened)."""
        for streams in (self.peer_streams, self.out_streams):
            for name in streams.due:
                streams.set_interval(name, streams.interval[name])

    def telemetry(self, t: float, stream_clock: float | None = None) -> None:
        """Send the state at simulated time t: every stream due at
        ``stream_clock`` (default t; wall time while the start gate holds t),
        and the queued STATUSTEXTs."""
        clock = t if stream_clock is None else stream_clock
        r = self.reading
        if r is not None:
            if not r.online:
                return  # rebooting: silent
            self.state_stamp_us = (r.boot_us // 1000) * 1000
            versions = (r.origin_version, r.boot_version)
            if versions != self._versions:
                if self._versions is not None and versions[1] != self._versions[1]:
                    self.command_stamp_us = -1  # a new boot clock: stamps start again
                self._versions = versions
                self._announced.clear()  # at once to everyone, before the state they change the meaning of
            self._x_list = r.x.tolist()
        else:
            self._x_list = self.x.tolist()
        for addr in [a for a, heard in self.peers.items() if t - heard > PEER_TIMEOUT_S]:
            del self.peers[addr]
            self._announced.discard(addr)
        built: dict[str, bytes] = {}
        peers = list(self.peers)
        announced = self._announced
        for streams, dests in ((self.peer_streams, peers), (self.out_streams, [a.sockaddr for a in self.outs])):
            due = streams.take_due(clock)
            if not dests:
                continue
            # In a real fleet, the clock and the frame (SYSTEM_TIME,
            # GPS_GLOBAL_ORIGIN, HOME_POSITION) go before the first state a
            # peer gets, and again after a change; while a lockstep start
            # gate holds t = 0 (``stream_clock`` given), with every state:
            # a companion has them with whichever of its vehicle's datagrams
            # comes first, so its first state never depends on which of the
            # 1 Hz streams had come yet.
            fresh = []
            if r is not None:
                gate = stream_clock is not None and ("ATTITUDE" in due or "LOCAL_POSITION_NED" in due)
                fresh = dests if gate else [d for d in dests if d not in announced]
            if not due and not fresh:
                continue
            frames = []
            for name in due:
                data = built.get(name)
                if data is None:
                    data = built[name] = self._frame(name)
                frames.append(data)
            # One datagram per destination and step: MAVLink frames may share
            # a UDP datagram, and it halves the syscalls at 100 Hz.
            body = b"".join(frames)
            if fresh:
                announce = built.get("announce")
                if announce is None:
                    announce = built["announce"] = b"".join(
                        self._frame(n) for n in ("SYSTEM_TIME", "GPS_GLOBAL_ORIGIN", "HOME_POSITION")
                    )
                self._send(announce + body, fresh)
                announced.update(fresh)
                if len(fresh) == len(dests):
                    continue
                dests = [d for d in dests if d not in fresh]
            if body:
                self._send(body, dests)
        texts = self.autopilot.texts
        while texts:
            severity, text = texts.popleft()
            # MAVLink's STATUSTEXT carries 50 characters.
            data = self.codec.encode(mav.MAVLink_statustext_message(SEVERITY[severity], text[:50].encode()))
            self._send(data, peers + [a.sockaddr for a in self.outs])

    def power_off(self) -> None:
        """The simulation is over: a last HEARTBEAT with MAV_STATE_POWEROFF
        ("will shut down now") to every peer and --out endpoint, so that a
        companion ends its run at once instead of after a second of silence
        (and a ground station shows the vehicle going, not lost)."""
        if self.reading is not None and not self.reading.online:
            return  # rebooting: silent
        hb = self._build("HEARTBEAT")
        hb.system_status = mav.MAV_STATE_POWEROFF
        self._send(self.codec.encode(hb), list(self.peers) + [a.sockaddr for a in self.outs])

    def repeat_state(self) -> None:
        """Lockstep: send this step's state (ATTITUDE + LOCAL_POSITION_NED)
        to every peer again. A datagram lost on the way (the state, or the
        command it asked for) would otherwise stall the step for as long as
        the companion lives; a companion answers a state it has already
        solved with the same command again (docs/sitl.md)."""
        self._send(self._frame("ATTITUDE") + self._frame("LOCAL_POSITION_NED"), list(self.peers))
        self.counters["lockstep_repeats"] += 1

    def report_wait(self, t: float, loading: bool = False) -> None:
        """Lockstep: tell the ground stations (--out) that this step waits
        for this vehicle's command, or for its companion that comes back
        (``loading``) (STATUSTEXT, NOTICE)."""
        text = f"{LOCKSTEP_LOAD_TEXT if loading else LOCKSTEP_WAIT_TEXT} t={t:.2f} s"
        self._send(
            self.codec.encode(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_NOTICE, text.encode())),
            [a.sockaddr for a in self.outs],
        )

    def _frame(self, name: str) -> bytes:
        """The encoded stream message; the two sent at the control rate take
        the fast path (byte-identical to pymavlink's, tested)."""
        if name == "ATTITUDE" or name == "LOCAL_POSITION_NED":
            r = self.reading
            ms = round(self.t * 1000.0) if r is None else r.boot_us // 1000
            x = self._x_list
            if name == "ATTITUDE":
                return self.codec.encode_values(mav.MAVLink_attitude_message, ms, *x[6:12])
            return self.codec.encode_values(mav.MAVLink_local_position_ned_message, ms, *x[0:6])
        return self.codec.encode(self._build(name))

    def _build(self, name: str):
        r = self.reading
        if r is None:
            x = self.x
            ms = round(self.t * 1000.0)
            us = round(self.t * 1e6)
        else:
            x = r.x
            us = (r.boot_us // 1000) * 1000
            ms = us // 1000
        if name == "HEARTBEAT":
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.armed:
                base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
            status = (
                mav.MAV_STATE_CRITICAL
                if self.failsafe
                else mav.MAV_STATE_ACTIVE
                if self.armed
                else mav.MAV_STATE_STANDBY
            )
            return mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_HELICOPTER, self.firmware.profile.autopilot, base, self.custom_mode, status, 3
            )
        if name == "ATTITUDE":
            return mav.MAVLink_attitude_message(ms, *x[6:12].tolist())
        if name == "LOCAL_POSITION_NED":
            return mav.MAVLink_local_position_ned_message(ms, *x[0:6].tolist())
        if name == "ATTITUDE_QUATERNION":
            q = euler_to_quaternion(x[6], x[7], x[8])
            return mav.MAVLink_attitude_quaternion_message(ms, *q, x[9], x[10], x[11], [0.0] * 4)
        if name == "ODOMETRY":
            return state_to_odometry(x, us)
        if name == "GLOBAL_POSITION_INT" and r is not None:
            p = self._origin(r).to_geodetic(x[0:3])
            home_alt = r.origin.alt_m
            hdg = round(math.degrees(x[8]) % 360.0 * 100) % 36000
            return mav.MAVLink_global_position_int_message(
                ms,
                round(p.lat_deg * 1e7),
                round(p.lon_deg * 1e7),
                round(p.alt_m * 1000),
                round((p.alt_m - home_alt) * 1000),
                _i16(x[3] * 100),
                _i16(x[4] * 100),
                _i16(x[5] * 100),
                hdg,
            )
        if name in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
            o = r.origin if r is not None else GeoPoint(*self.options.home)
            if r is None:
                unix = self.options.wall_epoch_us + us
            else:
                unix = self.world.sensors.system_time(self.index, self.t)[0]
            lat, lon, alt = round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1000)
            if name == "GPS_GLOBAL_ORIGIN":
                return mav.MAVLink_gps_global_origin_message(lat, lon, alt, unix)
            q = [1.0, 0.0, 0.0, 0.0]
            return mav.MAVLink_home_position_message(lat, lon, alt, 0.0, 0.0, 0.0, q, 0.0, 0.0, 0.0, unix)
        if name == "GLOBAL_POSITION_INT":
            lat0, lon0, alt0 = self.options.home
            lat = lat0 + math.degrees(x[0] / EARTH_RADIUS_M)
            lon = lon0 + math.degrees(x[1] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
            hdg = round(math.degrees(x[8]) % 360.0 * 100) % 36000
            return mav.MAVLink_global_position_int_message(
                ms,
                round(lat * 1e7),
                round(lon * 1e7),
                round((alt0 - x[2]) * 1000),
                round((self.world.ground_down_m - x[2]) * 1000),
                _i16(x[3] * 100),
                _i16(x[4] * 100),
                _i16(x[5] * 100),
                hdg,
            )
        if name == "SYS_STATUS":
            present = (
                mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | mav.MAV_SYS_STATUS_SENSOR_GPS
                | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            )
            errors = sum(self.codec.counters[k] for k in REJECTIONS)
            rx = max(self.codec.counters["rx_datagrams"], 1)
            drop = min(int(10000 * errors / rx), 10000)
            # No geofence (neither present nor enabled) is also no breach:
            # its health bit stays set, as the firmwares report it; a clear
            # bit is what ground stations read as "fence breach".
            health = present | mav.MAV_SYS_STATUS_GEOFENCE
            return mav.MAVLink_sys_status_message(
                present, present, health, 100, 16800, -1, -1, drop, min(errors, 65535), 0, 0, 0, 0
            )
        if name == "SYSTEM_TIME" and r is not None:
            unix_us, boot_ms = self.world.sensors.system_time(self.index, self.t)
            return mav.MAVLink_system_time_message(unix_us, boot_ms)
        if name == "SYSTEM_TIME":
            return mav.MAVLink_system_time_message(self.options.wall_epoch_us + us, ms)
        if name == "ACTUATOR_CONTROL_TARGET":
            return mav.MAVLink_actuator_control_target_message(us, 0, input_to_controls(self.applied, self.nominal))
        if name == "AUTOPILOT_VERSION":
            # What is served: no FTP (bit 32), no mission; the reserved
            # SET_ACTUATOR_TARGET bit is set by neither firmware.
            fw = self.firmware
            return mav.MAVLink_autopilot_version_message(
                fw.capabilities, fw.version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid
            )
        raise KeyError(name)

    def _origin(self, r) -> LocalFrame:
        if self._origin_frame is None or self._origin_frame[0] != r.origin_version:
            self._origin_frame = (r.origin_version, LocalFrame(r.origin))
        return self._origin_frame[1]


def _i16(v: float) -> int:
    return int(min(max(round(v), -32768), 32767))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")
