"""The plain-Python fallback gives what the compiled kernels give, also for
NaN, inf and out-of-range input: the same inputs run in two processes, one
with ``HELIFORM_NO_NUMBA=1``, and their answers are compared."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import pytest

from companion.core.jit import HAVE_NUMBA

# Every case prints one JSON line of floats as strings (NaN and inf survive).
SCRIPT = textwrap.dedent(
    """
    import json, math
    import numpy as np
    from companion.config.loader import load_heli_params
    from companion.core.design import ControllerConfig, make_controller
    from companion.core.dynamics import sincos
    from companion.core.formation import L_ALPHA, wrap_angle
    from companion.core.jit import HAVE_NUMBA
    from companion.core.prediction import constant_velocity_forecast
    from companion.core.state import RATE

    out = {"numba": HAVE_NUMBA}
    # NaN and inf, and ordinary angles. (Beyond about 1e15 rad the compiled
    # code's fused multiply-add keeps bits the fallback rounds away: both
    # answers are then noise of the size of an ulp of the angle.)
    odd = [float("nan"), float("inf"), -float("inf"), 3.5, -7.0, 1000.25]
    out["wrap_angle"] = [repr(float(wrap_angle(a))) for a in odd]
    out["sincos"] = [[repr(float(v)) for v in sincos(a)] for a in odd + [1e300, -1e19]]

    params = load_heli_params()
    lead = np.zeros(12)
    lead[0] = 2.0
    def flight(x, times):
        ctl = make_controller(params, ControllerConfig(), L_ALPHA, np.array([2.0, 0.5, 0.0, 0.0]))
        nodes, _ = constant_velocity_forecast(lead[None], ctl.ocp.n_steps, ctl.ocp.dtau)
        rows = []
        for t in times:
            u, st = ctl.update(t, x, nodes, 0.01)
            rows.append([st.ok, repr(float(st.f_norm)), repr(float(st.gmres_residual)), [repr(float(v)) for v in u]])
        return rows
    spin = np.zeros(12)
    spin[RATE] = 50.0  # the horizon's rollout overflows once the horizon has grown
    out["spin"] = flight(spin, (0.0, 0.01, 3.0, 3.01))
    nan_state = np.zeros(12)
    nan_state[6] = float("nan")
    out["nan_state"] = flight(nan_state, (0.0, 0.01))
    print(json.dumps(out))
    """
)


def _run(no_numba: bool) -> dict:
    env = dict(os.environ)
    env.pop("HELIFORM_NO_NUMBA", None)
    if no_numba:
        env["HELIFORM_NO_NUMBA"] = "1"
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=None)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _same(a: str, b: str, rtol: float) -> bool:
    x, y = float(a), float(b)
    if math.isnan(x) or math.isnan(y):
        return math.isnan(x) and math.isnan(y)
    if math.isinf(x) or math.isinf(y):
        return x == y
    return math.isclose(x, y, rel_tol=rtol, abs_tol=1e-9)


@pytest.fixture(scope="module")
def both() -> tuple[dict, dict]:
    if not HAVE_NUMBA:
        pytest.skip("numba is not installed: there is no compiled backend to compare with")
    return _run(False), _run(True)


def test_the_two_processes_ran_the_two_backends(both):
    compiled, fallback = both
    assert compiled["numba"] is True and fallback["numba"] is False


@pytest.mark.parametrize("name", ["wrap_angle", "sincos"])
def test_scalar_kernels_agree_on_odd_input(both, name):
    compiled, fallback = both
    # The same operations in the same order: equal to the last bit except
    # where the compiled code may contract a multiply-add (1 ulp).
    flat_c = [v for row in compiled[name] for v in (row if isinstance(row, list) else [row])]
    flat_f = [v for row in fallback[name] for v in (row if isinstance(row, list) else [row])]
    assert len(flat_c) == len(flat_f)
    for c, f in zip(flat_c, flat_f, strict=True):
        assert _same(c, f, 1e-15), (name, c, f)


@pytest.mark.parametrize("case", ["spin", "nan_state"])
def test_controller_reports_the_same_failures(both, case):
    compiled, fallback = both
    for (ok_c, fn_c, res_c, u_c), (ok_f, fn_f, res_f, u_f) in zip(compiled[case], fallback[case], strict=True):
        # The fallback must not raise where the kernel returns NaN: same ok,
        # same NaN-ness. Finite values agree to 1e-4 relative: the compiled
        # code reassociates sums (fastmath), and a Newton start and a few
        # GMRES steps amplify those roundings to about 1e-6.
        assert ok_c == ok_f, (case, fn_c, fn_f)
        assert _same(fn_c, fn_f, 1e-4) and _same(res_c, res_f, 1e-1 if ok_c else 0.0)
        for c, f in zip(u_c, u_f, strict=True):
            assert _same(c, f, 1e-4), (case, c, f)
    assert not compiled[case][-1][0]  # both cases end in a failed update
