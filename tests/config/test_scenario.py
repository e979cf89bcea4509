"""A scenario with some of its keys changed, as --ideal and the benchmark report write it."""

from __future__ import annotations

import dataclasses

from companion.config.scenario import DEFAULT_SCENARIO, load_scenario, scenario_with


def test_a_scenario_with_other_keys_changes_only_those(tmp_path):
    """The default scenario with its fleet and controller replaced (an older
    tree's defaults, which the benchmark report flies): only those keys
    differ, and the file loads from any folder."""
    keys = {"fleet": "ideal", "controller": {"k_max": 3, "terminal_scale": 0.1, "leader_forecast": "constant_velocity"}}
    ours = load_scenario(DEFAULT_SCENARIO)
    theirs = scenario_with(ours, keys, tmp_path / "before" / "scenario.yaml")
    assert theirs.file == str(tmp_path / "before" / "scenario.yaml")
    assert ours.fleet.realism and not theirs.fleet.realism
    assert (theirs.controller.k_max, theirs.controller.terminal_scale) == (3, 0.1)
    assert theirs.controller.leader_forecast == "constant_velocity"
    # Everything else as the default scenario has it: the helicopter, the
    # formation, the vehicles, the path, the wind, the rest of the controller.
    # The formation's file is named by its absolute path there.
    changed = {"fleet", "controller", "file", "formation"}
    for f in dataclasses.fields(ours):
        if f.name not in changed:
            assert getattr(theirs, f.name) == getattr(ours, f.name), f.name
    assert theirs.formation == str((DEFAULT_SCENARIO.parent / ours.formation).resolve())
    assert dataclasses.replace(theirs.controller, k_max=4, terminal_scale=1.0, leader_forecast="horizon") == (
        ours.controller
    )
