"""fly's watchdog (``StallWatch``): what it says when simulated time stops,
from the wait texts the simulator and the companions send and from /proc
(real processes stand in for the flight's)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import pytest

from companion.mav.codec import Codec, mav
from companion.mav.protocol import COMPANION_COMPID
from groundstation.flight import StallWatch, process_state


def said(sysid: int, compid: int, text: str):
    """A STATUSTEXT as the ground station decodes it."""
    codec = Codec(sysid, compid)
    (m,) = Codec(255, 190).decode(codec.encode(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_NOTICE, text.encode())))
    return m


@pytest.fixture
def procs():
    started = {
        name: subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        for name in ("sitl", "companion5", "companion3")
    }
    yield started
    for p in started.values():
        p.kill()
        p.wait()


def test_it_names_the_chain_of_waits_and_ends_the_flight(procs):
    """The simulator waits for companion 5's command, companion 5 for 3's state:
    one line says so after NOTE_S, the flight ends after END_S."""
    watch = StallWatch(procs, (1, 3, 5))
    watch.advanced(45.0)
    watch.text(said(5, 1, "lockstep waits for its command of t=45.00 s"))
    watch.text(said(5, COMPANION_COMPID, "lockstep waits for 3's state of t=45.00 s"))
    lines: list[str] = []
    assert watch.check(lines.append) is False and not lines  # just stopped: nothing yet
    watch.since -= StallWatch.NOTE_S  # as if NOTE_S of wall time had passed without a new time
    assert watch.check(lines.append) is False
    (line,) = lines
    p5, p3 = procs["companion5"].pid, procs["companion3"].pid
    assert "t = 45.00 s" in line
    state = "(running|sleeping)"  # a process starting up, or waiting (both are alive)
    assert re.search(rf"the simulator waits for companion 5 \(pid {p5}, {state}\)'s command of t = 45\.00 s", line)
    assert re.search(rf"which waits for the state of companion 3 \(pid {p3}, {state}\)", line)
    watch.since -= StallWatch.END_S
    assert watch.check(lines.append) is True and len(lines) == 1  # said once
    # Time that moves again starts the watch over.
    watch.advanced(45.01)
    assert watch.check(lines.append) is False


def test_a_stopped_simulator_is_named_and_the_start_gate_has_longer(procs):
    sitl = procs["sitl"]
    sitl.send_signal(signal.SIGSTOP)
    try:
        deadline = time.monotonic() + 30
        while process_state(sitl) != "stopped":
            assert time.monotonic() < deadline
            time.sleep(0.01)
        watch = StallWatch(procs, (1, 3, 5))
        assert watch.bounds() == (StallWatch.NOTE_S + StallWatch.START_S, StallWatch.END_S + StallWatch.START_S)
        assert watch.diagnose() == f"the simulator (pid {sitl.pid}) is stopped (SIGSTOP?): nothing steps the world"
    finally:
        sitl.send_signal(signal.SIGCONT)
    watch.advanced(1.0)
    assert watch.bounds() == (StallWatch.NOTE_S, StallWatch.END_S)
    assert "says nothing of what it waits for" in watch.diagnose()
    procs["companion5"].kill()
    procs["companion5"].wait()
    assert process_state(procs["companion5"]) == "exited (code -9)"
