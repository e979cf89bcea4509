"""A scripted MAVLink client for the tests: a real UDP socket on loopback and
real MAVLink 2 frames (pymavlink, through companion.link's codec)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import numpy as np

from companion.mav.actuators import input_to_controls
from companion.mav.autopilots import DEFAULT_PROFILE, OFFBOARD
from companion.mav.codec import Codec, mav
from companion.mav.signing import Signing

# The default profile's (PX4's) OFFBOARD, as DO_SET_MODE's param2, param3.
OFFBOARD_ARGS = DEFAULT_PROFILE.set_mode_params(DEFAULT_PROFILE.mode(OFFBOARD))


class MavClient:
    def __init__(
        self, port: int, sysid: int = 255, compid: int = 190, target: int = 1, signing: Signing | None = None
    ) -> None:
        self.addr = ("127.0.0.1", port)
        self.codec = Codec(sysid, compid, signing)
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.log: list = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        self.sock.sendto(self.codec.encode(msg), self.addr)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def recv(self, timeout: float = 1.0) -> list:
        """Messages that arrive within ``timeout`` (at least one datagram's worth if any)."""
        end = time.monotonic() + timeout
        out = []
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                if out:
                    break
                continue
            out.extend(self.codec.decode(data))
            if out:
                break
        self.log.extend(out)
        return out

    def wait_for(self, pred: Callable, timeout: float = 5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.recv(0.2):
                if pred(m):
                    return m
        raise TimeoutError("no matching message")

    def command(self, cmd: int, *params: float, timeout: float = 3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mav.MAVLink_command_long_message(self.target, 1, cmd, 0, *p))
        return self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout)

    def actuate(self, u: np.ndarray, t_ms: int, params) -> None:
        c = input_to_controls(u, params)
        self.send(mav.MAVLink_set_actuator_control_target_message(t_ms * 1000, 0, self.target, 1, c))

    def take_over(self, u: np.ndarray, params, timeout: float = 10.0) -> None:
        """Stream u, arm, switch to OFFBOARD: the PX4-style takeover."""
        self.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        lpn = self.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", timeout)
        self.actuate(u, lpn.time_boot_ms, params)
        assert self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        self.actuate(u, lpn.time_boot_ms, params)
        ack = self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *OFFBOARD_ARGS)
        assert ack.result == mav.MAV_RESULT_ACCEPTED

    def fly(
        self, control: Callable[[float, object], np.ndarray | None], params, seconds: float, timeout: float = 60.0
    ) -> list:
        """Answer every LOCAL_POSITION_NED (the vehicle's state at t) with
        the command ``control(t, lpn)`` stamped t (lockstep); None: stay silent.
        Returns [(t, LOCAL_POSITION_NED, ATTITUDE)] in time order."""
        rows: dict[int, list] = {}
        end = time.monotonic() + timeout
        t_last = -1.0
        t_start = None
        while time.monotonic() < end:
            for m in self.recv(0.5):
                kind = m.get_type()
                if kind == "ATTITUDE":
                    rows.setdefault(m.time_boot_ms, [None, None])[1] = m
                elif kind == "LOCAL_POSITION_NED":
                    rows.setdefault(m.time_boot_ms, [None, None])[0] = m
                    t = m.time_boot_ms / 1000.0
                    if t_start is None:
                        t_start = t
                    u = control(t, m)
                    if u is not None:
                        self.actuate(u, m.time_boot_ms, params)
                    t_last = t
            if t_start is not None and t_last - t_start >= seconds:
                break
        return [(ms / 1000.0, r[0], r[1]) for ms, r in sorted(rows.items()) if r[0] is not None]
