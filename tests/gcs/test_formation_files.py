"""Formation files: the shipped ones and every way to get one wrong."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from companion.config.loader import CONFIG_DIR, ConfigError
from groundstation.formation import load_formation, plan_transition, slot_positions

IDS = (1, 2, 3, 4, 5, 6)
SHIPPED = ("triangle6", "line6", "v6")


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_formations_are_valid_and_separated(name):
    f = load_formation(CONFIG_DIR / "formations" / f"{name}.yaml", IDS)
    slots = slot_positions(f)
    d = [np.linalg.norm(slots[a] - slots[b]) for a in slots for b in slots if a < b]
    assert min(d) >= f.min_separation_m


def test_triangle_slots_are_the_papers_mesh():
    f = load_formation(CONFIG_DIR / "formations" / "triangle6.yaml", IDS)
    s = slot_positions(f)
    # 4 m sides: row 2 at 4 cos 30 deg behind, row 3 at twice that (analytic).
    assert np.allclose(s[2], [-4 * math.cos(math.pi / 6), -2, 0], atol=1e-12)
    assert np.allclose(s[5], [-8 * math.cos(math.pi / 6), 0, 0], atol=1e-12)


def test_triangle_to_line_transition_keeps_separation():
    t = load_formation(CONFIG_DIR / "formations" / "triangle6.yaml", IDS)
    line = load_formation(CONFIG_DIR / "formations" / "line6.yaml", IDS)
    closest, _ = plan_transition(t, line, 10.0)
    assert closest >= line.min_separation_m


def _doc(helis, **top):
    return {"schema": "heliform/formation/1", "name": "t", "min_separation_m": 2.0, "helicopters": helis, **top}


LEAD = {"role": "leader"}
A = {"scheme": "l-alpha", "leader": 1, "l_m": 4.0, "alpha_deg": 180}
CASES = [
    (
        "unknown sysid",
        _doc({1: LEAD, 9: A}),
        "helicopters.9: system id 9 is not a helicopter of the scenario ([1, 2, 3, 4, 5, 6])",
    ),
    ("leads itself", _doc({1: LEAD, 2: {**A, "leader": 2}}), "helicopters.2.leader: helicopter 2 cannot lead itself"),
    (
        "leader cycle",
        _doc({1: LEAD, 2: {**A, "leader": 3}, 3: {**A, "leader": 2}}),
        "helicopters.2: leader cycle 2 -> 3 -> 2",
    ),
    (
        "l-l one leader",
        _doc({1: LEAD, 2: A, 3: {"scheme": "l-l", "leaders": [1], "l1_m": 4, "l2_m": 4, "beta_deg": 90}}),
        "helicopters.3.leaders: l-l needs a list of two leader system ids",
    ),
    (
        "l-l same leader twice",
        _doc({1: LEAD, 2: A, 3: {"scheme": "l-l", "leaders": [1, 1], "l1_m": 4, "l2_m": 4, "beta_deg": 90}}),
        "helicopters.3.leaders: l-l needs two distinct leaders, got 1 twice",
    ),
    (
        "triangle inequality",
        _doc({1: LEAD, 2: A, 3: {"scheme": "l-l", "leaders": [1, 2], "l1_m": 1, "l2_m": 1, "beta_deg": 90}}),
        "helicopters.3: no triangle has sides 1, 1 m and the leaders' 4 m (triangle inequality)",
    ),
    (
        "too close",
        _doc({1: LEAD, 2: {**A, "l_m": 1.0}}),
        "helicopters.2: its slot is 1.00 m from helicopter 1's, closer than min_separation_m = 2",
    ),
    ("no leader", _doc({2: A}), "helicopters: no group leader (one entry needs role: leader)"),
    (
        "a helicopter without a role",
        _doc({1: LEAD}),
        "helicopters: helicopters [2, 3, 4, 5, 6] of the scenario have no role",
    ),
    ("two leaders", _doc({1: LEAD, 2: LEAD}), "helicopters.2: a second group leader (already 1)"),
    (
        "leader not in formation",
        _doc({1: LEAD, 3: {**A, "leader": 2}}),
        "helicopters.3: leader 2 is not in the formation",
    ),
    (
        "unknown scheme",
        _doc({1: LEAD, 2: {**A, "scheme": "l-beta"}}),
        "helicopters.2.scheme: must be one of l-alpha, l-l; got 'l-beta'",
    ),
    ("zero distance", _doc({1: LEAD, 2: {**A, "l_m": 0.0}}), "helicopters.2.l_m: must be > 0, got 0"),
    (
        "typo",
        _doc({1: LEAD, 2: {**A, "alpah_deg": 10}}),
        "helicopters.2.alpah_deg: unknown key (known keys here: alpha_deg, l_m, leader, scheme, yaw_deg, z_m)",
    ),
    (
        "id not a number",
        _doc({1: LEAD, "two": A}),
        "helicopters.two: helicopters are keyed by their system id (an integer)",
    ),
]


@pytest.mark.parametrize(("case", "doc", "message"), CASES, ids=[c[0] for c in CASES])
def test_bad_formation_file_gives_its_message(tmp_path, case, doc, message):
    path = tmp_path / "f.yaml"
    path.write_text(yaml.safe_dump(doc))
    # The scenario's helicopters: the file's own ids (all of them need a role).
    ids = (
        IDS
        if case in ("unknown sysid", "a helicopter without a role")
        else tuple(k for k in doc["helicopters"] if isinstance(k, int))
    )
    with pytest.raises(ConfigError) as info:
        load_formation(path, ids)
    assert str(info.value) == f"{path}: {message}"
