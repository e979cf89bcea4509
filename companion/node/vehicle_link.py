"""One autopilot: telemetry in, a state out; set-points and mode commands in, MAVLink out.

The link is handed in (``companion.mav.link.open_link``: UDP, TCP or a
serial device). Datagrams are decoded one by one; TCP and serial bytes go
through a stream decoder that reassembles frames. A new state is a pair
ATTITUDE + LOCAL_POSITION_NED with the same ``time_boot_ms``, later than
the last one: the vehicle's clock is the companion's time (simulated time
in lockstep).

The autopilot is a firmware of ``companion.mav.autopilots`` (PX4,
ArduPilot), known from its HEARTBEAT or given: mode requests go out in
that firmware's numbers, and its hover-thrust parameter is read for the
attitude targets' normalized thrust.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from companion.core.params import HeliParams
from companion.mav.actuators import attitude_target, input_to_controls
from companion.mav.autopilots import AutopilotProfile, profile_of
from companion.mav.codec import Codec, StreamDecoder, mav
from companion.mav.link import Link

MAX_DATAGRAMS_PER_PUMP = 256


class VehicleLink:
    """The vehicle's last state ``x`` at its time ``t`` [s], its mode and
    arming, and the wall time its telemetry was last heard (``link_wall``)."""

    def __init__(self, link: Link, sysid: int, codec: Codec, profile: AutopilotProfile | None = None) -> None:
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
        self.last_ms = -1
        self.received = -math.inf  # wall time the last new state was complete
        self.link_wall = -math.inf
        self.mode = -1
        self.armed = False
        self.repeated = False  # the current state came again (lockstep: a datagram may be lost)
        self._last_command = None  # (stamp_ms, message builder) of the last set-point
        self._pending: dict[int, list] = {}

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
        new = False
        msgs = self._stream.feed(data) if self._stream is not None else self.codec.decode(data)
        for m in msgs:
            if m.get_srcSystem() != self.sysid:
                continue
            kind = m.get_type()
            if kind in ("ATTITUDE", "LOCAL_POSITION_NED"):
                # The link is alive even when the simulated clock stands still
                # (a lockstep start gate repeats t = 0): only a new time is a new state.
                self.link_wall = now
                new |= self._part(m, kind, now)
            elif kind == "HEARTBEAT":
                if m.get_srcComponent() != mav.MAV_COMP_ID_AUTOPILOT1:
                    continue  # another component of this system (a camera, a gimbal), not the autopilot
                self.mode = m.custom_mode
                self.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                if self.forced_profile is None:
                    self.profile = profile_of(m.autopilot)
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

    def _part(self, m, kind: str, now: float) -> bool:
        ms = m.time_boot_ms
        if ms <= self.last_ms:
            if ms == self.last_ms and kind == "LOCAL_POSITION_NED":
                self.repeated = True  # the simulator repeats a step it still waits for
            return False
        slot = self._pending.setdefault(ms, [None, None])
        slot[0 if kind == "LOCAL_POSITION_NED" else 1] = m
        if slot[0] is None or slot[1] is None:
            return False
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
            del self._pending[ms]
            return False
        self.x = x
        self.t = ms / 1000.0
        self.last_ms = ms
        self.received = now
        self._pending = {k: v for k, v in self._pending.items() if k > ms}
        return True

    def alive(self, now: float, timeout_s: float) -> bool:
        return now - self.link_wall <= timeout_s

    # ------------------------------------------------------------ out

    def send(self, msg) -> None:
        if not self.link.send(self.codec.encode(msg)):
            self.counters["tx_errors"] += 1

    def command(self, u: np.ndarray, stamp_ms: int, params: HeliParams) -> None:
        """SET_ACTUATOR_CONTROL_TARGET for step ``stamp_ms`` (docs/actuators.md)."""
        controls = input_to_controls(u, params).tolist()
        sysid = self.sysid

        def build():
            return mav.MAVLink_set_actuator_control_target_message(stamp_ms * 1000, 0, sysid, 1, controls)

        self._last_command = (stamp_ms, build)
        self.send(build())
        self.counters["commands"] += 1

    def attitude(
        self, stamp_ms: int, euler: np.ndarray, rates: np.ndarray, main_thrust_n: float, params: HeliParams
    ) -> None:
        """SET_ATTITUDE_TARGET for step ``stamp_ms``: attitude (roll, pitch,
        yaw [rad]), body rates [rad/s] and the main thrust [N], normalized
        by the firmware's hover-thrust parameter (its default until read)."""
        hover = self.hover_thrust
        if hover is None:
            hover = self.profile.hover_thrust_default if self.profile is not None else 0.5
            self.counters["hover_thrust_assumed"] += 1
        q, body, thrust = attitude_target(euler, rates, main_thrust_n, params, hover)
        sysid = self.sysid

        def build():
            return mav.MAVLink_set_attitude_target_message(stamp_ms, sysid, 1, 0, q, *body, thrust)

        self._last_command = (stamp_ms, build)
        self.send(build())
        self.counters["attitude_targets"] += 1

    def repeat_command(self) -> bool:
        """The last set-point again, encoded anew (a resent signed frame
        would be a replay), if it answered the current state."""
        if self._last_command is None or self._last_command[0] != self.last_ms:
            return False
        self.send(self._last_command[1]())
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
