"""The status report: its schedule on the vehicle's clock and its frames."""

from __future__ import annotations

import math

import numpy as np

from companion.core.formation import L_ALPHA, L_L
from companion.mav.codec import Codec
from companion.mav.protocol import COMPANION_COMPID, FLYING, STATUS_FLOATS, STATUS_INTS, Role
from companion.node.status import ReportClock, Status, float32, formation_error_m, status_frames


def test_one_sample_per_slot_of_the_vehicle_clock_once_solved():
    clock = ReportClock(5.0)
    # t = 0 held (a start gate), no role yet: wall-rate samples, the slot stays open.
    assert clock.due(0.0, now=100.0, has_role=False, settled=False)
    assert not clock.due(0.0, now=100.1, has_role=False, settled=False)
    assert clock.due(0.0, now=100.3, has_role=False, settled=False)
    # The role came, the step is solved: t = 0's own sample, whatever came first.
    assert clock.due(0.0, now=100.31, has_role=True, settled=True)
    assert not clock.due(0.0, now=200.0, has_role=True, settled=True)  # the slot is taken
    assert not clock.due(0.19, now=200.0, has_role=True, settled=True)
    assert clock.due(0.2, now=200.0, has_role=True, settled=True)


def test_float32_fields_carry_out_of_range_values_as_infinity():
    assert float32(1e76) == math.inf and float32(-1e76) == -math.inf
    assert float32(1.5) == 1.5 and math.isnan(float32(math.nan))


def test_formation_error_weighs_angles_by_the_desired_lever():
    # l-alpha: e = (dl, dalpha, dz, dyaw); 0.1 rad at 4 m is 0.4 m (arc length to first order).
    role = Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0))
    assert math.isclose(formation_error_m(role, np.array([0.3, 0.1, 0.0, 0.5])), 0.5, rel_tol=1e-12)
    ll = Role(L_L, (1, 2), (4.0, 4.0, 1.0, 0.0))
    assert math.isclose(formation_error_m(ll, np.array([0.0, 0.3, 0.1, 0.0])), 0.5, rel_tol=1e-12)
    assert math.isnan(formation_error_m(None, np.zeros(4)))


def test_frames_decode_to_every_status_name():
    role = Role(L_ALPHA, (3,), (4.0, math.pi, 0.0, 0.0))
    s = Status(1.25, FLYING, role, np.zeros(4), np.array([4.0, math.pi, 0.0, 0.0]), None, (0.01,), 50.0, 2)
    msgs = Codec(255, 190).decode(status_frames(Codec(2, COMPANION_COMPID), s))
    names = {m.name: m for m in msgs}
    assert set(names) == set(STATUS_FLOATS) | set(STATUS_INTS)
    assert all(m.time_boot_ms == 1250 for m in msgs)
    assert names["cstate"].value == FLYING and names["lead1"].value == 3 and names["misses"].value == 2
    assert names["role"].value == L_ALPHA and math.isclose(names["age1_ms"].value, 10.0, rel_tol=1e-6)


def test_a_report_stamped_before_t0_is_stamped_at_0_not_wrapped():
    # A real fleet's first states can be a few ms before the group clock's
    # t = 0; time_boot_ms is unsigned, and -3 ms wrapped is 49.7 days.
    s = Status(-0.003, 0, None, np.full(4, math.nan), np.full(4, math.nan), None)
    msgs = Codec(255, 190).decode(status_frames(Codec(2, COMPANION_COMPID), s))
    assert msgs and all(m.time_boot_ms == 0 for m in msgs)
