"""A simulator in a thread, on a free block of ports, for tests of the SITL's links."""

from __future__ import annotations

import contextlib
import random

from companion.config.fleet import IDEAL
from companion.config.scenario import TurbulenceSpec, VehicleSpec, load_scenario
from companion.mav.link import AddressError
from sim_backend.simulator import SimOptions, Simulator, SimulatorThread


def quiet_scenario(n: int = 1, **changes):
    """The paper's scenario reduced to n still-air helicopters at rest, 10 m
    up, in an ideal fleet (one clock, one origin, perfect sensors: the
    vehicle's clock is the simulation's) unless ``fleet`` says otherwise."""
    base = load_scenario()
    changes.setdefault("fleet", IDEAL)
    vehicles = tuple(VehicleSpec(i + 1, 5.0 * i, 0.0, -10.0, 0.0) for i in range(n))
    return base.with_changes(
        vehicles=vehicles,
        gust=None,
        turbulence=TurbulenceSpec(0.0),
        group_leader=1,
        uncertainty_followers_pct=0.0,
        **changes,
    )


@contextlib.contextmanager
def running(scenario, duration_s: float | None = None, **options):
    """A simulator on a free block of ports, in a thread, closed on exit;
    ``duration_s``: it ends there on its own (None: when the block ends)."""
    last = None
    for _ in range(20):
        base = random.randrange(20000, 60000, 10)
        try:
            sim = Simulator(scenario, SimOptions(base_port=base, **options))
            break
        except AddressError as exc:
            last = exc
    else:
        raise last
    with SimulatorThread(sim, duration_s) as st:
        yield sim, st
