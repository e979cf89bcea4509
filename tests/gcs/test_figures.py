"""The figures of a flight show what flew: the default (real) fleet and the
ideal one, each flown briefly by ``heliform-gcs fly``, their figures drawn
again with the data each axis holds read back, and held to the truth of the
simulator's state log (states.bin) and the formation's own geometry."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support.flight import free_block

from companion.config.scenario import load_scenario
from companion.config.statelog import read_state_log
from groundstation.analysis import read_tlog
from groundstation.formation import formation_of, slot_positions
from groundstation.plots import render
from groundstation.tracks import tracks

ROOT = Path(__file__).resolve().parents[2]
DURATION = 15.0
# After this the followers are within 0.25 m of their slots in the default
# scenario (the summaries' before-gust RMS is 0.12-0.38 m over the whole
# first 20 s, the start's 3-8 m offsets included; 0.1 m from 15 s on).
SETTLED_S = 10.0


FLY = [sys.executable, "-m", "groundstation.cli", "fly", "--no-progress", "--gcs-out", "none"]


def _fly(out: Path, *extra: str) -> None:
    res = subprocess.run(
        [*FLY, "--out", str(out), "--base-port", str(free_block()), "--duration", str(DURATION), *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "plots: " in res.stdout and "rows.png" in res.stdout, res.stdout[-2000:]


@pytest.fixture(scope="module", params=["real", "ideal"])
def flown(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"figures-{request.param}") / "run"
    _fly(out, *(["--ideal"] if request.param == "ideal" else []))
    figures: dict[str, object] = {}
    again = out / "again"
    paths = render(out / "flight.tlog", again, inspect=lambda name, fig: figures.__setitem__(name, fig))
    return request.param, out, figures, paths


def _pairwise(points: np.ndarray) -> np.ndarray:
    return np.sort([np.linalg.norm(a - b) for a, b in itertools.combinations(points, 2)])


def test_five_figures_written_by_fly_and_by_plot(flown):
    _, out, figures, paths = flown
    names = ["trajectories.png", "errors.png", "plan.png", "separation.png", "rows.png"]
    assert [p.name for p in paths] == names
    assert all((out / n).is_file() for n in names)
    assert sorted(figures) == sorted(names)


def test_tracks_are_the_truth_in_the_group_frame(flown):
    """The tlog's positions, each vehicle moved from its own EKF frame and
    clock, against the simulator's true states at the same instants: within
    RTK-class navigation noise (a few cm; 0.1 m bounds its 3-sigma with the
    10 Hz reports' interpolation) -- the real fleet's origins are 3-30 m from
    home and its boards' clocks minutes apart, so any frame or clock mix-up
    is metres or seconds off."""
    kind, out, _, _ = flown
    context = json.loads((out / "summary.json").read_text())
    assert context["group_frame"]["clock"] == ("gps" if kind == "real" else "vehicle")
    tr = tracks(read_tlog(out / "flight.tlog"), context["group_frame"])
    t, pos, ids = tr.on_grid(10.0)
    header, rec = read_state_log(out / "states.bin")
    assert ids == list(header["sysids"])
    assert t[0] == pytest.approx(0.0, abs=0.11) and t[-1] == pytest.approx(DURATION, abs=0.2)
    assert len(t) >= 10 * DURATION - 2
    for k in range(len(ids)):
        truth = np.stack([np.interp(t, rec[:, 0], rec[:, 1 + 16 * k + j]) for j in range(3)], axis=1)
        err = np.abs(pos[:, k] - truth)
        assert np.all(np.isfinite(err))
        bound = 0.1 if kind == "real" else 1e-3  # the ideal fleet reports the truth (to the 10 Hz grid's instants)
        assert err.max() < bound, (ids[k], err.max(axis=0))


def test_plan_view_draws_the_formation_at_its_size(flown):
    """Each snapshot of the plan view has every helicopter, and once settled
    its shape is the formation's: the sorted pairwise distances of the dots
    against those of the slots (rotation and place do not matter)."""
    _, _, figures, _ = flown
    sc = load_scenario(ROOT / "configs" / "paper_triangle6.yaml")
    slots = np.array(list(slot_positions(formation_of(sc)).values()))
    ax = figures["plan.png"].axes[0]
    snaps = [c.get_offsets() for c in ax.collections]
    assert len(snaps) >= DURATION // 2  # every few seconds: every 2 s for a 15 s flight
    assert all(len(p) == len(slots) for p in snaps)
    labels = [float(a.get_text().removesuffix(" s")) for a in ax.texts if a.get_text().endswith(" s")]
    assert len(labels) == len(snaps)
    settled = [p for p, ts in zip(snaps, labels, strict=True) if ts >= SETTLED_S]
    assert settled
    want = _pairwise(slots[:, :2])
    for p in settled:
        # A 0.25 m error on each of two helicopters is up to 0.5 m on their distance.
        assert np.max(np.abs(_pairwise(np.asarray(p)) - want)) < 0.5, (_pairwise(np.asarray(p)), want)
    # The axes hold the flight, not a 40 m spread of EKF frames: the whole
    # plan within the path's extent plus the formation's.
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    span = np.ptp(slots, axis=0).max()
    assert (x1 - x0) < 4 * span + 10 and (y1 - y0) < 4 * span + 10 + DURATION * 1.5


def test_trajectories_in_one_frame(flown):
    _, _, figures, _ = flown
    ax = figures["trajectories.png"].axes[0]
    lines = ax.get_lines()
    assert len(lines) == 6
    ends = []
    for ln in lines:
        x, y, z = ln.get_data_3d()
        assert len(x) >= 10 * DURATION - 5  # 10 Hz of reports
        ends.append((y[-1], x[-1], -z[-1]))
    sc = load_scenario(ROOT / "configs" / "paper_triangle6.yaml")
    slots = np.array(list(slot_positions(formation_of(sc)).values()))
    assert np.max(np.abs(_pairwise(np.array(ends)) - _pairwise(slots))) < 0.5


def test_separation_is_the_truths(flown):
    """The closest pair over time: every 10 Hz instant, never below the
    summary's 100 Hz closest approach by more than the navigation noise."""
    _, out, figures, _ = flown
    summary = json.loads((out / "summary.json").read_text())
    ax = figures["separation.png"].axes[0]
    line = next(ln for ln in ax.get_lines() if ln.get_label() == "closest pair")
    t, d = (np.asarray(v, dtype=float) for v in line.get_data())
    assert len(t) >= 10 * DURATION - 2 and np.all(np.isfinite(d))
    assert d.min() > summary["min_distance"]["distance_m"] - 0.1
    assert d[t >= SETTLED_S].min() > 3.5  # the triangle's 4 m spacing, settled
    limit = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert limit and all(np.allclose(ln.get_ydata(), summary["min_separation_m"]) for ln in limit)


def test_errors_figure_reads_each_scheme_in_its_units(flown):
    """Five followers, four parameters each; l-alpha's alpha and the yaws
    in degrees, in the range a heading has; the flown and desired series as
    long as the status (5 Hz)."""
    _, _, figures, _ = flown
    axes = figures["errors.png"].axes
    assert len(axes) == 5 * 4
    for ax in axes:
        flown_line, desired = ax.get_lines()[:2]
        y = np.asarray(flown_line.get_ydata(), dtype=float)
        assert len(y) >= 5 * DURATION - 10
        assert np.all(np.abs(np.asarray(desired.get_ydata(), dtype=float)) <= 360.0)
    labels = [ax.get_ylabel() for ax in axes]
    assert sum("alpha [deg]" in lb for lb in labels) == 4  # helicopters 2, 3, 4, 6
    assert sum("beta [deg]" in lb for lb in labels) == 1  # helicopter 5 (l-l)


def test_rows_figure_says_there_is_nothing_after_convergence_yet(flown):
    """A 15 s flight ends before the gust (20-30 s) that starts the
    convergence window: the rows are drawn empty, and the panel says why."""
    _, out, figures, _ = flown
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["formations"][0]["rows"]
    assert [r["row"] for r in rows] == [1, 2]
    assert all(r["peak_m"] is None for r in rows)
    fig = figures["rows.png"]
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # the figure is closed once saved: a canvas again

    title = fig._suptitle.get_window_extent(FigureCanvasAgg(fig).get_renderer())
    assert title.x0 >= 0 and title.x1 <= fig.bbox.x1  # the title fits: one panel of two rows cut it off
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert any(t.startswith("nothing after convergence yet") for t in texts), texts
    assert summary["duration_s"] == DURATION


def test_ideal_flag_flies_the_scenario_with_the_ideal_fleet(flown, tmp_path):
    """``fly --ideal`` is the scenario with ``fleet: ideal`` (written by
    ``scenario_with``, as fly writes it): the same states.bin, byte for byte."""
    kind, out, _, _ = flown
    if kind != "ideal":
        pytest.skip("the ideal fleet's flight")
    from companion.config.scenario import scenario_with

    written = scenario_with(
        load_scenario(ROOT / "configs" / "paper_triangle6.yaml"), {"fleet": "ideal"}, tmp_path / "i.yaml"
    )
    again = tmp_path / "run"
    _fly(again, written.file)
    assert (again / "states.bin").read_bytes() == (out / "states.bin").read_bytes()
