"""A controller that raises must not end the companion: it holds, reports and flies on.

Everything is real (the SITL in a thread, the companion's loop, its sockets)
except the controller's update, which a test double makes raise a few times:
no input reaches that path on purpose in a healthy controller.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest
from support.sitl import quiet_scenario, running

from companion.core.formation import TRACK
from companion.mav.codec import Codec
from companion.mav.link import parse_address
from companion.mav.protocol import FLYING, HOLD_REINIT, Role
from companion.node.process import Companion, CompanionOptions, open_sockets
from sim_backend.vehicle import HOVER_HOLD, OFFBOARD

FAILURES = 3


def _until(pred, what: str, seconds: float = 60.0, poll=None) -> None:
    """Wait for ``pred``; the bound only ends a test that would hang (a slow machine passes)."""
    end = time.monotonic() + seconds
    while not pred():
        if poll is not None:
            poll()
        if time.monotonic() > end:
            raise AssertionError(f"never: {what}")
        time.sleep(0.005)


@pytest.fixture
def ground():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    yield s
    s.close()


def test_controller_exception_holds_reports_and_rejoins(ground):
    scenario = quiet_scenario(1)
    with running(scenario, clock="realtime") as (sim, _st):
        options = CompanionOptions(
            sysid=1,
            vehicle=parse_address(f"udpout:127.0.0.1:{sim.options.base_port + 1}"),
            listen=parse_address("udpin:127.0.0.1:0"),
            network=(parse_address(f"udpout:127.0.0.1:{ground.getsockname()[1]}"),),
            scenario=scenario,
            initial_role=Role(TRACK, (), (0.0, 0.0, 0.0, 0.0)),
            arm=True,
            take_control=True,
        )
        companion = Companion(options, *open_sockets(options))
        loop = threading.Thread(target=companion.run, daemon=True)
        loop.start()
        try:
            vehicle = sim.vehicles[0]
            _until(lambda: companion.sup.state == FLYING and vehicle.mode == OFFBOARD, "flying OFFBOARD")

            controller = companion.step.controller
            real_update = controller.update
            calls = {"raised": 0, "after": 0}

            def update(*args, **kw):
                if calls["raised"] < FAILURES:
                    calls["raised"] += 1
                    raise FloatingPointError("overflow in the residual")
                calls["after"] += 1
                return real_update(*args, **kw)

            controller.update = update
            states, modes = set(), set()

            def watch():
                states.add(companion.sup.state)
                modes.add(vehicle.mode)

            _until(lambda: calls["after"] >= 100 and companion.sup.state == FLYING, "rejoined", poll=watch)
            _until(lambda: vehicle.mode == OFFBOARD, "OFFBOARD again", poll=watch)
        finally:
            companion.stop()
            loop.join(timeout=30)
        assert not loop.is_alive()  # it ended because it was told to, not by the exception
        companion.close()
    assert calls["raised"] == FAILURES
    assert HOLD_REINIT in states and HOVER_HOLD in modes  # the vehicle's own hover-hold
    counters = companion.summary()["counters"]
    assert counters["controller_errors"] == FAILURES
    codec = Codec(255, 190)
    texts = []
    while True:
        try:
            data, _ = ground.recvfrom(65535)
        except BlockingIOError:
            break
        texts += [m.text for m in codec.decode(data) if m.get_type() == "STATUSTEXT"]
    # One report per failure (MAVLink carries 50 characters of it).
    assert sum(t.startswith("controller error: FloatingPointError: overflow") for t in texts) == FAILURES
    assert "rejoining the formation" in texts
