"""The virtual leader against the analytic path: a straight leg and a rounded corner."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from companion.core.path import PathSpec, VirtualLeader
from companion.core.state import I_R, I_YAW, POS, VEL

SPEED, RAMP = 2.0, 5.0
# numpy's float64 sin, cos and arctan2 are libm's unless its build dispatches
# them to SIMD code (SVML, on CPUs with AVX-512).
LIBM_TRANSCENDENTALS = not np._core._multiarray_umath.__cpu_features__.get("AVX512_SKX", False)


def test_straight_leg_follows_the_ramped_speed_profile():
    vl = VirtualLeader(PathSpec(((0.0, 0.0, -5.0), (100.0, 0.0, -5.0)), speed_mps=SPEED, ramp_s=RAMP))
    # 100 m: two half-ramps (5 m each, the quintic's mean is 1/2) and 45 s at 2 m/s.
    assert vl.duration_s == pytest.approx(100.0 / SPEED + RAMP, abs=1e-12)
    start, end = vl.state(0.0), vl.state(vl.duration_s + 1.0)
    # The speed is the mean over a 10 ms grid interval: at rest's edge about
    # v 10 (dt / ramp)^3 / 4 = 8e-8 m/s.
    assert np.allclose(start[POS], [0.0, 0.0, -5.0], atol=1e-12) and np.allclose(start[VEL], 0.0, atol=1e-6)
    assert np.allclose(end[POS], [100.0, 0.0, -5.0], atol=1e-9) and np.allclose(end[VEL], 0.0, atol=1e-6)
    for t in (10.0, 20.0, 40.0):
        x = vl.state(t)
        # At cruise, s(t) = v (t - ramp / 2). The timing is the trapezoid rule
        # on a 10 ms grid of a smooth profile: error ~ v dt^2, well below 1 mm.
        assert x[0] == pytest.approx(SPEED * (t - RAMP / 2), abs=1e-3)
        assert np.allclose(x[1:3], [0.0, -5.0], atol=1e-12)
        assert np.allclose(x[VEL], [SPEED, 0.0, 0.0], atol=1e-3)
        assert x[I_YAW] == 0.0 and x[I_R] == 0.0
    # Halfway up the ramp the speed is v * smoothstep(1/2) = v / 2. The
    # speed is a grid interval's mean placed at the interval's end, half an
    # interval late: v S'(1/2) / ramp * dt / 2 = 3.75e-3 m/s low here.
    assert np.linalg.norm(vl.state(RAMP / 2)[VEL]) == pytest.approx(SPEED / 2, abs=4e-3)


def test_rounded_corner_is_a_circle_flown_at_yaw_rate_v_over_r():
    r = 10.0
    vl = VirtualLeader(PathSpec(((0.0, 0.0, -5.0), (50.0, 0.0, -5.0), (50.0, 50.0, -5.0)), SPEED, r, RAMP))
    # A 90 deg turn north -> east: the arc joins (40, 0) to (50, 10) about (40, 10).
    assert vl.length_m == pytest.approx(40.0 + 0.5 * math.pi * r + 40.0, abs=1e-12)
    times = np.linspace(0.0, vl.duration_s, 2001)
    xs = vl.states(times)
    center = np.array([40.0, 10.0])
    on_arc = (xs[:, 0] > 40.0 + 1e-9) & (xs[:, 1] < 10.0 - 1e-9)
    assert on_arc.sum() > 50
    for x in xs[on_arc]:
        assert np.linalg.norm(x[:2] - center) == pytest.approx(r, abs=1e-9)
        speed = np.linalg.norm(x[VEL])
        assert x[I_R] == pytest.approx(speed / r, rel=1e-9)  # turning to starboard: yaw increases
        assert x[I_YAW] == pytest.approx(math.atan2(x[4], x[3]), abs=1e-9)  # heading along the velocity
    first, second = xs[xs[:, 0] <= 40.0], xs[xs[:, 1] >= 10.0]
    assert np.allclose(first[:, 1], 0.0, atol=1e-12) and np.allclose(first[:, I_YAW], 0.0)
    assert np.allclose(second[:, 0], 50.0, atol=1e-9) and np.allclose(second[:, I_YAW], math.pi / 2, atol=1e-12)
    # The vectorized forecast and the single state agree.
    for k in (0, 700, 1000, 1500, 2000):
        assert np.allclose(xs[k], vl.state(times[k]), atol=1e-9)


@pytest.mark.parametrize(
    "spec",
    [
        PathSpec(((0.0, 0.0, -10.0), (60.0, 0.0, -10.0), (60.0, 40.0, -10.0)), SPEED, 10.0, RAMP),
        PathSpec(
            ((0, 0, -10), (30, 0, -12), (30, 40, -8), (0, 40, -10), (5, 5, -10)), 3.0, 8.0, 4.0
        ),  # climbs, turns both ways
        PathSpec(((0, 0, -10), (30, 0, -12), (30, 40, -8)), SPEED, 10.0, RAMP, yaw_deg=30.0),  # a fixed heading
        PathSpec(((0.0, 0.0, -10.0), (10.0, 0.0, -10.0)), SPEED, 0.0, 0.0),  # no ramp
    ],
    ids=["corner", "climbing-zigzag", "fixed-heading", "no-ramp"],
)
def test_the_compiled_forecast_is_numpys_to_the_bit(rng, spec):
    """``states`` (one compiled call) against ``states_numpy`` (numpy's
    interp, searchsorted, clip and vector arithmetic), over 2,000 horizons
    from before the start to past the end, some holding the timing grid's
    own nodes (np.interp's exact branch) or times that are not finite
    (numpy's own way then): every bit of every state equal, so a flight
    flies the same numbers either way. Where numpy's float64 transcendental
    functions are SIMD ones (AVX-512 builds may use them) instead of libm's,
    within 4 ulp."""
    vl = VirtualLeader(spec)
    for k in range(2_000):
        times = rng.uniform(-5.0, vl.duration_s + 10.0) + 0.05 * np.arange(21)
        if k % 10 == 0:
            times = np.concatenate([times, vl._t[rng.integers(0, len(vl._t), 5)], [vl._t[-1], vl._t[0]]])
        if k % 100 == 1:
            times[int(rng.integers(times.size))] = float(rng.choice([math.nan, math.inf, -math.inf]))
        fast, ref = vl.states(times), vl.states_numpy(times)
        if LIBM_TRANSCENDENTALS:
            assert np.array_equal(fast.view(np.int64), ref.view(np.int64)), k
        else:
            np.testing.assert_array_max_ulp(fast, ref, maxulp=4)


def test_warm_up_compiles_the_path_forecast():
    """The forecast's kernel is compiled (or loaded) before a flight, not at
    a group leader's first step. In a fresh process: this session's own
    warm-up has already compiled it here. Only the entry point is checked:
    loaded from numba's cache, it carries the helper it inlines, whose own
    dispatcher then stays empty."""
    from companion.core.jit import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("without numba nothing is compiled")
    code = (
        "import numpy as np\n"
        "from companion.config.scenario import load_scenario\n"
        "from companion.core import path\n"
        "from companion.core.warmup import warm_up\n"
        "assert not path._states_into.signatures\n"
        "sc = load_scenario()\n"
        "warm_up(sc.params, sc.controller, 1.0 / sc.control_rate_hz)\n"
        "before = list(path._states_into.signatures)\n"
        "spec = path.PathSpec(((5.0, 1.0, -8.0), (40.0, 3.0, -9.0)), speed_mps=1.5)\n"
        "path.VirtualLeader(spec).states(np.linspace(0.0, 30.0, 301))\n"
        "print(len(before), len(path._states_into.signatures))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True)
    # One signature after the warm-up, and the flight's call adds none.
    assert out.stdout.split() == ["1", "1"], out.stdout + out.stderr


def test_a_heading_that_is_no_number_is_refused():
    with pytest.raises(ValueError, match="yaw_deg"):
        PathSpec(((0.0, 0.0, -10.0), (10.0, 0.0, -10.0)), yaw_deg=math.nan)
