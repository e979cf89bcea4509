"""Scheduled formation changes flown end to end: planned, recorded, reproducible."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from support.flight import free_block, write_scenario

ROOT = Path(__file__).resolve().parents[2]
GCS = [sys.executable, "-m", "groundstation.cli"]
FORMATIONS = ROOT / "configs" / "formations"


def _fly(scenario: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*GCS, "fly", str(scenario), "--out", str(out), "--no-progress", "--base-port", str(free_block())],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )


def _v3(tmp_path: Path, name: str, left: int, right: int) -> str:
    a = {"scheme": "l-alpha", "leader": 1, "l_m": 4.0, "z_m": 0.0}
    doc = {
        "schema": "heliform/formation/1",
        "name": name,
        "min_separation_m": 2.0,
        "helicopters": {1: {"role": "leader"}, left: {**a, "alpha_deg": -135}, right: {**a, "alpha_deg": 135}},
    }
    (tmp_path / f"{name}.yaml").write_text(yaml.safe_dump(doc))
    return f"{name}.yaml"


def test_v_arms_swapping_sides_fly_on_height_layers_the_same_twice(tmp_path):
    """Three in a V swap arms, each helicopter to the file's slot: straight,
    2 and 3 would meet behind the leader; planned, 3 climbs a layer. The
    change is taken at its step from the timed roles: two flights of the
    same scenario write the same state log, byte for byte."""
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -2.8, "east_m": -2.8, "down_m": -10.0},
        {"sysid": 3, "north_m": -2.8, "east_m": 2.8, "down_m": -10.0},
    ]
    scenario = write_scenario(
        tmp_path / "swap.yaml",
        vehicles,
        waypoints=((0, 0, -10), (100, 0, -10)),
        duration=9.0,
        formation=_v3(tmp_path, "v3", 2, 3),
        schedule=[{"at_s": 1.5, "formation": _v3(tmp_path, "v3_swapped", 3, 2), "transition_s": 6, "keep_order": True}],
    )
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        rc = _fly(scenario, out)
        assert rc.returncode == 0, rc.stdout[-2000:] + rc.stderr[-2000:]
        runs.append(out)
    assert (runs[0] / "states.bin").read_bytes() == (runs[1] / "states.bin").read_bytes()
    summary = json.loads((runs[0] / "summary.json").read_text())
    flown = summary["formations"]
    assert [Path(f["formation"]).name for f in flown] == ["v3.yaml", "v3_swapped.yaml"]
    assert flown[1]["from_s"] == 1.5 and flown[1]["plan"]["kind"] == "height layers"
    assert flown[1]["plan"]["layers_m"] and flown[1]["plan"]["closest_m"] >= 2.0
    assert not summary["breach"] and summary["min_distance"]["distance_m"] >= 2.0
    # The record: the roles at the start and the scheduled change, as commands and as an event.
    assert [c["command"] for c in summary["commands"]] == ["assign", "schedule"]
    whats = [e["what"] for e in summary["events"]]
    assert any(w.startswith("scheduled change to v3_swapped.yaml: plan: height layers") for w in whats), whats
    assert summary["formation"].endswith("v3_swapped.yaml")
    assert summary["helicopters"]["2"]["role"] == "l-alpha of 1"
    # The arms did swap: 2 ends right of the leader, 3 left (east of the leader's > 0).
    from companion.config.statelog import read_state_log

    header, rec = read_state_log(runs[0] / "states.bin")
    east = {s: rec[-1, 2 + 16 * k] - rec[-1, 2] for k, s in enumerate(header["sysids"])}
    assert east[2] > 2.0 and east[3] < -2.0, east


def test_triangle_into_a_line_in_another_order_then_reversed(tmp_path):
    """The paper's six: the triangle into the line 1 2 4 5 6 3 (straight,
    3 would fly through the second row: 0.19 m), then that line reversed
    (half turns about new leaders). Both fly with a plan, nobody closer
    than the limit."""
    paper = yaml.safe_load((ROOT / "configs" / "paper_triangle6.yaml").read_text())
    scenario = write_scenario(
        tmp_path / "six.yaml",
        paper["vehicles"],
        waypoints=((0, 0, -10), (100, 0, -10)),
        duration=18.0,
        formation=str(FORMATIONS / "triangle6.yaml"),
        schedule=[
            {"at_s": 2, "formation": str(FORMATIONS / "line6_mixed.yaml"), "transition_s": 7},
            {"at_s": 10, "formation": str(FORMATIONS / "line6_reversed.yaml"), "transition_s": 7},
        ],
    )
    out = tmp_path / "run"
    rc = _fly(scenario, out)
    assert rc.returncode == 0, rc.stdout[-2000:] + rc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    kinds = [f.get("plan", {}).get("kind") for f in summary["formations"]]
    assert kinds[0] is None and all(k is not None and k != "direct" for k in kinds[1:]), kinds
    assert not summary["breach"], summary["breaches"]
    assert summary["min_distance"]["distance_m"] >= 2.0
    assert "formations flown:" in rc.stdout and "line6_reversed.yaml" in rc.stdout


def test_fly_exits_3_on_a_breach(monkeypatch, tmp_path, capsys):
    """The exit status and the loud line, from a summary with a breach (the
    breach's detection is tested on a real state log in test_planning)."""
    import groundstation.cli as cli
    import groundstation.flight as flight

    def fake_fly(scenario, formation, out, **kwargs):
        return {
            "scenario_name": "t",
            "simulated_s": 1.0,
            "wall_s": 1.0,
            "sim_to_wall": 1.0,
            "seed": 1,
            "clock": "lockstep",
            "helicopters": {},
            "interrupted": False,
            "events": [],
            "breach": True,
            "breaches": [{"from_s": 0.0, "to_s": 0.5, "distance_m": 0.0, "t_s": 0.0, "pair": [1, 2], "limit_m": 2.0}],
        }

    monkeypatch.setattr(flight, "fly", fake_fly)
    monkeypatch.setattr(cli, "_plot", lambda *a, **k: 0)
    assert cli.main(["fly", "--out", str(tmp_path / "run"), "--no-progress"]) == 3
    captured = capsys.readouterr()
    assert "BREACH: helicopters 1 and 2 0.00 m apart" in captured.out
    assert "SEPARATION BREACH" in captured.err


@pytest.mark.parametrize("n", [48])
def test_plots_of_a_48_helicopter_formation_render(tmp_path, n):
    """A real fleet's tlog of a generated 48-helicopter triangle flying
    north, made as the SITL's real fleet reports: each board booted at its
    own time (SYSTEM_TIME pairs its time since boot with GPS time) and each
    EKF origin 3-30 m from home (GPS_GLOBAL_ORIGIN), positions at 10 Hz, the
    companions' leaders; and the summary's rows. The figures draw the
    formation as it flew: every snapshot of the plan view has all 48 at the
    formation's shape and place, the separation is the spacing throughout."""
    import itertools
    import math

    import numpy as np

    from companion.core.geodesy import GeoPoint, LocalFrame
    from companion.mav.codec import Codec, mav
    from companion.mav.protocol import COMPANION_COMPID
    from groundstation.flight import TlogWriter
    from groundstation.formation import generate_formation, parse_formation, slot_positions
    from groundstation.plots import render
    from groundstation.rows import depths, row_summary

    home = GeoPoint(53.5232, -113.5263, 668.0)
    group = LocalFrame(home)
    epoch_us = 1_781_006_400_000_000
    f = parse_formation(generate_formation("triangle", n, 4.0), "tri48", tuple(range(1, n + 1)))
    slots = slot_positions(f)
    rng = np.random.default_rng(7)
    boot_ms = {s: int(rng.uniform(20_000, 600_000)) for s in slots}  # each board's age at t = 0
    origin_ned = {
        s: np.array([*(rng.uniform(3, 30) * np.array([math.cos(a), math.sin(a)])), 0.0])
        for s, a in ((s, rng.uniform(0, 2 * math.pi)) for s in slots)
    }
    origins = {s: group.to_geodetic(o) for s, o in origin_ned.items()}
    log = TlogWriter(tmp_path / "flight.tlog")
    for k in range(100):  # 10 s
        t_ms = 100 * k
        for s, p in slots.items():
            vehicle = Codec(s, 1)
            companion = Codec(s, COMPANION_COMPID)
            if k % 10 == 0:  # 1 Hz: the board's clock and its origin
                unix = epoch_us + t_ms * 1000
                log.write(vehicle.encode(mav.MAVLink_system_time_message(unix, boot_ms[s] + t_ms)))
                o = origins[s]
                log.write(
                    vehicle.encode(
                        mav.MAVLink_gps_global_origin_message(
                            round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1000), unix
                        )
                    )
                )
            wobble = 0.2 * math.sin(0.5 * k + s)
            where = np.array([p[0] + 0.15 * k, p[1] + wobble, -10.0])
            local = LocalFrame(origins[s]).to_ned(group.to_geodetic(where))  # in its own EKF frame
            msg = mav.MAVLink_local_position_ned_message(boot_ms[s] + t_ms, *local, 1.5, 0, 0)
            log.write(vehicle.encode(msg))
            if k % 2 == 0:  # the companions stamp their status on the group clock
                role = f.roles[s]
                for name, value in (("role", role.scheme), *zip(("lead1", "lead2"), role.leaders, strict=False)):
                    log.write(companion.encode(mav.MAVLink_named_value_int_message(t_ms, name.encode(), int(value))))
    log.close()
    # The summary's row-by-row errors of that mesh (nine rows), from made-up error series.
    t = np.arange(0.0, 10.0, 0.1)
    errors = {s: 0.05 * (1 + s % 3) * np.abs(np.sin(t + s)) for s in f.roles if s != f.leader}
    rows = row_summary(t, errors, depths(f.roles), 2.0)
    frame = {"home": [home.lat_deg, home.lon_deg, home.alt_m], "clock": "gps", "epoch_unix_s": epoch_us * 1e-6}
    summary = {"min_separation_m": f.min_separation_m, "rows": rows, "group_frame": frame}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    figures = {}
    paths = render(tmp_path / "flight.tlog", inspect=lambda name, fig: figures.__setitem__(name, fig))
    assert [p.name for p in paths] == ["trajectories.png", "errors.png", "plan.png", "separation.png", "rows.png"]
    plan = figures["plan.png"].axes[0]
    snaps = [c.get_offsets() for c in plan.collections]
    assert len(snaps) == 10  # every second of 10 s
    want = np.array([slots[s][:2] for s in sorted(slots)])
    for j, dots in enumerate(snaps):  # (east, north), the formation moved north 1.5 m/s, wobbling 0.2 m east
        dots = np.asarray(dots)[:, ::-1]
        assert dots.shape == (n, 2)
        moved = want + np.array([1.5 * j, 0.0])
        assert np.max(np.abs(dots - moved)) < 0.21, j
    pairs = [np.linalg.norm(a - b) for a, b in itertools.combinations(want, 2)]
    line = figures["separation.png"].axes[0].get_lines()[0]
    assert len(line.get_ydata()) == 100
    assert np.min(line.get_ydata()) == pytest.approx(min(pairs), abs=0.41)  # two wobbles of 0.2 m
    assert len(figures["rows.png"].axes[0].patches) == 2 * len(rows)  # peak and RMS bars of the nine rows


@pytest.mark.slow
def test_the_documented_schedule_flies_to_its_end(tmp_path):
    """docs/formations.md's ``heliform-gcs fly configs/formation_changes.yaml``,
    as a user runs it (lockstep, the default real fleet): its 92 s are flown
    and the flight ends on its own (it once stalled at t = 56 s for good),
    every scheduled change is in the summary's formations and events, no
    helicopter comes closer than the limit, and nothing stalled."""
    out = tmp_path / "run"
    res = _fly(ROOT / "configs" / "formation_changes.yaml", out)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["simulated_s"] == pytest.approx(92.0, abs=0.02)
    assert summary["stalled"] is None and not summary["breach"]
    names = [Path(f["formation"]).name for f in summary["formations"]]
    assert names == ["triangle6.yaml", "line6_mixed.yaml", "line6_reversed.yaml", "v6.yaml", "v6_swapped.yaml"]
    assert [f["from_s"] for f in summary["formations"][1:]] == [15.0, 35.0, 55.0, 72.0]
    changes = [e for e in summary["events"] if e.get("kind") == "change"]
    assert [e["t_s"] for e in changes] == [15.0, 35.0, 55.0, 72.0]
    # Every warning a process printed is an event (re-inits among them: see
    # docs/formations.md on the line's reversal), and no process failed.
    assert not [e for e in summary["events"] if e.get("kind") in ("exited", "silent", "simulator", "stalled")]
    assert summary["min_distance"]["distance_m"] >= summary["min_separation_m"]
