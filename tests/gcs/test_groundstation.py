"""The ground station end to end: the paper's flight, live commands."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from support.flight import free_block, write_scenario

from groundstation.analysis import read_tlog, status_series
from groundstation.live import _alive

ROOT = Path(__file__).resolve().parents[2]
GCS = [sys.executable, "-m", "groundstation.cli"]
KEYS_PER_HELI = {"role", "formation_error", "controller_update_us", "loop_latency_us", "deadline_misses"}


def strict_loads(text: str):
    """json.loads that refuses NaN and Infinity (RFC 8259, as strict parsers do)."""
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def _fly(out: Path, *extra: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*GCS, "fly", "--out", str(out), "--no-progress", "--base-port", str(free_block()), *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _start_fly(scenario: Path, out: Path, *extra: str) -> subprocess.Popen:
    """``heliform-gcs fly SCENARIO --out OUT --no-progress`` in the background, its output piped."""
    return subprocess.Popen(
        [*GCS, "fly", str(scenario), "--out", str(out), "--no-progress", *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _check_flight(out: Path, duration: float) -> dict:
    summary = strict_loads((out / "summary.json").read_text())
    strict_loads((out / "flight.json").read_text())
    # A clean flight: nobody lost, silent or restarted, at its start or its end.
    assert summary["events"] == [], summary["events"]
    # Every key a summary promises.
    assert {"scenario", "seed", "sim_to_wall", "min_distance", "helicopters"} <= set(summary)
    assert summary["simulated_s"] == pytest.approx(duration, abs=0.02)
    for h in summary["helicopters"].values():
        assert set(h) >= KEYS_PER_HELI
        assert {"before_gust", "during_gust", "after_gust"} <= set(h["formation_error"])
        assert {"median", "p99"} <= set(h["controller_update_us"])
    # Nobody closer than the formation's minimum separation, ever (100 Hz truth).
    assert summary["min_distance"]["distance_m"] >= summary["min_separation_m"]
    assert summary["lockstep_misses"] == 0
    # The tlog is a MAVLink log pymavlink reads, with what a flight has in it.
    log = mavutil.mavlink_connection(str(out / "flight.tlog"))
    kinds = set()
    n = 0
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
        n += 1
    assert n > 1000
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "NAMED_VALUE_FLOAT", "COMMAND_LONG", "COMMAND_ACK"} <= kinds
    assert (out / "trajectories.png").stat().st_size > 10_000 and (out / "errors.png").stat().st_size > 10_000
    return summary


def _ferr(out: Path) -> dict[int, np.ndarray]:
    return status_series(read_tlog(out / "flight.tlog"), "ferr_m")


def test_paper_scenario_short_flight(tmp_path):
    """30 s of the paper's scenario in lockstep: converged before the gust at
    20 s, holding through it. Bounds from the measured flight (docs/benchmarks.md):
    after 15 s every follower is within 0.1 m; the gust (1 N, 7 % of the
    weight) moves none by more than 0.3 m."""
    out = tmp_path / "run"
    res = _fly(out, "--duration", "30")
    assert res.returncode == 0, res.stderr[-2000:]
    _check_flight(out, 30.0)
    # Judged from the truth (the simulator's state log), each follower
    # against its own leaders, not from what the companions say of themselves.
    from companion.config.scenario import load_scenario
    from companion.config.statelog import read_state_log
    from groundstation.formation import formation_of
    from groundstation.rows import follower_errors

    sc = load_scenario(ROOT / "configs" / "paper_triangle6.yaml")
    header, rec = read_state_log(out / "states.bin")
    states = np.stack([rec[:, 1 + 16 * k : 13 + 16 * k] for k in range(len(header["sysids"]))], axis=1)
    truth = follower_errors(states, list(header["sysids"]), formation_of(sc).roles, sc.params, stride=10)
    t = rec[::10, 0]
    assert sorted(truth) == [2, 3, 4, 5, 6]
    for s, e in truth.items():
        assert np.all(np.isfinite(e)), s
        assert np.max(e[(t >= 15) & (t < 20)]) < 0.1, s
        assert np.max(e[t >= 20]) < 0.3, s
    # What the companions report agrees with it: the same bound on their own error.
    for s, series in _ferr(out).items():
        t_s, e_s = series[:, 0], series[:, 1]
        assert np.nanmax(e_s[(t_s >= 15) & (t_s < 20)]) < 0.1, s
    assert "closest approach" in res.stdout


@pytest.mark.slow
def test_paper_scenario_full_100_s(tmp_path):
    """The whole Section V flight: 100 s, gust 20-30 s, a turn at ~45 s."""
    out = tmp_path / "run"
    res = _fly(out)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = _check_flight(out, 100.0)
    for s, h in summary["helicopters"].items():
        fe = h["formation_error"]
        assert fe["during_gust"]["max_m"] < 0.3, s
        assert fe["after_gust"]["rms_m"] < 0.15, s
        assert fe["last_m"] < 0.15, s
    # docs/autopilots.md's first column is this flight: within the noise
    # that doc states (20 % or 5 mm), or it is stale.
    from test_doc_tables import documented

    phases = (("before_gust", "rms_m"), ("during_gust", "rms_m"), ("after_gust", "rms_m"), ("after_gust", "max_m"))
    for s, doc in documented("px4 / actuators").items():
        fe = summary["helicopters"][s]["formation_error"]
        for (phase, key), want in zip(phases, doc, strict=True):
            assert fe[phase][key] == pytest.approx(want, rel=0.2, abs=0.005), (s, phase, key, want)


def _scenario_straight_calm(tmp_path: Path) -> Path:
    import yaml

    doc = yaml.safe_load((ROOT / "configs/paper_triangle6.yaml").read_text())
    del doc["wind"]["gust"]
    doc["path"]["waypoints_m"] = [[0, 0, -10], [200, 0, -10]]  # straight: no corner either
    doc["helicopter"] = str(ROOT / "configs/ikarus_eco.yaml")
    doc["formation"] = str(ROOT / "configs/formations/triangle6.yaml")
    path = tmp_path / "no_gust.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _status(out: Path) -> dict | None:
    st = subprocess.run(
        [*GCS, "status", "--json", "--flight", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    return strict_loads(st.stdout) if st.returncode == 0 else None


def test_reconfigure_triangle_to_line_mid_flight(tmp_path):
    """The paper's six on a straight path without the gust (both would blur
    the result): the triangle forms, then ``reconfigure`` turns it into the
    line over 10 s, and the line settles."""
    out = tmp_path / "run"
    scenario = _scenario_straight_calm(tmp_path)
    fly = _start_fly(scenario, out, "--duration", "45", "--base-port", str(free_block()))
    try:
        deadline = time.monotonic() + 300
        rows = None
        while time.monotonic() < deadline:
            rows = _status(out) if (out / "flight.json").exists() else None
            if (
                rows
                and all(r.get("companion", {}).get("cstate") == 1 for r in rows.values())
                and min(r.get("t_s", 0) for r in rows.values()) >= 6
            ):
                break
            time.sleep(0.5)
        else:
            pytest.fail("the flight never formed")
        assert len(rows) == 6 and all(r["mode"] == "OFFBOARD" and r["armed"] for r in rows.values())
        rc = subprocess.run(
            [
                *GCS,
                "reconfigure",
                str(ROOT / "configs/formations/line6.yaml"),
                "--transition",
                "10",
                "--flight",
                str(out),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert rc.returncode == 0, rc.stdout + rc.stderr
        assert rc.stdout.count("accepted") == 6
        assert "closest pass" in rc.stdout
        _, err = fly.communicate(timeout=600)
        assert fly.returncode == 0, err[-2000:]
    finally:
        if fly.poll() is None:
            fly.terminate()
            fly.wait(timeout=30)
    summary = strict_loads((out / "summary.json").read_text())
    assert summary["simulated_s"] == pytest.approx(45.0, abs=0.02)
    # The record keeps the change: one event (nobody lost or silent), the
    # formations flown with their spans, the command with every answer.
    assert len(summary["events"]) == 1, summary["events"]
    assert summary["events"][0]["what"].startswith("reconfigure to line6.yaml (stage 1 of 1, plan direct")
    assert summary["events"][0]["what"].endswith("accepted by all")
    flown = summary["formations"]
    assert [Path(f["formation"]).name for f in flown] == ["triangle6.yaml", "line6.yaml"]
    assert flown[0]["to_s"] == flown[1]["from_s"] > 6 and flown[1]["to_s"] == pytest.approx(45.0, abs=0.02)
    assert summary["formation"].endswith("line6.yaml")
    assert summary["helicopters"]["6"]["role"] == "l-alpha of 5"
    assert set(flown[1]["helicopters"]) == {"1", "2", "3", "4", "5", "6"}
    reconf = [c for c in summary["commands"] if c["command"] == "reconfigure"]
    assert len(reconf) == 1 and set(reconf[0]["answers"].values()) == {"accepted"}
    # reconfigure rewrote the flight file with the new formation: still strict JSON.
    assert strict_loads((out / "flight.json").read_text())["formation"].endswith("line6.yaml")
    assert summary["min_distance"]["distance_m"] >= 2.0
    # The change completed: every companion's desired values are the line's.
    import math

    from groundstation.formation import load_formation

    line = load_formation(ROOT / "configs/formations/line6.yaml", (1, 2, 3, 4, 5, 6))
    messages = read_tlog(out / "flight.tlog")
    for s, role in line.roles.items():
        if role.scheme == 0:
            continue
        for k, want in enumerate(role.desired):
            got = status_series(messages, f"d{k + 1}")[s][-1, 1]
            assert math.remainder(got - want, 2 * math.pi) == pytest.approx(0.0, abs=1e-4), (s, k)
    # And the line holds: RMS error over the last 5 s under 0.35 m. The light
    # turbulence (0.1 N on everyone) is amplified down the column's chain of
    # l-alpha links: measured 0.03 m one link behind the leader, 0.23 m five
    # links behind; a failed change leaves metres.
    for s, series in _ferr(out).items():
        tail = series[series[:, 0] >= 40, 1]
        assert np.sqrt(np.mean(tail**2)) < 0.35, s
    # Rows follow the formation in force: the triangle's two rows over its
    # span, the line's five (one helicopter each) over its own, after its
    # transition; a line peak of metres would be the triangle's roles
    # measured on the line.
    assert [len(r["helicopters"]) for r in flown[0]["rows"]] == [2, 3]
    assert [r["helicopters"] for r in flown[1]["rows"]] == [[2], [3], [4], [5], [6]]
    assert all(r["after_s"] == pytest.approx(flown[1]["from_s"] + 10.0, abs=0.02) for r in flown[1]["rows"])
    assert all(r["peak_m"] is not None and r["peak_m"] < 1.0 for r in flown[1]["rows"]), flown[1]["rows"]
    # errors.png reads helicopter 5's l-l stretch (l13, l23, beta) and its
    # l-alpha stretch (l, alpha) each in its own units: beta and alpha in
    # degrees within a heading's range, the change marked.
    from groundstation.plots import render

    figures = {}
    render(out / "flight.tlog", tmp_path / "again", inspect=lambda name, fig: figures.__setitem__(name, fig))
    axes = figures["errors.png"].axes
    five = [ax for ax in axes if ax.get_ylabel().startswith("5: ")]
    assert [ax.get_ylabel() for ax in five] == [
        "5: l13 [m] | l [m]",
        "5: l23 [m] | alpha [deg]",
        "5: beta [deg] | z [m]",
        "5: yaw [deg]",
    ]
    for ax in five:
        assert all(np.all(np.abs(np.asarray(ln.get_ydata(), dtype=float)) <= 360.0) for ln in ax.get_lines()[:4])
    assert any(ln.get_xdata()[0] == ln.get_xdata()[-1] for ln in five[0].get_lines())  # the change's vertical line
    assert len(figures["rows.png"].axes) == 2  # one panel per formation flown


def test_reconfigure_plans_a_crossing_change_instead_of_refusing(tmp_path):
    """Without a running flight, the planner still judges a change: the
    line abreast 4 2 1 3 6 5 would fly 5 through 2 and 3 straight; the plan
    gives the slots to other helicopters (a dry run sends nothing)."""
    import yaml

    flight = tmp_path / "flight"
    flight.mkdir()
    (flight / "flight.json").write_text(
        json.dumps(
            {
                "companions": {str(i): f"127.0.0.1:{45000 + i}" for i in range(1, 7)},
                "formation": str(ROOT / "configs/formations/triangle6.yaml"),
            }
        )
    )
    a = {"scheme": "l-alpha", "l_m": 4.0, "z_m": 0.0}
    crossing = {
        "schema": "heliform/formation/1",
        "name": "abreast",
        "min_separation_m": 2.0,
        "helicopters": {
            1: {"role": "leader"},
            2: {**a, "leader": 1, "alpha_deg": -90},
            3: {**a, "leader": 1, "alpha_deg": 90},
            4: {**a, "leader": 2, "alpha_deg": -90},
            6: {**a, "leader": 3, "alpha_deg": 90},
            5: {**a, "leader": 6, "alpha_deg": 90},
        },
    }
    path = tmp_path / "abreast.yaml"
    path.write_text(yaml.safe_dump(crossing))
    rc = subprocess.run(
        [*GCS, "reconfigure", str(path), "--flight", str(flight), "--dry-run"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert rc.returncode == 0, rc.stderr
    assert rc.stdout.startswith("plan: reassigned; slots taken by other helicopters: ")
    assert "helicopter" not in rc.stdout.split("\n", 1)[1]  # nothing sent, no answers
    assert "Traceback" not in rc.stderr


def test_live_commands_without_a_flight_say_so(tmp_path):
    rc = subprocess.run(
        [*GCS, "status", "--flight", str(tmp_path / "nothing")], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert rc.returncode == 2 and "no running flight found here" in rc.stderr
    rc = subprocess.run(
        [
            *GCS,
            "assign",
            "2",
            "--scheme",
            "l-alpha",
            "--leader",
            "2",
            "--params",
            "4,180,0,0",
            "--companion",
            "2=127.0.0.1:45999",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert rc.returncode == 2 and rc.stderr.strip() == "heliform-gcs: a helicopter cannot lead itself"
    rc = subprocess.run(
        [
            *GCS,
            "assign",
            "2",
            "--scheme",
            "l-alpha",
            "--leader",
            "1",
            "--params",
            "4,180,0,0",
            "--companion",
            "2=127.0.0.1:45999",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert rc.returncode == 1 and "helicopter 2: no answer" in rc.stdout
    rc = subprocess.run(
        [*GCS, "plot", str(tmp_path / "none.tlog")], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert rc.returncode == 2 and "no such file" in rc.stderr


def _status_of(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*GCS, "status", "--flight", str(out), *extra], cwd=ROOT, capture_output=True, text=True, timeout=60
    )


def test_status_answers_for_every_running_companion_and_no_answer_for_a_killed_one(tmp_path):
    """A lockstep flight paced at a tenth of real time: its vehicles'
    HEARTBEATs (1 Hz of simulated time) come 10 s of wall time apart and the
    companions' reports (5 Hz) 2 s apart, longer than a look lasts. Every
    helicopter is asked, so every running process answers each look: mode,
    armed, its companion's state and role. After companion 3 is killed only
    its companion says "no answer" (its vehicle still answers)."""
    vehicles = [
        {"sysid": 1, "north_m": 0.0, "east_m": 0.0, "down_m": -10.0},
        {"sysid": 2, "north_m": -4.0, "east_m": -3.0, "down_m": -10.0},
        {"sysid": 3, "north_m": -4.0, "east_m": 3.0, "down_m": -10.0},
    ]
    formation = {
        "schema": "heliform/formation/1",
        "name": "three",
        "min_separation_m": 2.0,
        "helicopters": {
            1: {"role": "leader"},
            2: {"scheme": "l-alpha", "leader": 1, "l_m": 5.0, "alpha_deg": 217},
            3: {"scheme": "l-alpha", "leader": 1, "l_m": 5.0, "alpha_deg": 143},
        },
    }
    scenario = write_scenario(tmp_path / "three.yaml", vehicles, duration=600.0, formation=formation)
    out = tmp_path / "run"
    paced = ["--speedup", "0.1", "--base-port", str(free_block())]
    fly = _start_fly(scenario, out, "--no-plots", "--gcs-out", "none", *paced)
    try:
        deadline = time.monotonic() + 300
        while not ((out / "flight.json").exists() and '"flying"' in (out / "flight.json").read_text()):
            assert fly.poll() is None and time.monotonic() < deadline, fly.communicate()
            time.sleep(0.5)
        while True:  # until all three fly (the start gate, the takeover)
            rows = strict_loads(_status_of(out, "--json").stdout or "{}")
            if len(rows) == 3 and all(r.get("companion_state") == "flying" for r in rows.values()):
                break
            assert fly.poll() is None and time.monotonic() < deadline, (rows, fly.communicate())
        for _ in range(3):  # every look, not a lucky one
            st = _status_of(out, "--json")
            assert st.returncode == 0, st.stderr
            rows = strict_loads(st.stdout)
            assert sorted(rows) == ["1", "2", "3"], rows
            for s, r in rows.items():
                assert r["mode"] == "OFFBOARD" and r["armed"], (s, r)
                assert r["companion_state"] == "flying", (s, r)
                assert r["companion"]["role"] == (0 if s == "1" else 1), (s, r)
        pid = json.loads((out / "flight.json").read_text())["pids"]["companion3"]
        os.kill(pid, signal.SIGKILL)
        while _alive(pid):  # a zombie counts as gone
            time.sleep(0.1)
        rows = strict_loads(_status_of(out, "--json").stdout)
        assert "companion_state" not in rows["3"] and "companion" not in rows["3"], rows["3"]
        assert "mode" in rows["3"], rows["3"]  # its vehicle (in its failsafe soon) answers
        for s in ("1", "2"):
            assert rows[s]["companion_state"] == "flying", rows[s]
        table = _status_of(out).stdout.splitlines()
        lines = {line.split()[0]: line for line in table[1:]}
        assert "no answer" in lines["3"] and "no answer" not in lines["1"] + lines["2"], table
    finally:
        fly.send_signal(signal.SIGINT)
        try:
            fly.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            fly.kill()
            fly.communicate()
