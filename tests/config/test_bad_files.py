"""Bad scenario files, and bad files of every kind at the command line.

Parameter and formation files have their tables in test_params.py and
test_formation_files.py; here are the scenario files (each one change away
from the shipped two-helicopter scenario), the files a scenario names, and
the console entry points: one line on stderr naming the file and the key,
exit code 2, no traceback (STYLE.md, item 10).
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from companion.config.loader import CONFIG_DIR, ConfigError
from companion.config.scenario import load_scenario
from companion.core.design import ControllerConfig
from groundstation.formation import formation_of

ROOT = Path(__file__).resolve().parents[2]
HELI = CONFIG_DIR / "ikarus_eco.yaml"

# The shipped two-helicopter scenario, with its parameter file by absolute
# path (the copy lives in tmp_path) and a gust to get wrong.
BASE = yaml.safe_load((CONFIG_DIR / "two_helicopters.yaml").read_text())
BASE["helicopter"] = str(HELI)
BASE["wind"] = {"gust": {"start_s": 20, "end_s": 30, "force_n": [0.0, 1.0, 0.0]}}
FORMATION = BASE["formation"]

_DELETE = object()


def _with(changes: dict[tuple, object], base: dict | None = None) -> dict:
    """A deep copy of ``base`` (BASE) with each key path set (or deleted)."""
    data = yaml.safe_load(yaml.safe_dump(BASE if base is None else base))
    for path, value in changes.items():
        node = data
        for key in path[:-1]:
            node = node[key]
        if value is _DELETE:
            del node[path[-1]]
        else:
            node[path[-1]] = value
    return data


def _write(path: Path, doc: object) -> Path:
    path.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc))
    return path


TOP_KEYS = (
    "autopilot, campaign, control_rate_hz, controller, duration_s, fleet, formation, ground_down_m, group_leader, "
    "helicopter, home, name, output, path, schedule, schema, seed, uncertainty, vehicles, wind"
)
CONTROLLER_KEYS = ", ".join(sorted(f.name for f in dataclasses.fields(ControllerConfig)))

UNPARSABLE = "schema: heliform/scenario/1\npath:\n  waypoints_m: [[0, 0, -10], [60, 0, -10]\n  speed_mps: 1.0\n"
UNPARSABLE_MESSAGE = "not valid YAML (line 4, column 3): expected ',' or ']', but got '<scalar>'"
HUGE = _with({("duration_s",): 10**400})
HUGE_MESSAGE = "duration_s: must be finite, got an integer of 1329 bits"

# (case, document or raw text, exact message after "<scenario file>: "; <dir> is the file's folder)
CASES = [
    ("unparsable YAML", UNPARSABLE, UNPARSABLE_MESSAGE),
    ("empty file", "", "top level: must be a mapping of keys to values, got nothing (null)"),
    ("a list at the top", [BASE], "top level: must be a mapping of keys to values, got a list of 1"),
    (
        "wrong schema",
        _with({("schema",): "heliform/scenario/2"}),
        "schema: must be one of heliform/scenario/1; got 'heliform/scenario/2'",
    ),
    (
        "unknown key",
        _with({("durration_s",): 60}),
        f"durration_s: unknown key (known keys here: {TOP_KEYS})",
    ),
    ("duration missing", _with({("duration_s",): _DELETE}), "duration_s: missing required key"),
    ("duration a string", _with({("duration_s",): "60 s"}), "duration_s: must be a number, got a string ('60 s')"),
    ("duration a boolean", _with({("duration_s",): True}), "duration_s: must be a number, got a boolean (True)"),
    ("duration nan", _with({("duration_s",): math.nan}), "duration_s: must be finite, got nan"),
    ("duration inf", _with({("duration_s",): math.inf}), "duration_s: must be finite, got inf"),
    # An integer literal too large for a float was an OverflowError traceback.
    ("duration 1e400", HUGE, HUGE_MESSAGE),
    ("duration negative", _with({("duration_s",): -60}), "duration_s: must be > 0, got -60"),
    ("duration zero", _with({("duration_s",): 0}), "duration_s: must be > 0, got 0"),
    (
        "sysid twice",
        _with({("vehicles", 1, "sysid"): 1}),
        "vehicles[1].sysid: system id 1 appears twice",
    ),
    ("sysid 0", _with({("vehicles", 0, "sysid"): 0}), "vehicles[0].sysid: must be >= 1, got 0"),
    ("sysid 251", _with({("vehicles", 1, "sysid"): 251}), "vehicles[1].sysid: must be <= 250, got 251"),
    ("sysid 255 (the GCS)", _with({("vehicles", 1, "sysid"): 255}), "vehicles[1].sysid: must be <= 250, got 255"),
    (
        "sysid a string",
        _with({("vehicles", 1, "sysid"): "2"}),
        "vehicles[1].sysid: must be an integer, got a string ('2')",
    ),
    (
        "no start position",
        _with({("vehicles", 1, "north_m"): _DELETE}),
        "vehicles[1].north_m: missing required key",
    ),
    (
        "start position as a list",
        _with({("vehicles", 1, "position_m"): [-3.2, 0.7]}),
        "vehicles[1].position_m: unknown key (known keys here: down_m, east_m, north_m, start, sysid, yaw_deg)",
    ),
    (
        "air start underground",
        _with({("vehicles", 0, "down_m"): 0.5}),
        "vehicles[0].down_m: an air start must be above the ground (down_m < 0)",
    ),
    ("no vehicles", _with({("vehicles",): []}), "vehicles: must be a non-empty list of vehicles"),
    (
        "leader not a vehicle",
        _with({("group_leader",): 3}),
        "group_leader: system id 3 is not one of the vehicles",
    ),
    (
        "no waypoints",
        _with({("path", "waypoints_m"): []}),
        "path.waypoints_m: must be a list of [north, east, down] points",
    ),
    ("waypoints missing", _with({("path", "waypoints_m"): _DELETE}), "path.waypoints_m: missing required key"),
    (
        "waypoint of two",
        _with({("path", "waypoints_m"): [[0, 0, -10], [60, 0]]}),
        "path.waypoints_m: point 1 must be [north, east, down] in m, got a list of 2",
    ),
    (
        "waypoint not finite",
        _with({("path", "waypoints_m"): [[0, 0, -10], [60, math.inf, -10]]}),
        "path.waypoints_m: point 1 must be [north, east, down] in m, finite numbers; got [60, inf, -10]",
    ),
    ("negative speed", _with({("path", "speed_mps"): -1.0}), "path.speed_mps: must be > 0, got -1"),
    (
        "gust inverted",
        _with({("wind", "gust", "start_s"): 30, ("wind", "gust", "end_s"): 20}),
        "wind.gust.end_s: end_s (20) must be after start_s (30)",
    ),
    (
        "gust force of two",
        _with({("wind", "gust", "force_n"): [0.0, 1.0]}),
        "wind.gust.force_n: must be a list of 3 numbers, got a list of 2",
    ),
    # The simulator used to leave an unknown target out without a word.
    (
        "gust on a stranger",
        _with({("wind", "gust", "targets"): [2, 7]}),
        "wind.gust.targets: system id 7 is not one of the vehicles",
    ),
    (
        "helicopter file missing",
        _with({("helicopter",): "ikarus_eko.yaml"}),
        "helicopter: <dir>/ikarus_eko.yaml: no such file",
    ),
    (
        "formation file missing",
        _with({("formation",): "formations/pair.yaml"}),
        "formation: <dir>/formations/pair.yaml: no such file",
    ),
    (
        "formation a number",
        _with({("formation",): 6}),
        "formation: must be a formation file name or a formation mapping",
    ),
    # The list of known keys used to be empty here.
    (
        "controller typo",
        _with({("controller",): {"zetta": 50.0}}),
        f"controller.zetta: unknown key (known keys here: {CONTROLLER_KEYS})",
    ),
    (
        "controller value",
        _with({("controller",): {"q_yaw": 1.0, "zeta": 0.0}}),
        "controller.zeta: must be a finite number > 0 (got 0.0)",
    ),
]


def test_the_base_of_the_table_is_a_valid_scenario(tmp_path):
    """Each case is one change away from this: it fails for that change alone."""
    s = load_scenario(_write(tmp_path / "scenario.yaml", BASE))
    assert s.sysids == (1, 2) and s.gust is not None
    assert formation_of(s).leader == 1


@pytest.mark.parametrize(("case", "doc", "message"), CASES, ids=[c[0] for c in CASES])
def test_bad_scenario_file_gives_one_clear_message(tmp_path, case, doc, message):
    path = _write(tmp_path / "scenario.yaml", doc)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: " + message.replace("<dir>", str(tmp_path))


# Files a valid scenario names: the message names the file at fault, which is
# not the scenario. Checked as `heliform-gcs fly` does, the formation with it.
# (case, scenario changes, {file name: document}, file at fault, exact message after "<file at fault>: ")
BAD_HELI = _with({("mass_kg",): 0.0}, yaml.safe_load(HELI.read_text()))
SELF_LEAD = _with({("helicopters", 2, "leader"): 2}, FORMATION)
REFERENCED = [
    (
        "parameter file invalid",
        {("helicopter",): "heli.yaml"},
        {"heli.yaml": BAD_HELI},
        "heli.yaml",
        "mass_kg: must be a finite number > 0 (got 0.0)",
    ),
    (
        "parameter file is a scenario",
        {("helicopter",): str(CONFIG_DIR / "two_helicopters.yaml")},
        {},
        str(CONFIG_DIR / "two_helicopters.yaml"),
        "schema: must be one of heliform/heli-params/1; got 'heliform/scenario/1'",
    ),
    (
        "formation file invalid",
        {("formation",): "formations/pair.yaml"},
        {"formations/pair.yaml": SELF_LEAD},
        "formations/pair.yaml",
        "helicopters.2.leader: helicopter 2 cannot lead itself",
    ),
    (
        "formation file for other helicopters",
        {("formation",): "pair.yaml"},
        {"pair.yaml": _with({("helicopters", 3): {"role": "leader"}, ("helicopters", 1): _DELETE}, FORMATION)},
        "pair.yaml",
        "helicopters.3: system id 3 is not a helicopter of the scenario ([1, 2])",
    ),
    (
        "formation file unparsable",
        {("formation",): "pair.yaml"},
        {"pair.yaml": "schema: heliform/formation/1\nhelicopters: {1: {role: leader}\n"},
        "pair.yaml",
        "not valid YAML (line 3, column 1): expected ',' or '}', but got '<stream end>'",
    ),
    (
        "inline formation invalid",
        {("formation",): SELF_LEAD},
        {},
        "scenario.yaml (formation)",
        "helicopters.2.leader: helicopter 2 cannot lead itself",
    ),
    (
        "no formation",
        {("formation",): _DELETE},
        {},
        "scenario.yaml",
        "formation: the scenario has no formation",
    ),
]


@pytest.mark.parametrize(("case", "changes", "files", "fault", "message"), REFERENCED, ids=[c[0] for c in REFERENCED])
def test_bad_file_named_by_a_scenario_is_named_in_the_message(tmp_path, case, changes, files, fault, message):
    for name, doc in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        _write(tmp_path / name, doc)
    path = _write(tmp_path / "scenario.yaml", _with(changes))
    with pytest.raises(ConfigError) as info:
        formation_of(load_scenario(path))
    assert str(info.value) == f"{tmp_path / fault}: {message}"


# ------------------------------------------------------- the command line

GCS = [sys.executable, "-m", "groundstation.cli"]
SITL = [sys.executable, "-m", "sim_backend.cli"]
COMPANION = [sys.executable, "-m", "companion.cli"]


@pytest.fixture
def bad(tmp_path) -> dict[str, Path]:
    """One bad file of each kind, and the scenarios that name them."""
    (tmp_path / "formations").mkdir()
    flight = tmp_path / "flight"
    flight.mkdir()
    # A flight's file with no formation yet: reconfigure validates the new
    # one before it sends anything (no companion listens on these ports).
    (flight / "flight.json").write_text(json.dumps({"companions": {"1": "127.0.0.1:9", "2": "127.0.0.1:9"}}))
    return {
        "dir": tmp_path,
        "flight": flight,
        "scenario": _write(tmp_path / "scenario.yaml", _with({("vehicles", 1, "sysid"): 255})),
        "unparsable": _write(tmp_path / "unparsable.yaml", UNPARSABLE),
        "huge": _write(tmp_path / "huge.yaml", HUGE),
        "heli": _write(tmp_path / "heli.yaml", BAD_HELI),
        "with_heli": _write(tmp_path / "with_heli.yaml", _with({("helicopter",): "heli.yaml"})),
        "formation": _write(tmp_path / "formations" / "pair.yaml", SELF_LEAD),
        "with_formation": _write(tmp_path / "with_formation.yaml", _with({("formation",): "formations/pair.yaml"})),
    }


SCENARIO_MESSAGE = "{scenario}: vehicles[1].sysid: must be <= 250, got 255"
HELI_MESSAGE = "{heli}: mass_kg: must be a finite number > 0 (got 0.0)"
FORMATION_MESSAGE = "{formation}: helicopters.2.leader: helicopter 2 cannot lead itself"
FLY = [*GCS, "fly", "--out", "{dir}/out", "--no-progress", "--duration", "0.1"]
# --duration: if a bad file were accepted, the process ends soon and the test fails on its exit code.
CLI_CASES = [
    ("gcs fly, scenario", [*FLY, "{scenario}"], "heliform-gcs", SCENARIO_MESSAGE),
    ("sitl, scenario", [*SITL, "{scenario}", "--duration", "0.1"], "heliform-sitl", SCENARIO_MESSAGE),
    (
        "companion, scenario",
        [*COMPANION, "--sysid", "1", "--config", "{scenario}"],
        "heliform-companion",
        SCENARIO_MESSAGE,
    ),
    (
        "sitl, unparsable scenario",
        [*SITL, "{unparsable}", "--duration", "0.1"],
        "heliform-sitl",
        "{unparsable}: " + UNPARSABLE_MESSAGE,
    ),
    # Was an OverflowError traceback.
    ("gcs fly, integer too large", [*FLY, "{huge}"], "heliform-gcs", "{huge}: " + HUGE_MESSAGE),
    ("gcs fly, parameter file", [*FLY, "{with_heli}"], "heliform-gcs", HELI_MESSAGE),
    ("sitl, parameter file", [*SITL, "{with_heli}", "--duration", "0.1"], "heliform-sitl", HELI_MESSAGE),
    ("gcs fly, formation file", [*FLY, "{with_formation}"], "heliform-gcs", FORMATION_MESSAGE),
    (
        "gcs reconfigure, formation file",
        [*GCS, "reconfigure", "{formation}", "--flight", "{flight}"],
        "heliform-gcs",
        FORMATION_MESSAGE,
    ),
]


@pytest.mark.parametrize(("case", "argv", "prog", "message"), CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_entry_point_rejects_a_bad_file_in_one_line(bad, case, argv, prog, message):
    res = subprocess.run([a.format(**bad) for a in argv], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in res.stdout + res.stderr
    assert (res.returncode, res.stderr, res.stdout) == (2, f"{prog}: {message.format(**bad)}\n", "")
    # Validated before anything flies: not even a run folder.
    assert not (bad["dir"] / "out").exists()
