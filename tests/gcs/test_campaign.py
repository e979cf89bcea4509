"""``heliform-gcs campaign``: seeded flights side by side, rows that resume,
a failed flight as a row, the same flights on a dask cluster."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support.flight import write_scenario

from companion.config.loader import ConfigError
from companion.config.scenario import load_scenario
from groundstation.campaign import (
    Campaign,
    CampaignError,
    FlightSpec,
    dask_client,
    flight_files,
    fly_one,
    parse_seeds,
    start_offsets,
)

ROOT = Path(__file__).resolve().parents[2]
GCS = [sys.executable, "-m", "groundstation.cli"]
PAIR = [
    {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
    {"sysid": 2, "north_m": -3.2, "east_m": 0.7, "down_m": -10.3, "yaw_deg": 20},
]
FORMATION = {
    "schema": "heliform/formation/1",
    "name": "pair",
    "min_separation_m": 2.0,
    "helicopters": {1: {"role": "leader"}, 2: {"scheme": "l-alpha", "leader": 1, "l_m": 4.0, "alpha_deg": 180}},
}
BOUNDS = {"start_offset_m": 0.3, "start_yaw_deg": 5.0, "settle_s": 1.0}
DURATION = 2.0  # simulated seconds per flight: the tests count rows and check numbers' kinds, not convergence


def _scenario(tmp_path: Path, **extra) -> Path:
    return write_scenario(
        tmp_path / "pair.yaml",
        PAIR,
        waypoints=((0, 0, -10), (60, 0, -10)),
        duration=20.0,
        formation=FORMATION,
        campaign=BOUNDS,
        **extra,
    )


@pytest.mark.parametrize(
    ("text", "seeds"),
    [("1-4", [1, 2, 3, 4]), ("7", [7]), ("1,5,3-4,5", [1, 5, 3, 4]), (" 0 - 1 ", [0, 1])],
)
def test_seed_lists(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["", "a-3", "5-2", "-1", "1-"])
def test_bad_seed_lists_say_what(text):
    with pytest.raises(CampaignError, match=r"^--seeds "):
        parse_seeds(text)


def test_start_offsets_stay_in_their_bounds_and_follow_the_seed(tmp_path):
    scenario = load_scenario(_scenario(tmp_path))
    a, b, again = start_offsets(scenario, 3), start_offsets(scenario, 4), start_offsets(scenario, 3)
    assert a == again and a != b
    for offsets in (start_offsets(scenario, s) for s in range(50)):
        for dn, de, dd, dy in offsets.values():
            assert max(abs(dn), abs(de), abs(dd)) <= BOUNDS["start_offset_m"]
            assert abs(dy) <= BOUNDS["start_yaw_deg"]
    # The flown scenario is the file's with exactly those offsets, and its seed.
    files, largest = flight_files(scenario, 3)
    flown = json.loads(files["scenario.yaml"].split("\n", 1)[1])
    assert flown["seed"] == 3
    for raw, spec in zip(flown["vehicles"], scenario.vehicles, strict=True):
        dn, de, dd, dy = a[spec.sysid]
        assert (raw["north_m"], raw["east_m"], raw["down_m"], raw["yaw_deg"]) == (
            spec.north_m + dn,
            spec.east_m + de,
            spec.down_m + dd,
            spec.yaw_deg + dy,
        )
    assert largest == max(math.sqrt(dn * dn + de * de + dd * dd) for dn, de, dd, _ in a.values())


def test_without_bounds_the_starts_are_the_files(tmp_path):
    path = write_scenario(tmp_path / "plain.yaml", PAIR, duration=20.0, formation=FORMATION)
    scenario = load_scenario(path)
    assert scenario.campaign.start_offset_m == 0.0 and scenario.campaign.settle_for(20.0) == 10.0
    flown = json.loads(flight_files(scenario, 9)[0]["scenario.yaml"].split("\n", 1)[1])
    assert [(v["north_m"], v["east_m"], v["down_m"]) for v in flown["vehicles"]] == [
        (v["north_m"], v["east_m"], v["down_m"]) for v in PAIR
    ]


@pytest.mark.parametrize(
    ("bounds", "message"),
    [
        ({"start_offset_m": -1}, "campaign.start_offset_m: must be >= 0"),
        ({"start_offset_m": 10.5}, "campaign.start_offset_m: must be <= 10"),
        ({"settle_s": 25}, "campaign.settle_s: must be before the end of the flight"),
        ({"start_jaw_deg": 3}, "start_jaw_deg"),
    ],
)
def test_bad_bounds_name_their_key(tmp_path, bounds, message):
    path = write_scenario(tmp_path / "bad.yaml", PAIR, duration=20.0, formation=FORMATION, campaign=bounds)
    with pytest.raises(ConfigError, match=message):
        load_scenario(path)


def test_an_offset_that_could_reach_the_ground_is_refused(tmp_path):
    low = [{**PAIR[0], "down_m": -0.4}, PAIR[1]]
    path = write_scenario(tmp_path / "low.yaml", low, duration=20.0, campaign={"start_offset_m": 0.5})
    with pytest.raises(ConfigError, match=r"campaign\.start_offset_m: vehicle 1 at down_m -0\.4 could start"):
        load_scenario(path)


def test_a_flight_that_fails_is_a_row_that_says_why(tmp_path):
    """A scenario whose flight cannot start (its helicopter file is not
    there): fly_one returns a failed row with fly's own message; nothing raises."""
    spec = FlightSpec(
        seed=5,
        out_dir=str(tmp_path / "seed-5"),
        files={"scenario.yaml": "# a campaign flight\n" + json.dumps({"schema": "heliform/scenario/1"})},
        settle_s=1.0,
        gust_s=None,
        leader=1,
        sysids=(1, 2),
        duration=DURATION,
    )
    row = fly_one(spec)
    assert row["seed"] == 5 and row["status"] == "failed"
    assert row["failure"].startswith("heliform-gcs fly exited with code 2: heliform-gcs: ")
    assert "name" in row["failure"]  # the scenario's first missing key, as fly names it


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]


def test_two_flights_side_by_side_then_resume_flies_nothing(tmp_path):
    """Two seeds with --jobs 2 (two whole SITL flights at once, their port
    blocks apart): two ok rows with every number a row promises, in JSON
    Lines and CSV; then the same command with a cut-off line appended (a
    campaign killed mid-write) flies nothing and keeps both rows."""
    scenario = _scenario(tmp_path)
    out = tmp_path / "campaign"
    cmd = [*GCS, "campaign", str(scenario), "--seeds", "1-2", "--jobs", "2", "--duration", str(DURATION)]
    cmd += ["--out", str(out), "--no-progress"]
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    rows = _rows(out)
    assert sorted(r["seed"] for r in rows) == [1, 2]
    for r in rows:
        assert r["status"] == "ok", r
        assert r["failure"] is None and r["failures"] == 0 and r["holds"] == 0
        assert r["simulated_s"] == pytest.approx(DURATION, abs=0.02)
        # Every number there, and of its kind: errors in metres, the closest
        # approach above the formation's minimum (slots 4 m apart, starts
        # within 0.3 m of the file's).
        assert 0 < r["rms_m"] <= r["max_m"] < 4.0
        assert r["followers"]["2"]["rms_m"] == r["rms_m"]
        assert r["min_distance_m"] > r["min_separation_m"] == 2.0
        assert 0 < r["start_offset_max_m"] <= 0.3 * math.sqrt(3)
        assert r["wall_s"] > 0
    assert rows[0]["base_port"] != rows[1]["base_port"]
    assert rows[0]["rms_m"] != rows[1]["rms_m"]  # the seeds drew different flights
    with (out / "rows.csv").open() as f:
        table = list(csv.DictReader(f))
    assert [int(t["seed"]) for t in table] == [1, 2]
    assert float(table[0]["rms_m.2"]) == pytest.approx(min(rows, key=lambda r: r["seed"])["rms_m"], rel=1e-12)
    stats = json.loads((out / "summary.json").read_text())
    assert stats["ok"] == 2 and stats["quantities"]["rms_m"]["n"] == 2
    assert stats["quantities"]["rms_m"]["max"] == max(r["rms_m"] for r in rows)
    assert stats["quantities"]["rms_m.2"]["median"] == pytest.approx(np.median([r["rms_m"] for r in rows]), rel=1e-12)
    assert "RMS error after settling" in res.stdout
    # Its wall time: one session of two flights, in the table too.
    (session,) = [json.loads(line) for line in (out / "sessions.jsonl").read_text().splitlines()]
    assert session["flights"] == 2 and session["ran"] == "2 at a time" and session["wall_s"] > 0
    assert stats["wall_s"] == session["wall_s"] and "campaign wall time" in res.stdout
    # A flight's folder flies again on its own: its scenario is complete.
    flown = load_scenario(out / "flights" / "seed-1" / "scenario.yaml")
    assert flown.seed == 1

    before = (out / "rows.jsonl").read_text()
    with (out / "rows.jsonl").open("a") as f:
        f.write('{"seed": 3, "sta')
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "2 already flown, 0 to fly" in res.stdout
    assert len((out / "sessions.jsonl").read_text().splitlines()) == 1  # a session that flew nothing adds none
    assert "1 unreadable line(s) dropped" in res.stdout
    assert (out / "rows.jsonl").read_text() == "".join(
        json.dumps(r) + "\n" for r in sorted(_rows_from(before), key=lambda r: r["seed"])
    )


# What a row says of where and how fast its flight ran, not of what it flew.
WHERE_AND_HOW_FAST = ("wall_s", "sim_to_wall", "base_port", "host", "flight_dir")


def test_two_campaigns_of_the_same_seeds_give_the_same_rows(tmp_path):
    """The same three seeds twice, two flights at a time (who flies beside
    whom, and how fast, differs): in a real fleet (its own clocks, origins
    and noise per vehicle), every row the same but for its wall times and
    ports, and every flight's whole state log the same file."""
    scenario = _scenario(tmp_path, fleet={"nav": "rtk"})
    rows = []
    for k in range(2):
        out = tmp_path / f"campaign{k}"
        cmd = [*GCS, "campaign", str(scenario), "--seeds", "1-3", "--jobs", "2", "--duration", "3"]
        res = subprocess.run([*cmd, "--out", str(out), "--no-progress"], cwd=tmp_path, capture_output=True, text=True)
        assert res.returncode == 0, res.stdout + res.stderr
        rows.append({r["seed"]: r for r in _rows(out)})
    assert sorted(rows[0]) == sorted(rows[1]) == [1, 2, 3]
    for seed, row in rows[0].items():
        assert row["status"] == "ok" and row["rms_m"] > 0, row
        again = rows[1][seed]
        assert {k: v for k, v in row.items() if k not in WHERE_AND_HOW_FAST} == {
            k: v for k, v in again.items() if k not in WHERE_AND_HOW_FAST
        }
        states = [Path(r["flight_dir"], "states.bin").read_bytes() for r in (row, again)]
        assert len(states[0]) > 300 * 33 * 8 and states[0] == states[1]  # 300 steps of t, 2 x (x[12], u[4])
    assert rows[0][1]["rms_m"] != rows[0][2]["rms_m"]  # the seeds drew different flights


def test_ctrl_c_stops_the_flight_in_order_and_writes_no_row(tmp_path):
    """SIGINT to a campaign while its flight flies: exit 130, every process
    of the flight ended (the simulator's and the companions' pids in its
    flight.json), no row for the unfinished flight, so the same command
    flies it again."""
    scenario = _scenario(tmp_path)
    out = tmp_path / "campaign"
    proc = subprocess.Popen(
        [*GCS, "campaign", str(scenario), "--seeds", "1", "--duration", "60", "--out", str(out), "--no-progress"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    info_path = out / "flights" / "seed-1" / "flight.json"
    try:
        # Until the flight flies (its state in flight.json) or the campaign ends.
        while proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                if json.loads(info_path.read_text())["state"] == "flying":
                    break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[0]
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, text
    assert "stopped; 0 of 1 flights have rows; the same command goes on" in text
    assert not (out / "rows.jsonl").exists() or (out / "rows.jsonl").read_text() == ""
    info = json.loads(info_path.read_text())
    assert info["state"] == "over"
    alive = []
    for name, pid in info["pids"].items():  # the ground station, the simulator, each companion
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, 0)
            alive.append(name)
    assert alive == []


def _rows_from(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines()]


def test_a_folder_of_another_campaign_is_refused(tmp_path):
    scenario = load_scenario(_scenario(tmp_path))
    out = tmp_path / "c"
    out.mkdir()
    (out / "campaign.json").write_text(json.dumps({"scenario": "/elsewhere.yaml"}))
    with pytest.raises(CampaignError, match="holds a campaign of another scenario or duration"):
        Campaign(scenario, [1], out, progress=False).run()


try:
    import distributed
except ImportError:  # the campaign extra; the test extra has it, so CI runs the cluster test
    distributed = None


@pytest.mark.skipif(distributed is None, reason="dask.distributed comes with the campaign and test extras")
def test_the_same_flights_on_a_dask_cluster(tmp_path):
    """A local dask cluster (one worker, two threads, in this process): each
    seed is a whole multi-process SITL flight that the worker starts; the
    rows come back to the campaign, which writes them."""
    scenario = load_scenario(_scenario(tmp_path))
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cl:
        campaign = Campaign(
            scenario, [1, 2], tmp_path / "dask", duration=DURATION, scheduler=cl.scheduler_address, progress=False
        )
        assert campaign.run() == 0
    rows = {r["seed"]: r for r in _rows(tmp_path / "dask")}
    assert set(rows) == {1, 2}
    assert all(r["status"] == "ok" and 0 < r["rms_m"] <= r["max_m"] for r in rows.values()), rows
    # The worker flew the scenario the campaign drew for that seed, as a
    # whole flight: the simulator's log and each companion's summary.
    folder = Path(rows[1]["flight_dir"])
    assert (folder / "scenario.yaml").read_text() == flight_files(scenario, 1)[0]["scenario.yaml"]
    assert {"sitl.json", "companion1.json", "companion2.json", "states.bin"} <= {p.name for p in folder.iterdir()}
    assert (tmp_path / "dask" / "rows.csv").exists()


@pytest.mark.skipif(distributed is None, reason="dask.distributed comes with the campaign and test extras")
def test_no_scheduler_there_is_one_clear_message():
    with pytest.raises(CampaignError, match=r"^--scheduler tcp://127.0.0.1:1: no dask scheduler answers there"):
        dask_client("tcp://127.0.0.1:1", timeout="1s")


def test_without_the_extra_the_scheduler_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed: its import fails
    with pytest.raises(CampaignError, match=r"pip install 'heliform\[campaign\]'"):
        dask_client("tcp://127.0.0.1:8786")
