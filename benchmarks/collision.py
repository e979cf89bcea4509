"""The cost of the collision potential a companion switches on during a
formation change: µs per controller update of an l-alpha follower with the
potential off, and on against 1, 5, 11 and 47 neighbours (a 6-, 12- and
48-helicopter group), median and p99 over many updates.

    python benchmarks/collision.py [--updates N]

The neighbours hover 3-6 m around the follower (inside the potential's
3 m radius for the nearest), forecast at constant velocity over the
horizon as the companion forecasts them.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from companion.config.scenario import load_scenario
from companion.core.prediction import constant_velocity_forecast
from companion.mav.protocol import Role
from companion.node.control_step import (
    TRANSITION_COLLISION_RADIUS_M,
    TRANSITION_COLLISION_WEIGHT,
    ControlStep,
    LeaderData,
)


def neighbours(x: np.ndarray, n: int, n_steps: int, dtau: float) -> np.ndarray | None:
    if n == 0:
        return None
    states = np.repeat(x[None], n, axis=0)
    for k in range(n):
        r = 3.0 + 3.0 * k / max(n - 1, 1)
        a = 2 * math.pi * k / n + 0.3
        states[k, 0] += r * math.cos(a)
        states[k, 1] += r * math.sin(a)
    nodes, _ = constant_velocity_forecast(states, n_steps, dtau, np.zeros(n))
    return np.ascontiguousarray(nodes[:, :, :3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=2000, help="timed updates per case (default 2000)")
    args = ap.parse_args()
    sc = load_scenario()
    period = 1.0 / sc.control_rate_hz
    x = np.zeros(12)
    x[2] = -10.0
    leader = x.copy()
    leader[0] += 4.0
    peers = {101: LeaderData(0, leader)}
    print(
        f"collision potential w_c = {TRANSITION_COLLISION_WEIGHT:g}, r_s = {TRANSITION_COLLISION_RADIUS_M:g} m; "
        f"{args.updates} updates per case; l-alpha follower"
    )
    print(f"{'neighbours':>10} {'median us':>10} {'p99 us':>8}")
    for n in (0, 1, 5, 11, 47):
        step = ControlStep(sc.params, sc.controller, period, None)
        # A role with a transition: the potential is on (n > 0) for its length.
        step.set_role(Role(1, (101,), (4.0, math.pi, 0.0, 0.0), 1e6 if n else 0.0), 0.0, x, peers)
        inputs = step.leader_inputs(0.0, peers)
        ocp = step.controller.ocp
        obst = neighbours(x, n, ocp.n_steps, ocp.dtau)
        times = []
        for k in range(200 + args.updates):
            t = k * period
            t0 = time.perf_counter()
            step.update(t, x, inputs, obst)
            if k >= 200:  # after the warm-up (compiled kernels, a converged U)
                times.append(time.perf_counter() - t0)
        us = np.array(times) * 1e6
        label = "off" if n == 0 else str(n)
        print(f"{label:>10} {np.median(us):10.1f} {np.percentile(us, 99):8.1f}")


if __name__ == "__main__":
    main()
