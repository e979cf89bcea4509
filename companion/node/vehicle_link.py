"""One autopilot: telemetry in, a state out; set-points and mode commands in, MAVLink out.

The link is handed in (``companion.mav.link.open_link``: UDP, TCP or a
serial device). Datagrams are decoded one by one; TCP and serial bytes go
through a stream decoder that reassembles frames.

The state is built from the autopilot's ordinary telemetry at its own rates
and stamps: the latest attitude (ATTITUDE, ATTITUDE_QUATERNION or
ODOMETRY) and the latest position and velocity (LOCAL_POSITION_NED,
ODOMETRY, or GLOBAL_POSITION_INT). A new attitude stamp is a new control
instant; the position is brought to it along its velocity. Where the
autopilot stamps both with the same ``time_boot_ms`` (heliform's SITL does)
the pair is waited for, so nothing is extrapolated. On connect the streams
the state needs are asked for with SET_MESSAGE_INTERVAL.

In a real fleet (``CompanionFrame``: clock ``gps``, frame ``group``) the
state is then brought to the group's frame and time: the position from the
vehicle's EKF origin (GPS_GLOBAL_ORIGIN) or from its global position to the
group frame at the scenario's home (``companion.core.geodesy``), the stamp
from the board's clock to GPS time (``groupclock.GpsClock``, from
SYSTEM_TIME), and through the state filter (``estimator``). A reboot
(``time_boot_ms`` going back) is a new clock and a new origin, never a lost
vehicle. With clock ``boot`` and frame ``local`` (an ideal fleet) the state is
the telemetry as it comes: the vehicle's clock is the companion's time.

The autopilot is a firmware of ``companion.mav.autopilots`` (PX4,
ArduPilot), known from its HEARTBEAT or given: mode requests go out in
that firmware's numbers, and its hover-thrust parameter is read for the
attitude targets' normalized thrust.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from companion.config.fleet import IDEAL, CompanionFrame
from companion.core.geodesy import GeoPoint, LocalFrame
from companion.core.params import HeliParams
from companion.mav.actuators import attitude_target, controls_of
from companion.mav.autopilots import AutopilotProfile, profile_of
from companion.mav.codec import Codec, StreamDecoder, mav
from companion.mav.link import Link
from companion.mav.protocol import odometry_to_state
from companion.node.estimator import StateFilter
from companion.node.groupclock import REBOOT_BACK_MS, GpsClock, TimeSync

MAX_DATAGRAMS_PER_PUMP = 256
MAX_EXTRAPOLATION_S = 0.5  # a position older than this at the control instant is no position
ATTITUDE_KINDS = ("ATTITUDE", "ATTITUDE_QUATERNION", "ODOMETRY")
POSITION_KINDS = ("LOCAL_POSITION_NED", "ODOMETRY")
# SET_ATTITUDE_TARGET.type_mask: body roll, pitch and yaw rate ignored.
IGNORE_BODY_RATES = (
    mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
_NO_RATES = np.zeros(3)


# A pause of the set-points this long [ms of the vehicle's time] could end
# in an offboard-loss failsafe: shorter than either firmware's timeout
# (PX4's COM_OF_LOSS_T and ArduPilot's GUID_TIMEOUT default to 1 s and 3 s).
SET_POINT_GAP_MS = 500
# A mode change seen this long [ms] after such a pause may still be its
# failsafe's, until the heartbeats' period is known (paused_lately).
PAUSE_WINDOW_MS = 10_000


class VehicleLink:
    """The vehicle's last state ``x`` at its time ``t`` [s] (``t_us`` [µs]:
    the group clock's, or the vehicle's own in an ideal fleet), the board
    stamp of that state ``last_ms`` (commands answer it), its mode and
    arming, and the wall time its telemetry was last heard (``link_wall``)."""

    def __init__(
        self,
        link: Link,
        sysid: int,
        codec: Codec,
        profile: AutopilotProfile | None = None,
        frame: CompanionFrame = IDEAL.companion,
        home: tuple[float, float, float] | None = None,
        epoch_unix_s: float = 0.0,
        period_s: float = 0.01,
    ) -> None:
        self.link = link
        # The firmware: given (--autopilot), else from the autopilot's HEARTBEAT.
        self.forced_profile = profile
        self.profile: AutopilotProfile | None = profile
        self.hover_thrust: float | None = None  # the firmware's hover-thrust parameter, once read
        # udpout: only the vehicle's own address is the vehicle; a bound
        # udpin, TCP or serial link hears only its autopilot anyway.
        self.addr = link.address.sockaddr if link.address.mode == "out" else None
        self._stream = StreamDecoder(codec) if link.stream else None
        self.sysid = sysid
        self.codec = codec
        self.counters: Counter[str] = Counter()
        self.x: np.ndarray | None = None
        self.t = 0.0
        self.t_us = 0
        self.last_ms = -1
        self.received = -math.inf  # wall time the last new state was complete
        self.link_wall = -math.inf
        self.mode = -1
        self.armed = False
        self.repeated = False  # the current state came again (lockstep: a datagram may be lost)
        self._last_command = None  # (stamp_ms, message class, its values) of the last set-point
        self.gap_end_ms: int | None = None  # the last set-point after a pause of SET_POINT_GAP_MS or more
        self.heartbeat_ms: int | None = None  # the heartbeats' period in the vehicle's time (wall 1 Hz: sim X Hz)
        self._heartbeat_ms: int | None = None
        self.period = period_s
        self.config = frame
        self.group_frame = frame.frame == "group"
        self.gps_clock = frame.clock == "gps"
        self.group = LocalFrame(GeoPoint(*home)) if self.group_frame and home is not None else None
        if self.group_frame and self.group is None:
            raise ValueError("a group frame needs the group's home")
        self.clock = GpsClock(round(epoch_unix_s * 1e6))
        # Without GPS time: the offset from the companions that have it
        # (TIMESYNC, on our board's clock: its latest telemetry stamp).
        self.board_ms = -1  # the newest board stamp of this boot
        self._first_board_ms = -1
        self.sync = TimeSync(lambda: max(self.board_ms, 0) * 1_000_000)
        self.filter = StateFilter(frame.position_gain, frame.velocity_gain) if frame.filtered else None
        self.origin: GeoPoint | None = None  # the vehicle's EKF origin (GPS_GLOBAL_ORIGIN)
        self._to_group: tuple[np.ndarray, np.ndarray] | None = None  # EKF NED -> group NED (rotation, shift)
        self._att: tuple[int, np.ndarray] | None = None  # (boot ms, [roll, pitch, yaw, p, q, r])
        self._pos: tuple[int, np.ndarray, bool] | None = None  # (boot ms, [N, E, D, vN, vE, vD], group frame?)
        self._glob: tuple[int, np.ndarray] | None = None  # (boot ms, group NED position and velocity)
        self._paired = True  # the autopilot stamps attitude and position alike (wait for the pair)
        self._waiting_ms = -1  # an attitude stamp whose position is waited for
        self.requested = False
        self.reboots = 0
        self.powered_off = False  # its last HEARTBEAT said MAV_STATE_POWEROFF (a simulation's end)

    # ------------------------------------------------------------ in

    def drain(self, now: float) -> bool:
        """Everything waiting on the link; True if a new state came."""
        new = False
        for data, addr in self.link.receive(MAX_DATAGRAMS_PER_PUMP):
            new |= self.receive(data, addr, now)
        return new

    def receive(self, data: bytes, addr: object, now: float) -> bool:
        """One datagram (or stream chunk); True if it completed a new state."""
        if self.addr is not None and addr != self.addr:  # the vehicle socket hears its vehicle only
            self.counters["rejected_not_vehicle"] += 1
            return False
        pair = self.codec.state_pair(data, self.sysid) if self._stream is None else None
        if pair is not None:  # the usual state datagram: the loop below's steps, without messages
            (ms, *att), (pos_ms, *pv) = pair
            self.link_wall = now
            self._attitude(ms, att)
            new = self._form(now)
            self._position_ned(pos_ms, pv)
            return self._form(now) or new
        msgs = self._stream.feed(data) if self._stream is not None else self.codec.decode(data)
        new = False
        for m in msgs:
            if m.get_srcSystem() != self.sysid:
                continue
            kind = m.get_type()
            if kind in ATTITUDE_KINDS or kind in POSITION_KINDS:
                # The link is alive even when the simulated clock stands still
                # (a lockstep start gate repeats t = 0): only a new time is a new state.
                self.link_wall = now
                self._telemetry(m, kind)
                # A pair completes on its second half: the state is formed
                # there, as the messages come (one per pair, in order).
                new |= self._form(now)
            elif kind == "SYSTEM_TIME":
                if self.clock.system_time(m.time_unix_usec, m.time_boot_ms) and self.gps_clock:
                    self._rebooted()
                    self.clock.system_time(m.time_unix_usec, m.time_boot_ms)
                self._note_stamp(m.time_boot_ms)
            elif kind == "GPS_GLOBAL_ORIGIN":
                self._set_origin(GeoPoint(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3))
            elif kind == "GLOBAL_POSITION_INT":
                self._global(m)
            elif kind == "HEARTBEAT":
                if m.get_srcComponent() != mav.MAV_COMP_ID_AUTOPILOT1:
                    continue  # another component of this system (a camera, a gimbal), not the autopilot
                self.mode = m.custom_mode
                self.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                if self._heartbeat_ms is not None and self.last_ms > self._heartbeat_ms:
                    self.heartbeat_ms = self.last_ms - self._heartbeat_ms  # its period in the vehicle's time
                self._heartbeat_ms = self.last_ms
                self.powered_off = m.system_status == mav.MAV_STATE_POWEROFF
                if self.forced_profile is None:
                    self.profile = profile_of(m.autopilot)
                if not self.requested:
                    self.request_streams()
            elif kind == "PARAM_VALUE":
                name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id
                if self.profile is not None and name == self.profile.hover_thrust_param:
                    if math.isfinite(m.param_value) and 0.0 < m.param_value < 1.0:
                        self.hover_thrust = float(m.param_value)
                    else:
                        self.counters["rejected_hover_thrust"] += 1
            elif kind == "STATUSTEXT":
                self.counters["vehicle_texts"] += 1
        return new

    def _telemetry(self, m, kind: str) -> None:
        if kind == "ODOMETRY":
            x = odometry_to_state(m)
            if x is None:
                self.counters["rejected_state"] += 1
                return
            ms = int(m.time_usec) // 1000
            self._note_stamp(ms)
            self._att = (ms, x[6:12].copy())
            self._pos = (ms, x[0:6].copy(), False)
            return
        ms = m.time_boot_ms
        if kind == "LOCAL_POSITION_NED":
            self._position_ned(ms, [m.x, m.y, m.z, m.vx, m.vy, m.vz])
        elif kind == "ATTITUDE":
            self._attitude(ms, [m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed])
        else:  # ATTITUDE_QUATERNION
            w, a, b, c = m.q1, m.q2, m.q3, m.q4
            roll = math.atan2(2 * (w * a + b * c), 1 - 2 * (a * a + b * b))
            pitch = math.asin(max(-1.0, min(1.0, 2 * (w * b - c * a))))
            yaw = math.atan2(2 * (w * c + a * b), 1 - 2 * (b * b + c * c))
            self._attitude(ms, [roll, pitch, yaw, m.rollspeed, m.pitchspeed, m.yawspeed])

    def _attitude(self, ms: int, values) -> None:
        """ATTITUDE's stamp and [roll, pitch, yaw, p, q, r]."""
        self._note_stamp(ms)
        self._att = (ms, np.array(values, dtype=float))

    def _position_ned(self, ms: int, values) -> None:
        """LOCAL_POSITION_NED's stamp and [N, E, D, vN, vE, vD]."""
        self._note_stamp(ms)
        if ms == self.last_ms:
            self.repeated = True  # the simulator repeats a step it still waits for
        self._pos = (ms, np.array(values, dtype=float), False)
        if self._att is not None and self._att[0] == ms:
            self._paired = True

    def _note_stamp(self, ms: int) -> None:
        """A stamp far behind the last state's: the autopilot rebooted."""
        if self.last_ms >= 0 and ms + REBOOT_BACK_MS < self.last_ms:
            self._rebooted()
        if ms > self.board_ms:
            self.board_ms = ms
            if self._first_board_ms < 0:
                self._first_board_ms = ms

    # ------------------------------------------------------------ the group clock without GPS time

    def needs_sync(self) -> bool:
        """No GPS time from this vehicle: its SYSTEM_TIME says none, or none
        has come in 2 s of telemetry. The group clock then comes by TIMESYNC."""
        if not self.gps_clock or self.clock.offset_us is not None or self.board_ms < 0:
            return False
        return self.clock.no_gps_time or self.board_ms - self._first_board_ms > 2000

    def sync_reply(self, tc1: int, ts1: int) -> bool:
        """A companion's TIMESYNC answer (tc1: its GPS time, ns) to our request ts1."""
        if not self.sync.reply(tc1, ts1):
            return False
        self.clock.sync_offset_us = self.sync.offset_ns // 1000
        self.counters["timesync_samples"] += 1
        return True

    def gps_now_ns(self) -> int | None:
        """GPS Unix time [ns] of our newest telemetry stamp, if this vehicle
        has GPS time (what a TIMESYNC request from a companion without it
        is answered with), else None."""
        if not self.gps_clock or self.clock.offset_us is None or self.board_ms < 0:
            return None
        return (self.board_ms * 1000 + self.clock.offset_us) * 1000

    def _rebooted(self) -> None:
        self.reboots += 1
        self.counters["vehicle_reboots"] += 1
        self.last_ms = -1
        self.board_ms = self._first_board_ms = -1
        self.sync.clear()
        self._att = self._pos = self._glob = None
        self._waiting_ms = -1
        self._last_command = None
        self._heartbeat_ms = None  # its period is measured on the new clock
        if self.gps_clock:
            self.clock.rebooted()
        # A new boot, a new first fix: the old origin no longer holds, and
        # the streams asked for are the firmware's defaults again.
        if self.group_frame:
            self._to_group = None
            self.origin = None
        self.request_streams()

    def _set_origin(self, origin: GeoPoint) -> None:
        if origin == self.origin or self.group is None:
            return
        if self.origin is not None:
            self.counters["origin_changes"] += 1
        self.origin = origin
        frame = LocalFrame(origin)
        self._to_group = (self.group._rot @ frame._rot.T, self.group._rot @ (frame._r0 - self.group._r0))

    def _global(self, m) -> None:
        if self.group is None:
            return
        ms = m.time_boot_ms
        self._note_stamp(ms)
        p = self.group.to_ned(GeoPoint(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
        self._glob = (ms, np.concatenate([p, np.array([m.vx, m.vy, m.vz], dtype=float) * 0.01]))

    def _position(self, at_ms: int) -> np.ndarray | None:
        """Position and velocity at board time ``at_ms`` in the state's frame, or None."""
        if self.group_frame:
            if self._pos is not None and self._to_group is not None:
                ms, pv, _ = self._pos
                rot, shift = self._to_group
                pv = np.concatenate([rot @ pv[0:3] + shift, rot @ pv[3:6]])
            elif self._glob is not None:
                ms, pv = self._glob  # GLOBAL_POSITION_INT: cm/s, 1e-7 deg (~1 cm)
                self.counters["states_from_global"] += 1
            else:
                self.counters["no_frame"] += 1
                return None
        else:
            if self._pos is None:
                return None
            ms, pv, _ = self._pos
        if ms != at_ms:
            dt = (at_ms - ms) * 1e-3
            if abs(dt) > MAX_EXTRAPOLATION_S:
                return None
            pv = pv.copy()
            pv[0:3] += pv[3:6] * dt
        return pv

    def _form(self, now: float) -> bool:
        """A new state at the latest attitude's stamp, if it is new and a position is there."""
        if self._att is None:
            return False
        ms, att = self._att
        if ms <= self.last_ms:
            return False
        pos_ms = self._pos[0] if self._pos is not None else -1
        if pos_ms < ms and self._paired:
            if self._waiting_ms < 0 or self._waiting_ms == ms:
                self._waiting_ms = ms  # its position comes next
                return False
            self._paired = False  # a newer attitude came first: the autopilot does not pair them
        self._waiting_ms = -1
        pv = self._position(ms)
        if pv is None:
            return False
        if self.gps_clock:
            t_us = self.clock.group_us(ms * 1000)
            if t_us is None:
                self.counters["no_clock"] += 1
                return False
            t = t_us * 1e-6
        else:
            t_us, t = ms * 1000, ms / 1000.0
        x = np.concatenate([pv, att])
        # Not np.isfinite(x).all(): numpy's reductions cost tens of microseconds
        # a call when the other processes have emptied the caches.
        if not all(map(math.isfinite, x.tolist())):
            self.counters["rejected_state"] += 1
            return False
        if self.filter is not None:
            x = self.filter.update(t, x)
        self.x = x
        self.t = t
        self.t_us = t_us
        self.last_ms = ms
        self.received = now
        return True

    def request_streams(self) -> None:
        """SET_MESSAGE_INTERVAL for what the state needs: attitude and local
        position at the control rate, and in a real fleet SYSTEM_TIME, the
        global position and the EKF origin."""
        self.requested = True
        period_us = self.period * 1e6
        wanted = [(mav.MAVLINK_MSG_ID_ATTITUDE, period_us), (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, period_us)]
        if self.gps_clock:
            wanted.append((mav.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6))
        if self.group_frame:
            wanted.append((mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5))
            wanted.append((mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 1e6))
        for msg_id, interval in wanted:
            self.send(
                mav.MAVLink_command_long_message(
                    self.sysid, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0
                )
            )

    def alive(self, now: float, timeout_s: float) -> bool:
        return now - self.link_wall <= timeout_s

    # ------------------------------------------------------------ out

    def send(self, msg) -> None:
        self._send_bytes(self.codec.encode(msg))

    def _send_bytes(self, data: bytes) -> None:
        if not self.link.send(data):
            self.counters["tx_errors"] += 1

    def _set_point(self, stamp_ms: int, cls: type, values: tuple) -> None:
        """Send the step's set-point, kept to be sent again (``repeat_command``)."""
        prev = self._last_command
        if prev is None or not 0 <= stamp_ms - prev[0] < SET_POINT_GAP_MS:
            # The first set-point (of this link, or since a reboot), or one
            # after a pause long enough for a failsafe: set-points (re)start here.
            self.gap_end_ms = stamp_ms
        self._last_command = (stamp_ms, cls, values)
        self._send_bytes(self.codec.encode_values(cls, *values))

    def command(self, u: np.ndarray, stamp_ms: int, params: HeliParams) -> None:
        """SET_ACTUATOR_CONTROL_TARGET for step ``stamp_ms`` (docs/actuators.md)."""
        controls = controls_of(u, params)
        values = (stamp_ms * 1000, 0, self.sysid, 1, controls)
        self._set_point(stamp_ms, mav.MAVLink_set_actuator_control_target_message, values)
        self.counters["commands"] += 1

    def attitude(
        self, stamp_ms: int, euler: np.ndarray, rates: np.ndarray | None, main_thrust_n: float, params: HeliParams
    ) -> None:
        """SET_ATTITUDE_TARGET for step ``stamp_ms``: attitude (roll, pitch,
        yaw [rad]), body rates [rad/s] (None: marked ignored) and the main
        thrust [N], normalized by the firmware's hover-thrust parameter (its
        default until read)."""
        hover = self.hover_thrust
        if hover is None:
            hover = self.profile.hover_thrust_default if self.profile is not None else 0.5
            self.counters["hover_thrust_assumed"] += 1
        mask, rates = (0, rates) if rates is not None else (IGNORE_BODY_RATES, _NO_RATES)
        q, body, thrust = attitude_target(euler, rates, main_thrust_n, params, hover)
        values = (stamp_ms, self.sysid, 1, mask, q, *body, thrust)
        self._set_point(stamp_ms, mav.MAVLink_set_attitude_target_message, values)
        self.counters["attitude_targets"] += 1

    def paused_lately(self) -> bool:
        """Whether the set-points paused long enough for the vehicle's
        offboard-loss failsafe (or started only lately: a new link or a
        reboot) within two heartbeat periods (and a second) of the
        vehicle's time: a mode change seen now may be that failsafe's,
        reported by a heartbeat since. Heartbeats come at 1 Hz of wall time,
        several simulated seconds apart in a fast lockstep flight: without a
        period measured yet, PAUSE_WINDOW_MS."""
        if self._last_command is None or self.gap_end_ms is None:
            return True
        window = PAUSE_WINDOW_MS if self.heartbeat_ms is None else 2 * self.heartbeat_ms + 1000
        return self.last_ms - self.gap_end_ms < window  # (negative: the board clock went back)

    def streaming(self) -> bool:
        """Whether set-points stream: the last one sent answered the latest state."""
        return self._last_command is not None and self._last_command[0] == self.last_ms

    def repeat_command(self) -> bool:
        """The last set-point again, encoded anew (a resent signed frame
        would be a replay), if it answered the current state."""
        if self._last_command is None or self._last_command[0] != self.last_ms:
            return False
        _, cls, values = self._last_command
        self._send_bytes(self.codec.encode_values(cls, *values))
        self.counters["commands_repeated"] += 1
        return True

    def request_hover_thrust(self) -> bool:
        """PARAM_REQUEST_READ of the firmware's hover-thrust parameter (False: firmware not known yet)."""
        if self.profile is None:
            return False
        name = self.profile.hover_thrust_param.encode()
        self.send(mav.MAVLink_param_request_read_message(self.sysid, 1, name, -1))
        return True

    def meaning(self) -> str | None:
        """What the vehicle's mode means to a companion (``autopilots.OFFBOARD``, ``HOLD``, ...), None if not known."""
        return self.profile.meaning(self.mode) if self.profile is not None else None

    def arm(self) -> None:
        self.send(
            mav.MAVLink_command_long_message(self.sysid, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        )
        self.counters["arm_requests"] += 1

    def request_mode(self, meaning: str) -> bool:
        """Ask for the firmware's mode of ``meaning`` (OFFBOARD, HOLD, ...);
        False if the firmware is not known yet."""
        if self.profile is None:
            return False
        p2, p3 = self.profile.set_mode_params(self.profile.mode(meaning))
        self.send(
            mav.MAVLink_command_long_message(
                self.sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2, p3, 0, 0, 0, 0
            )
        )
        self.counters["mode_requests"] += 1
        return True


__all__ = ["VehicleLink"]
