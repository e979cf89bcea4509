"""The figures of a flight, from its tlog (``heliform-gcs plot``), in the
group frame on the flight's clock (groundstation/tracks.py: each vehicle's
reports moved from its own EKF frame and board clock), never one board's.

* ``trajectories.png``: the helicopters' 3-D paths (as Fig. 4 of the paper),
  from LOCAL_POSITION_NED, height up.
* ``errors.png``: each follower's four formation parameters against their
  desired values over simulated time, both from the companions' status:
  the desired values ``d1``..``d4`` (moving during a reconfiguration) and
  desired + error ``e1``..``e4``. A change of scheme changes what the four
  parameters are: each stretch is drawn in its own scheme's units, the
  change marked with a vertical line and the scheme named.
* ``plan.png``: the flight seen from above, east to the right and north up,
  with the formation drawn every few seconds -- each helicopter a dot, each
  leader link a line, as the companions reported their leaders then (the
  manner of the paper's Fig. 4, legible with 48 helicopters).
* ``separation.png``: the closest pair of helicopters over time against the
  formation's ``min_separation_m`` (from the run folder's summary or flight
  file, when there), the formation changes shaded, breaches in red.
* ``rows.png`` (a formation of two rows or more, from the summary): each
  row's peak and RMS error to its own leaders after convergence, and the
  amplification, one panel per formation flown.

A figure with nothing to draw says so on its axes. The run folder's
flight.json or summary.json gives the group's home and the flight's epoch;
a tlog alone is drawn at the first EKF origin, t = 0 at its first report.

Needs matplotlib (the ``plot`` extra).
"""

from __future__ import annotations

import contextlib
import itertools
import threading
from pathlib import Path

import numpy as np

from companion.core.formation import L_ALPHA, L_L, TRACK
from groundstation.analysis import flight_messages
from groundstation.tracks import tracks

LABELS = {
    TRACK: ("x_f [m]", "y_f [m]", "z_f [m]", "yaw [deg]"),
    L_ALPHA: ("l [m]", "alpha [deg]", "z [m]", "yaw [deg]"),
    L_L: ("l13 [m]", "l23 [m]", "beta [deg]", "yaw [deg]"),
}
ANGLES = {TRACK: (3,), L_ALPHA: (1, 3), L_L: (2, 3)}


def prefetch() -> None:
    """Import matplotlib in a background thread: called while a flight
    flies (the ground station mostly waits then), it takes the import,
    about a second, off the time between the flight's end and its plots."""

    def load() -> None:
        with contextlib.suppress(ImportError):  # render() says what is missing
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot

    threading.Thread(target=load, name="import matplotlib", daemon=True).start()


def render(tlog: str | Path, out_dir: str | Path | None = None, inspect=None) -> list[Path]:
    """Write the figures into ``out_dir`` (created if missing; default: the
    tlog's folder). TlogError for a file that is not a tlog with flight data.
    ``inspect(name, figure)``, if given, sees each figure before it is saved
    (the tests read the data it draws)."""
    tlog = Path(tlog)
    messages = flight_messages(tlog)
    out_dir = Path(out_dir) if out_dir is not None else tlog.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    context = _flight_context(tlog.parent)
    tr = tracks(messages, context.get("group_frame"))

    def save(fig, name: str, **kw) -> Path:
        if inspect is not None:
            inspect(name, fig)
        path = out_dir / name
        fig.savefig(path, **kw)
        plt.close(fig)
        return path

    traj = save(trajectories_plot(plt, tr), "trajectories.png", dpi=110, bbox_inches="tight")
    err = save(errors_plot(plt, messages), "errors.png", dpi=100)
    t, pos, ids = tr.on_grid(10.0)
    plan = save(plan_view(plt, t, pos, ids, leader_links(messages)), "plan.png", dpi=120, bbox_inches="tight")
    sep = save(separation_plot(plt, t, pos, ids, context), "separation.png", dpi=110)
    out = [traj, err, plan, sep]
    tables = _row_tables(context)
    if tables:  # a mesh: its row-by-row errors (summary.json)
        out.append(save(rows_plot(plt, tables), "rows.png", dpi=110))
    return out


def _nothing(ax, text: str) -> None:
    """An axis with nothing to draw says why, instead of staying blank."""
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10, color="0.3", wrap=True)


def trajectories_plot(plt, tr):
    """The 3-D paths in the group frame (as Fig. 4 of the paper), height up."""
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    many = len(tr.ids) > 12
    for s in tr.ids:
        p = tr.pos[s]
        if not p.size:
            continue
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], lw=0.6 if many else 1.2, label=f"helicopter {s}")
        ax.scatter(p[-1, 1], p[-1, 0], -p[-1, 2], s=6 if many else 12)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("height [m]")
    ax.set_title(f"Formation flight (group frame, clock: {tr.clock})")
    if not many:  # 48 names would hide the paths
        ax.legend(loc="upper left", fontsize=8)
    return fig


STATUS = ("e1", "e2", "e3", "e4", "d1", "d2", "d3", "d4", "role", "lead1", "lead2")


def follower_series(messages) -> list[tuple]:
    """Per follower: (sysid, t, desired (k, 4), flown (k, 4), scheme (k,),
    leaders (k, 2)), from the companions' status; the role is the one in
    force at each sample, so that each stretch is read with its own
    parameters."""
    status: dict[int, dict[str, dict[int, float]]] = {}
    for _, m in messages:
        if m.get_type() in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT") and m.name in STATUS:
            status.setdefault(m.get_srcSystem(), {}).setdefault(m.name, {})[m.time_boot_ms] = m.value
    out = []
    for s in sorted(status):
        series = status[s]
        if not all(k in series for k in STATUS[:9]):
            continue
        ms = sorted(set.intersection(*(set(series[k]) for k in STATUS[:9])))
        if not ms:
            continue
        scheme = np.array([int(series["role"][i]) for i in ms])
        leaders = np.array([(series.get("lead1", {}).get(i, 0), series.get("lead2", {}).get(i, 0)) for i in ms])
        if not np.any(np.isin(scheme, (L_ALPHA, L_L))):  # the leader throughout, or no role yet
            continue
        t = np.array(ms) / 1000.0
        e = np.array([[series[k][i] for k in STATUS[:4]] for i in ms])
        d = np.array([[series[k][i] for k in STATUS[4:8]] for i in ms])
        out.append((s, t, d, d + e, scheme, leaders.astype(int)))
    return out


def _stretches(role: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of one role (rows of ``role`` equal)."""
    change = np.any(role[1:] != role[:-1], axis=1) if len(role) > 1 else np.zeros(0, bool)
    cut = [0, *(np.flatnonzero(change) + 1).tolist(), len(role)]
    return list(itertools.pairwise(cut))


SCHEME_NAMES = {TRACK: "path", L_ALPHA: "l-alpha", L_L: "l-l"}


def errors_plot(plt, messages):
    """Each follower's four formation parameters against their desired
    values; each stretch of one scheme with its own units (angles in
    degrees), a change of scheme marked and named."""
    followers = follower_series(messages)
    rows = max(len(followers), 1)
    # One time axis for all (its labels on the last row only), and margins
    # set in inches instead of by tight_layout: that measured every tick
    # label of every axis, most of the figure's time (some 20 s for the 188
    # axes of a mesh of 48).
    height = 2.2 * rows
    fig, axes = plt.subplots(rows, 4, figsize=(14, height), squeeze=False, sharex=True)
    fig.subplots_adjust(
        left=0.055, right=0.99, wspace=0.3, top=1.0 - 0.55 / height, bottom=0.5 / height, hspace=0.45 / 1.8
    )
    if not followers:
        _nothing(axes[0, 0], "no follower reported its formation parameters")
    for row, (s, t, desired, actual, scheme, leaders) in enumerate(followers):
        role = np.column_stack([scheme, leaders])
        parts = [(a, b, int(scheme[a])) for a, b in _stretches(role) if int(scheme[a]) in LABELS]
        for j in range(4):
            ax = axes[row, j]
            names = []
            for n, (a, b, sc) in enumerate(parts):
                conv = np.degrees if j in ANGLES.get(sc, ()) else (lambda v: v)
                if n:
                    ax.axvline(t[a], color="0.6", lw=0.8)
                if j == 0:
                    of = ", ".join(str(v) for v in leaders[a] if v > 0)
                    ax.annotate(
                        SCHEME_NAMES.get(sc, str(sc)) + (f" of {of}" if of and sc != TRACK else ""),
                        (t[a], 1.0),
                        xycoords=("data", "axes fraction"),
                        fontsize=6,
                        va="top",
                        color="0.4",
                    )
                ax.plot(t[a:b], conv(actual[a:b, j]), color="C0", lw=1, label="flown" if n == 0 else None)
                ax.plot(t[a:b], conv(desired[a:b, j]), "k--", lw=0.8, label="desired" if n == 0 else None)
                if LABELS[sc][j] not in names:
                    names.append(LABELS[sc][j])
            ax.set_ylabel(f"{s}: {' | '.join(names)}", fontsize=8)
            if row == len(followers) - 1:
                ax.set_xlabel("t [s]")
            if row == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.suptitle("Formation parameters against their desired values", y=1.0 - 0.12 / height, va="top")
    return fig


def _row_tables(context: dict) -> list[tuple[str, list[dict]]]:
    """The row-by-row tables of the summary, one per formation flown that
    has two rows or more: (its name and span, its rows)."""
    out = []
    flown = context.get("formations") or []
    for f in flown:
        rows = f.get("rows") or []
        if len(rows) > 1:
            label = f"{Path(str(f.get('formation'))).stem}, {f.get('from_s', 0):g}-{f.get('to_s') or 0:g} s"
            out.append((label, rows))
    if not flown and len(context.get("rows") or []) > 1:
        out.append(("", context["rows"]))
    return out


def rows_plot(plt, tables: list[tuple[str, list[dict]]]):
    """Peak and RMS error of each row after convergence, against its own
    leaders, with the amplification from the row ahead, one panel per
    formation flown (the summary's rows)."""
    widths = [max(4.0, 0.6 * len(rows) + 2.5) for _, rows in tables]
    # At least as wide as the title: one panel of two rows would cut it off.
    fig, axes = plt.subplots(1, len(tables), figsize=(max(sum(widths), 7.5), 4.2), squeeze=False, width_ratios=widths)
    for ax, (label, rows) in zip(axes[0], tables, strict=True):
        r = [row["row"] for row in rows]
        x = np.arange(len(r))
        have = [row.get("peak_m") is not None for row in rows]
        peak = [row.get("peak_m") or 0.0 for row in rows]
        rms = [row.get("rms_m") or 0.0 for row in rows]
        ax.bar(x - 0.2, peak, 0.4, label="peak after convergence")
        ax.bar(x + 0.2, rms, 0.4, label="RMS after convergence")
        for k, row in enumerate(rows):
            amp = row.get("amplification")
            if amp is not None:
                ax.annotate(f"x{amp:.2f}", (x[k] - 0.2, peak[k]), ha="center", va="bottom", fontsize=7)
        ax.set_xticks(x, [f"{v}\n({len(row['helicopters'])})" for v, row in zip(r, rows, strict=True)])
        ax.set_xlabel("row (helicopters in it)")
        ax.set_ylabel("error to its own leaders [m]")
        ax.set_title(label, fontsize=9)
        if not any(have):
            after = rows[0].get("after_s")
            _nothing(ax, "nothing after convergence yet" + (f"\n(from t = {after:g} s)" if after is not None else ""))
            ax.set_yticks([])
        else:
            ax.legend(fontsize=7, loc="lower right")
        ax.grid(True, axis="y", lw=0.3)
    fig.suptitle("Row by row: peak error and its amplification from the row ahead", fontsize=10)
    fig.tight_layout()
    return fig


def leader_links(messages) -> dict[int, list[tuple[float, tuple[int, ...]]]]:
    """sysid -> [(time s, leaders)] from the companions' status (lead1, lead2)."""
    raw: dict[int, dict[int, dict[str, float]]] = {}
    for _, m in messages:
        if m.get_type() == "NAMED_VALUE_INT" and m.name in ("lead1", "lead2", "role"):
            raw.setdefault(m.get_srcSystem(), {}).setdefault(m.time_boot_ms, {})[m.name] = m.value
    out: dict[int, list[tuple[float, tuple[int, ...]]]] = {}
    for s, rows in raw.items():
        out[s] = [
            (ms / 1000.0, tuple(int(v[k]) for k in ("lead1", "lead2") if v.get(k, 0) > 0))
            for ms, v in sorted(rows.items())
            if v.get("role", 0) > 0
        ]
    return out


def _flight_context(folder: Path) -> dict:
    """The limit, the formation changes and the breaches, from the run
    folder's summary.json (or its flight.json while it flies); {} if none."""
    import json

    for name in ("summary.json", "flight.json"):
        try:
            data = json.loads((folder / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(data, dict):
            return data
    return {}


def _snapshot_times(t: np.ndarray, count: int = 10) -> np.ndarray:
    if t.size == 0:
        return t
    every = max(1.0, round((t[-1] - t[0]) / count))  # whole seconds, "every few seconds"
    return np.arange(t[0], t[-1] + 1e-9, every)


def plan_view(plt, t, pos, ids, links):
    """Top-down plan in the group frame: paths, and the formation every few
    seconds with its leader links."""
    n = len(ids)
    fig, ax = plt.subplots(figsize=(9, 9))
    if not len(t):
        _nothing(ax, "no moment at which every helicopter reported its position")
    small = n > 12
    for k in range(n):
        ax.plot(pos[:, k, 1], pos[:, k, 0], color="0.75", lw=0.5 if small else 0.8, zorder=1)
    snaps = _snapshot_times(t)
    cmap = plt.get_cmap("viridis")
    index = {s: k for k, s in enumerate(ids)}
    for j, ts in enumerate(snaps):
        i = min(int(np.searchsorted(t, ts)), len(t) - 1)
        colour = cmap(j / max(len(snaps) - 1, 1))
        for s, series in links.items():
            if s not in index:
                continue
            leaders = ()
            for when, ld in series:
                if when > t[i]:
                    break
                leaders = ld
            for ld in leaders:
                if ld in index:
                    a, b = pos[i, index[s]], pos[i, index[ld]]
                    ax.plot([a[1], b[1]], [a[0], b[0]], color=colour, lw=0.6 if small else 1.0, zorder=2)
        ax.scatter(pos[i, :, 1], pos[i, :, 0], s=6 if small else 18, color=colour, zorder=3)
        ax.annotate(
            f"{t[i]:.0f} s", (pos[i, 0, 1], pos[i, 0, 0]), fontsize=7, xytext=(4, 4), textcoords="offset points"
        )
    if len(t):
        last = len(t) - 1
        for k, s in enumerate(ids):
            ax.annotate(
                str(s),
                (pos[last, k, 1], pos[last, k, 0]),
                fontsize=5 if small else 7,
                xytext=(2, -6),
                textcoords="offset points",
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"Plan view: the formation every {_every(snaps)} s, lines to each helicopter's leaders")
    ax.grid(True, lw=0.3)
    return fig


def _every(snaps: np.ndarray) -> str:
    return f"{snaps[1] - snaps[0]:g}" if len(snaps) > 1 else "-"


def separation_plot(plt, t, pos, ids, context: dict):
    """The closest pair's distance over time against the limit."""
    from groundstation.analysis import closest_pairs

    fig, ax = plt.subplots(figsize=(10, 3.8))
    if len(t) and len(ids) > 1:
        dist, _ = closest_pairs(pos)
        ax.plot(t, dist, lw=1, color="C0", label="closest pair")
        limit = context.get("min_separation_m")
        flown = context.get("formations", [])
        if flown:
            for f in flown:  # each formation's own limit over its span
                a, b = f["from_s"], min(f.get("to_s") or t[-1], t[-1])
                ax.plot([a, b], [f["min_separation_m"]] * 2, "r--", lw=1)
                if f.get("source") != "scenario":
                    dur = f.get("plan", {}).get("duration_s", 0.0) or 0.0
                    ax.axvspan(a, a + dur, color="0.9", zorder=0)
                    ax.annotate(Path(str(f["formation"])).name, (a, ax.get_ylim()[1]), fontsize=7, va="top")
            ax.plot([], [], "r--", lw=1, label="min_separation_m")
        elif limit is not None:
            ax.axhline(limit, color="r", ls="--", lw=1, label="min_separation_m")
        for b in context.get("breaches", []):
            ax.axvspan(b["from_s"], b["to_s"] + 0.01, color="red", alpha=0.4, zorder=0)
        if context.get("breaches"):
            ax.plot([], [], color="red", alpha=0.4, lw=6, label="breach")
        ax.set_ylim(bottom=0.0)
        ax.legend(fontsize=8, loc="lower right")
    else:
        _nothing(ax, "one helicopter: no pair" if len(ids) == 1 else "no moment at which every helicopter reported")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("closest pair [m]")
    ax.set_title(f"Separation of {len(ids)} helicopters (shaded: formation changes)")
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    return fig
