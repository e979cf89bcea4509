"""Rotor commands <-> normalized actuator controls (docs/actuators.md).

References: the table of docs/actuators.md (limits of configs/ikarus_eco.yaml)
and the round trip, which must be exact to rounding inside the limits.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.mav.actuators import controls_to_input, input_to_controls


def test_the_documented_normalization(params):
    """docs/actuators.md: the centre of each range is control 0 for the
    moments and the tail, 0.5 for the throttle; the ends are +-1 (0..1 for
    the throttle); controls 4..7 are unused."""
    lim = params.limits
    lo, hi = lim.lower, lim.upper
    c = input_to_controls(0.5 * (lo + hi), params)
    assert c[0] == pytest.approx(0.0) and c[1] == pytest.approx(0.0) and c[2] == pytest.approx(0.0)
    assert c[3] == pytest.approx(0.5)
    assert input_to_controls(hi, params)[[0, 1, 2, 3]] == pytest.approx([1.0, 1.0, 1.0, 1.0])
    assert input_to_controls(lo, params)[[0, 1, 2, 3]] == pytest.approx([-1.0, -1.0, -1.0, 0.0])
    assert np.all(input_to_controls(lo, params)[4:] == 0.0)


def test_round_trip_inside_the_limits(params):
    rng = np.random.default_rng(5)
    lo, hi = params.limits.lower, params.limits.upper
    for _ in range(200):
        u = rng.uniform(lo, hi)
        back, saturated = controls_to_input(input_to_controls(u, params), params)
        assert not saturated
        assert np.allclose(back, u, rtol=1e-12, atol=1e-12)


def test_out_of_range_controls_saturate_and_say_so(params):
    lo, hi = params.limits.lower, params.limits.upper
    u, saturated = controls_to_input([2.0, -3.0, 1.5, -0.5, 0, 0, 0, 0], params)
    assert saturated
    # roll at its max, pitch at its min, main thrust at its min (throttle floor 0), tail at its max
    assert u == pytest.approx([hi[0], lo[1], lo[2], hi[3]])
