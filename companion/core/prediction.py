"""Leader forecasts over the horizon: constant velocity and yaw rate.

A follower only receives its leaders' current states (with a measured age);
the NMPC needs them at every horizon node. The forecast moves the position
along the current velocity and the heading at the current yaw rate, and
holds everything else. ``age`` shifts the forecast forward by how old the
data is, so a 30 ms old packet is treated as what it is.
"""

from __future__ import annotations

import numpy as np

from companion.core import fmath
from companion.core.jit import njit
from companion.core.state import NX


@njit
def forecast_into(state, age, dtau, nodes, rates):
    """nodes[i] = state + (age + i dtau) rate; rates[i] = rate."""
    phi, theta = state[6], state[7]
    q, r = state[10], state[11]
    ct = fmath.cos(theta)
    yaw_rate = (fmath.sin(phi) * q + fmath.cos(phi) * r) / ct if abs(ct) > 1e-6 else 0.0
    n1 = nodes.shape[0]
    for i in range(n1):
        tau = age + i * dtau
        for k in range(NX):
            rates[i, k] = 0.0
        rates[i, 0] = state[3]
        rates[i, 1] = state[4]
        rates[i, 2] = state[5]
        rates[i, 8] = yaw_rate
        for k in range(NX):
            nodes[i, k] = state[k] + tau * rates[i, k]


def constant_velocity_forecast(
    states: np.ndarray, n_steps: int, dtau: float, ages: np.ndarray | float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(nodes, rates), each (n, N+1, 12), for current states (n, 12)."""
    s = np.asarray(states, dtype=float).reshape(-1, NX)
    ages = np.broadcast_to(np.asarray(ages, dtype=float), (s.shape[0],))
    nodes = np.empty((s.shape[0], n_steps + 1, NX))
    rates = np.empty_like(nodes)
    for j in range(s.shape[0]):
        forecast_into(s[j], float(ages[j]), float(dtau), nodes[j], rates[j])
    return nodes, rates
