"""Get every controller kernel ready before the first real update.

On a warm numba cache this loads the machine code (about a second); on a
cold one it compiles it (about a minute on a 2-core x86 machine, minutes on
a board). Programs call it once before they fly: ``heliform-companion
prepare``, the ground station before it starts a flight's companions, and
each companion before it answers as ready.
"""

from __future__ import annotations

import math
import time

import numpy as np

from companion.core.design import ControllerConfig, make_controller
from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.core.params import HeliParams
from companion.core.state import NX


def warm_up(params: HeliParams, config: ControllerConfig, period: float) -> float:
    """One update of each scheme on a throwaway controller, so that the
    first real update does not pay numba's cache load (0.1-0.4 s, which
    left the group without this helicopter's state and its followers
    holding at the start) or, on a cold cache, the compilation. Returns
    the seconds it took."""
    t0 = time.perf_counter()
    x = np.zeros(NX)
    x[2] = -10.0
    for scheme, desired, n_leaders in (
        (TRACK, (0.0, 0.0, 0.0, 0.0), 1),
        (L_ALPHA, (4.0, math.pi, 0.0, 0.0), 1),
        (L_L, (4.0, 4.0, math.pi / 3, 0.0), 2),
    ):
        ctrl = make_controller(params, config, scheme, np.array(desired), 4.0)
        nodes = np.repeat(x[None, None, :], ctrl.ocp.n_steps + 1, axis=1).repeat(n_leaders, axis=0)
        nodes[:, :, 0] += 4.0 + 4.0 * np.arange(n_leaders)[:, None]
        ctrl.update(0.0, x, nodes, period, leader_rates=np.zeros_like(nodes))
    return time.perf_counter() - t0
