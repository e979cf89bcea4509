"""A lockstep flight repeats bit for bit: on a cold numba cache and a warm
one, on an idle machine and a loaded one, in a real fleet and an ideal one.

Each flight is the default one (``heliform-gcs fly``: the paper's six
helicopters) cut to 3 s: its start (the start gate, every vehicle's clock
and frame reaching its companion, the first solves) and the first seconds
of its convergence, where a start that depended on which datagram came first
in wall time showed (its ``states.bin`` differed from the first steps). The
whole state log is compared, never a prefix: the simulator ends every
flight at its duration.

One fresh numba cache for the module: the ideal fleet's first flight
compiles every kernel but the real fleet's sensors (in the ground station's
warm-up child), the real fleet's first flight those; every other flight
loads them. The load: two processes spinning on the two cores, started
before the flight and killed after it.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys

import pytest
from support.flight import fly_quietly

from companion.core import jit

pytestmark = pytest.mark.skipif(not jit.HAVE_NUMBA, reason="the cache's code is numba's")

DURATION = "3"
PROCESSES = ("sitl", *(f"companion{s}" for s in range(1, 7)))


@contextlib.contextmanager
def busy(n: int = 2):
    """``n`` processes that keep a core each busy, for as long as the block runs."""
    spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in spin:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """The flights by name: (states.bin bytes, summary.json, each process's summary by name: sitl, companionN)."""
    tmp = tmp_path_factory.mktemp("repeat")
    cache = {"NUMBA_CACHE_DIR": str(tmp / "numba-cache")}
    out = {}

    def fly(name: str, *args: str) -> str:
        run = tmp / name
        r = fly_quietly(None, run, "--duration", DURATION, *args, **cache)
        assert r.returncode == 0, r.stdout + r.stderr
        processes = {p: json.loads((run / f"{p}.json").read_text()) for p in PROCESSES}
        out[name] = ((run / "states.bin").read_bytes(), json.loads((run / "summary.json").read_text()), processes)
        return r.stdout + r.stderr

    assert "compiling controller kernels (first run only" in fly("ideal cold", "--ideal")  # an empty cache
    with busy():
        fly("ideal warm, busy", "--ideal")
    fly("real cold")
    fly("real warm")
    with busy():
        fly("real warm, busy")
    return out


def test_the_ideal_fleet_repeats_cold_or_warm_idle_or_loaded(flights):
    cold = flights["ideal cold"][0]
    assert len(cold) > 300 * 97 * 8  # 300 steps of 97 float64 (t, six times x[12] and u[4])
    assert flights["ideal warm, busy"][0] == cold


def test_the_real_fleet_repeats_cold_or_warm_idle_or_loaded(flights):
    cold = flights["real cold"][0]
    assert len(cold) > 300 * 97 * 8
    assert flights["real warm"][0] == cold
    assert flights["real warm, busy"][0] == cold


def test_every_companion_has_its_clock_and_frame_with_its_first_state(flights):
    """The counters that told the start's race: states formed before the
    vehicle's clock (SYSTEM_TIME) or frame (GPS_GLOBAL_ORIGIN) had come,
    or from its global position for want of the frame."""
    for name in ("real cold", "real warm", "real warm, busy"):
        for s in range(1, 7):
            c = flights[name][2][f"companion{s}"]["counters"]
            assert {k: c.get(k, 0) for k in ("no_clock", "no_frame", "states_from_global")} == {
                "no_clock": 0,
                "no_frame": 0,
                "states_from_global": 0,
            }, (name, s)


def test_no_flight_compiles_after_its_warm_up(flights):
    """Cold cache or warm: the kernels are compiled (in a warm-up child) and
    loaded before any process flies; the simulator and each companion count
    numba's compilations from then on, and the ground station sums them.
    Nor does any of them compile in its warm-up: each loads the cache's code."""
    for name, (_, summary, processes) in flights.items():
        numba = summary["numba"]
        assert set(numba["processes"]) == set(PROCESSES), name
        assert numba["compiles_after_warmup"] == 0, (name, numba)
        for p, own in processes.items():
            assert own["numba"]["compiles_in_warmup"] == own["numba"]["compiles_after_warmup"] == 0, (name, p, own)
