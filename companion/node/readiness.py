"""While the kernels load: a companion that says it is alive, and not yet ready.

Loading the controller's kernels takes about a second from a warm numba
cache and a minute or more from a cold one. Meanwhile a background thread
owns the formation socket:

* HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
  MAV_STATE_BOOT) to every ``--network`` entry, every ground station heard
  and the vehicle;
* COMMAND_LONG MAV_CMD_REQUEST_MESSAGE for HEARTBEAT (param1 = 0) answered
  with a HEARTBEAT;
* a role command answered with COMMAND_ACK MAV_RESULT_TEMPORARILY_REJECTED:
  the ground station retries until the companion is ready. A role kept and
  taken later instead would be acknowledged at a time nobody can predict,
  after the ground station may have sent another, and would take a second
  path into the supervisor; refusing it for now keeps one path.

``stop()`` ends the thread before the main loop owns the socket.
"""

from __future__ import annotations

import threading
import time

from companion.mav.codec import mav
from companion.mav.protocol import COMPANION_COMPID, ROLE_COMMAND, ack
from companion.node.network import FormationNetwork
from companion.node.vehicle_link import VehicleLink

HEARTBEAT_S = 1.0


def heartbeat(custom_mode: int, system_status: int):
    """The companion's HEARTBEAT (``custom_mode``: its cstate)."""
    return mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, custom_mode, system_status, 3
    )


def answer_request(net: FormationNetwork, m, addr: tuple[str, int], hb) -> bool:
    """Answer MAV_CMD_REQUEST_MESSAGE(HEARTBEAT) with ``hb``; True if it was one."""
    if m.command != mav.MAV_CMD_REQUEST_MESSAGE:
        return False
    src, comp = m.get_srcSystem(), m.get_srcComponent()
    if m.param1 == mav.MAVLINK_MSG_ID_HEARTBEAT:  # a float field; NaN or inf is no message id
        net.send(hb, addr)
        net.send(ack(m.command, mav.MAV_RESULT_ACCEPTED, 0, src, comp), addr)
    else:
        net.send(ack(m.command, mav.MAV_RESULT_UNSUPPORTED, 0, src, comp), addr)
    return True


class Loading:
    """The loading thread: ``with Loading(net): warm_up(...)``."""

    def __init__(self, net: FormationNetwork, vehicle: VehicleLink | None = None, period_s: float = 0.05) -> None:
        self.net = net
        self.vehicle = vehicle
        self.poll_s = period_s
        self.rejected = 0  # role commands answered TEMPORARILY_REJECTED
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="companion-loading", daemon=True)

    def __enter__(self) -> Loading:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        import select

        net = self.net
        hb = heartbeat(0, mav.MAV_STATE_BOOT)
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + HEARTBEAT_S
                net.expire(now)
                net.broadcast(net.codec.encode(hb))
                if self.vehicle is not None:
                    self.vehicle.send(hb)  # the autopilot, too, hears a companion alive and booting
            try:
                ready, _, _ = select.select([net.sock], [], [], min(self.poll_s, max(next_hb - now, 0.0)))
            except (OSError, ValueError):
                return  # the socket was closed under us: the process is ending
            if not ready:
                continue
            for m, addr in net.drain(time.monotonic()):
                if m.command == ROLE_COMMAND:
                    if m.target_system == net.sysid and m.target_component in (0, COMPANION_COMPID):
                        self.rejected += 1
                        net.counters["roles_while_loading"] += 1
                        net.send(
                            ack(
                                ROLE_COMMAND,
                                mav.MAV_RESULT_TEMPORARILY_REJECTED,
                                0,
                                m.get_srcSystem(),
                                m.get_srcComponent(),
                            ),
                            addr,
                        )
                elif not answer_request(net, m, addr, hb):
                    net.send(
                        ack(m.command, mav.MAV_RESULT_TEMPORARILY_REJECTED, 0, m.get_srcSystem(), m.get_srcComponent()),
                        addr,
                    )


__all__ = ["Loading", "answer_request", "heartbeat"]
