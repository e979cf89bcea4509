"""The string-stability benchmark's shapes are valid scenarios with the rows they claim."""

from __future__ import annotations

import pytest

from benchmarks.string_stability import scenario
from companion.config.scenario import parse_scenario
from groundstation.formation import formation_of
from groundstation.rows import depths


@pytest.mark.parametrize(
    ("name", "rows"),
    [
        ("v9", {0: 1, 1: 2, 2: 2, 3: 2, 4: 2}),  # two arms of four behind the leader
        ("line6", {r: 1 for r in range(6)}),  # one behind the other
        ("mesh12", {0: 1, 1: 2, 2: 3, 3: 4, 4: 2}),  # rows of 1, 2, 3, 4 and the 2 left over
    ],
)
def test_shapes_parse_and_have_their_rows(tmp_path, name, rows):
    sc = parse_scenario(scenario(name, "horizon", 18.0), tmp_path / f"{name}.yaml")
    assert sc.controller.leader_forecast == "horizon"
    assert sc.path.corner_radius_m == 10.0 and sc.path.speed_mps == 2.0  # the tight turn
    d = depths(formation_of(sc).roles)
    counts: dict[int, int] = {}
    for r in d.values():
        counts[r] = counts.get(r, 0) + 1
    assert counts == rows


def test_an_unknown_shape_is_one_clear_message():
    with pytest.raises(SystemExit, match="unknown shape 'star5'"):
        scenario("star5", "horizon", 18.0)
