"""Reconfiguration plans, generated formations, schedules, start separation and breaches (no flight)."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from support.flight import write_scenario

from companion.config.loader import CONFIG_DIR, ConfigError
from companion.config.scenario import load_scenario
from companion.config.statelog import StateLog
from groundstation.analysis import print_table, summarize
from groundstation.formation import (
    SHAPES,
    generate_formation,
    load_formation,
    parse_formation,
    slot_positions,
    start_positions,
)
from groundstation.planning import (
    _assign_exact,
    _assign_greedy,
    assign,
    plan,
    plan_schedule,
    sweep,
    switch_roles,
    timed_roles_document,
)

ROOT = Path(__file__).resolve().parents[2]
GCS = [sys.executable, "-m", "groundstation.cli"]
IDS = (1, 2, 3, 4, 5, 6)


def _f(name: str):
    return load_formation(CONFIG_DIR / "formations" / f"{name}.yaml", IDS)


def _direct_closest(old, new, duration=10.0) -> float:
    from groundstation.formation import measure

    start = {s: measure(r, s, slot_positions(old)) for s, r in new.roles.items()}
    return sweep(new, start, {s: r.desired for s, r in new.roles.items()}, duration)[0]


CASES = [
    # (from, to): each straight change brings two helicopters together.
    ("v6", "v6_swapped"),  # the arms of a V swap sides: 2 and 3 meet behind the leader
    ("triangle6", "line6_mixed"),  # the triangle into a line in another order: 3 through the second row
    ("line6", "line6_reversed"),  # a line reversing: half turns about new leaders
]


@pytest.mark.parametrize(("old", "new"), CASES)
@pytest.mark.parametrize("keep_order", [False, True])
def test_changes_that_collide_straight_get_a_safe_plan(old, new, keep_order):
    a, b = _f(old), _f(new)
    assert _direct_closest(a, b) < b.min_separation_m  # the case needs a plan
    p = plan(a, b, 10.0, keep_order=keep_order)
    assert p.kind != "direct"
    assert p.closest_m >= b.min_separation_m
    assert ("reassigned" in p.kind) is (not keep_order) or p.kind == "height layers"
    if keep_order:  # every helicopter to the file's slot: the roles are the file's
        assert p.target.roles == b.roles and p.layers_m
    # The plan's own claim, checked by sweeping its stages again one by one.
    start = {s: r.desired for s, r in switch_roles(a, p).items()}
    from groundstation.formation import measure

    current = {s: measure(r, s, slot_positions(a)) for s, r in p.target.roles.items()}
    current.update(start)
    for st in p.stages:
        end = {s: r.desired for s, r in st.roles.items()}
        assert sweep(p.target, current, end, st.duration_s)[0] >= b.min_separation_m - 1e-9
        current = end
    # Where it ends is the new formation's geometry, whoever flies which slot.
    ends = sorted(map(tuple, np.round(list(slot_positions(p.target).values()), 9)))
    assert ends == sorted(map(tuple, np.round(list(slot_positions(b).values()), 9)))


def test_a_safe_straight_change_stays_direct():
    p = plan(_f("triangle6"), _f("line6"), 10.0)
    assert p.kind == "direct" and p.closest_m >= 2.0 and len(p.stages) == 1


def test_plan_says_what_it_chose():
    text = plan(_f("v6"), _f("v6_swapped"), 10.0, keep_order=True).describe()
    assert text.startswith("plan: height layers; height layers: ")
    assert "closest pass 3.00 m" in text and "minimum 2 m" in text


def test_cli_plans_from_a_file_without_a_flight():
    rc = subprocess.run(
        [
            *GCS,
            "reconfigure",
            "configs/formations/line6_mixed.yaml",
            "--from",
            "configs/formations/triangle6.yaml",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert rc.returncode == 0, rc.stderr
    assert "plan: reassigned" in rc.stdout and "swept: direct 0.19 m, reassigned 3.90 m" in rc.stdout


def test_assignment_is_the_least_total_cost():
    """Reference: every permutation (brute force); the exact search and
    scipy's linear_sum_assignment must reach the same total (to 1e-9,
    sums of a few squares), the greedy one never less."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 7):
        cost = rng.uniform(0, 100, (n, n))
        best = min(sum(cost[r, c] for r, c in enumerate(p)) for p in itertools.permutations(range(n)))
        for solve in (_assign_exact, assign):
            cols = solve(cost)
            assert sorted(cols) == list(range(n))
            assert sum(cost[r, c] for r, c in enumerate(cols)) == pytest.approx(best, abs=1e-9)
        assert sum(cost[r, c] for r, c in enumerate(_assign_greedy(cost))) >= best - 1e-9


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("n", [2, 6, 48])
def test_generated_formations_are_valid_and_start_near_their_slots(shape, n):
    doc = generate_formation(shape, n, 4.0)
    f = parse_formation(doc, "gen", tuple(range(1, n + 1)))  # the loader's own validation
    slots = slot_positions(f)
    starts = start_positions(f)
    pts = np.array([[v["north_m"], v["east_m"], v["down_m"]] for v in starts])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n) * 1e9
    assert d.min() >= f.min_separation_m
    for v in starts:  # near: within the pattern's 0.6 m across and 0.3 m up or down (+ rounding)
        off = np.array([v["north_m"], v["east_m"], v["down_m"] + 10.0]) - slots[v["sysid"]]
        assert np.hypot(off[0], off[1]) <= 0.6 + 1e-3 and abs(off[2]) <= 0.3 + 1e-3


def test_formation_new_writes_a_file_and_the_vehicles(tmp_path):
    out = tmp_path / "tri.yaml"
    rc = subprocess.run(
        [*GCS, "formation", "new", "--shape", "triangle", "--n", "10", "--spacing", "4", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert rc.returncode == 0, rc.stderr
    f = load_formation(out, tuple(range(1, 11)))
    assert f.min_separation_m == 2.0 and len(f.roles) == 10
    vehicles = yaml.safe_load(rc.stdout.split("\n", 2)[2])["vehicles"]
    scenario = write_scenario(tmp_path / "sc.yaml", vehicles, formation=str(out))
    assert load_scenario(scenario).sysids == tuple(range(1, 11))  # starts pass the separation check
    bad = subprocess.run(
        [*GCS, "formation", "new", "--shape", "line", "--n", "3", "--spacing", "4", "--min-separation", "5"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "closer than min_separation_m = 5" in bad.stderr
    assert "Traceback" not in bad.stderr


def _two(tmp_path, second: dict, **extra) -> Path:
    formation = {
        "schema": "heliform/formation/1",
        "name": "pair",
        "min_separation_m": 2.0,
        "helicopters": {1: {"role": "leader"}, 2: {"scheme": "l-alpha", "leader": 1, "l_m": 4, "alpha_deg": 180}},
    }
    vehicles = [{"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0}, {"sysid": 2, **second}]
    return write_scenario(tmp_path / "sc.yaml", vehicles, formation=formation, **extra)


def test_starts_closer_than_the_limit_are_refused(tmp_path):
    path = _two(tmp_path, {"north_m": 0.0, "east_m": 0.0, "down_m": -10.0})
    with pytest.raises(ConfigError, match=r"vehicles\[1\]: helicopter 2 starts 0.00 m from helicopter 1, closer than"):
        load_scenario(path)
    rc = subprocess.run([*GCS, "fly", str(path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert rc.returncode == 2 and "closer than the formation's min_separation_m = 2" in rc.stderr
    assert "Traceback" not in rc.stderr and rc.stderr.count("\n") == 1


def test_schedule_entries_are_validated(tmp_path):
    (tmp_path / "f.yaml").write_text(
        yaml.safe_dump(
            {
                "schema": "heliform/formation/1",
                "min_separation_m": 2.0,
                "helicopters": {
                    1: {"role": "leader"},
                    2: {"scheme": "l-alpha", "leader": 1, "l_m": 4, "alpha_deg": 90},
                },
            }
        )
    )
    start = {"north_m": -4.0, "east_m": 0.0, "down_m": -10.0}
    ok = load_scenario(_two(tmp_path, start, schedule=[{"at_s": 2, "formation": "f.yaml", "transition_s": 3}]))
    assert ok.schedule[0].at_s == 2 and ok.schedule[0].transition_s == 3 and not ok.schedule[0].keep_order
    bad = [{"at_s": 2, "formation": "f.yaml", "transition_s": 5}, {"at_s": 4, "formation": "f.yaml"}]
    with pytest.raises(ConfigError, match=r"schedule\[1\].at_s: 4 s is before the previous change ends \(2 \+ 5 s\)"):
        load_scenario(_two(tmp_path, start, schedule=bad))
    with pytest.raises(ConfigError, match=r"schedule\[0\].formation: .*nope.yaml: no such file"):
        load_scenario(_two(tmp_path, start, schedule=[{"at_s": 1, "formation": "nope.yaml"}]))
    # Planned: a 90 deg swing of one follower, direct, as timed roles.
    from groundstation.formation import formation_of

    sc = load_scenario(_two(tmp_path, start, schedule=[{"at_s": 2, "formation": "f.yaml", "transition_s": 3}]))
    changes = plan_schedule(sc, formation_of(sc))
    doc = timed_roles_document(changes)
    assert [e["t_s"] for e in doc["2"]] == [2.0] and doc["2"][0]["transition_s"] == 3.0
    assert doc["2"][0]["desired"][1] == pytest.approx(math.pi / 2, abs=1e-12)


def test_a_breach_is_found_and_flagged(tmp_path):
    """A state log with the two helicopters 1.5 m apart from 1.0 to 1.5 s
    (limit 2 m): one breach, that span, that pair, and the table says it."""
    sc = load_scenario(_two(tmp_path, {"north_m": -4.0, "east_m": 0.0, "down_m": -10.0}))
    from groundstation.formation import formation_of

    log = StateLog(tmp_path / "states.bin", (1, 2), {})
    for k in range(300):
        t = k * 0.01
        x1, x2 = np.zeros(12), np.zeros(12)
        x2[0] = -1.5 if 1.0 <= t <= 1.5 else -4.0
        log.write(t, [(x1, np.zeros(4)), (x2, np.zeros(4))])
    log.close()
    s = summarize(tmp_path, sc, formation_of(sc), 1, 1.0)
    assert s["breach"] and len(s["breaches"]) == 1
    b = s["breaches"][0]
    assert (b["from_s"], b["to_s"], b["pair"], b["distance_m"]) == (1.0, 1.5, [1, 2], 1.5)
    s.update(scenario_name="t", simulated_s=3.0, wall_s=1.0, sim_to_wall=3.0, clock="lockstep")
    assert "BREACH: helicopters 1 and 2 1.50 m apart at t = 1.00 s" in print_table(s)
