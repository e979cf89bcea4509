"""The two figures of a flight, from its tlog alone (``heliform-gcs plot``).

* ``trajectories.png``: the helicopters' 3-D paths (as Fig. 4 of the paper),
  from LOCAL_POSITION_NED, height up.
* ``errors.png``: each follower's four formation parameters against their
  desired values over simulated time, both from the companions' status:
  the desired values ``d1``..``d4`` (moving during a reconfiguration) and
  desired + error ``e1``..``e4``. A change of role (scheme or leaders)
  changes what the four parameters are: it is marked with a vertical line.
* ``plan.png``: the flight seen from above, east to the right and north up,
  with the formation drawn every few seconds -- each helicopter a dot, each
  leader link a line, as the companions reported their leaders then (the
  manner of the paper's Fig. 4, legible with 48 helicopters).
* ``separation.png``: the closest pair of helicopters over time against the
  formation's ``min_separation_m`` (from the run folder's summary or flight
  file, when there), the formation changes shaded, breaches in red.
* ``rows.png`` (a mesh of two rows or more, from the summary's ``rows``):
  each row's peak and RMS error to its own leaders, and the amplification.

Needs matplotlib (the ``plot`` extra).
"""

from __future__ import annotations

import contextlib
import math
import threading
from pathlib import Path

import numpy as np

from companion.core.formation import L_ALPHA, L_L, TRACK
from groundstation.analysis import flight_messages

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


def render(tlog: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write both figures into ``out_dir`` (created if missing; default: the
    tlog's folder). TlogError for a file that is not a tlog with flight data."""
    tlog = Path(tlog)
    messages = flight_messages(tlog)
    out_dir = Path(out_dir) if out_dir is not None else tlog.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: dict[int, list] = {}
    for _, m in messages:
        if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcComponent() == 1:
            paths.setdefault(m.get_srcSystem(), []).append((m.time_boot_ms, m.x, m.y, m.z))
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    for s, rows in sorted(paths.items()):
        a = np.array(sorted(rows))
        ax.plot(a[:, 2], a[:, 1], -a[:, 3], label=f"helicopter {s}")
        ax.scatter(a[-1, 2], a[-1, 1], -a[-1, 3], s=12)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("height [m]")
    ax.set_title("Formation flight")
    ax.legend(loc="upper left", fontsize=8)
    traj = out_dir / "trajectories.png"
    fig.savefig(traj, dpi=110, bbox_inches="tight")
    plt.close(fig)

    names = ("e1", "e2", "e3", "e4", "d1", "d2", "d3", "d4", "role", "lead1", "lead2")
    status: dict[int, dict[str, dict[int, float]]] = {}
    for _, m in messages:
        if m.get_type() in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT") and m.name in names:
            status.setdefault(m.get_srcSystem(), {}).setdefault(m.name, {})[m.time_boot_ms] = m.value
    followers = []
    for s in sorted(status):
        series = status[s]
        if not all(k in series for k in names[:9]):
            continue
        ms = sorted(set.intersection(*(set(series[k]) for k in names[:9])))
        if not ms:
            continue
        t = np.array(ms) / 1000.0
        e = np.array([[series[k][i] for k in names[:4]] for i in ms])
        d = np.array([[series[k][i] for k in names[4:8]] for i in ms])
        role = np.array(
            [(series["role"][i], series.get("lead1", {}).get(i, 0), series.get("lead2", {}).get(i, 0)) for i in ms]
        )
        scheme = int(role[-1, 0])
        if scheme == TRACK or scheme not in ANGLES:  # the leader, or no role yet (stopped before its roles)
            continue
        changes = t[1:][np.any(role[1:] != role[:-1], axis=1)]
        followers.append((s, scheme, t, d, d + e, changes))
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
    for row, (s, scheme, t, desired, actual, changes) in enumerate(followers):
        for j in range(4):
            conv = math.degrees if j in ANGLES[scheme] else (lambda v: v)
            ax = axes[row, j]
            for tc in changes:
                ax.axvline(tc, color="0.6", lw=0.8)
            ax.plot(t, [conv(v) for v in actual[:, j]], lw=1, label="flown")
            ax.plot(t, [conv(v) for v in desired[:, j]], "k--", lw=0.8, label="desired")
            ax.set_ylabel(f"{s}: {LABELS[scheme][j]}", fontsize=8)
            if row == len(followers) - 1:
                ax.set_xlabel("t [s]")
            if row == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.suptitle("Formation parameters against their desired values", y=1.0 - 0.12 / height, va="top")
    err = out_dir / "errors.png"
    fig.savefig(err, dpi=100)
    plt.close(fig)
    t, pos, ids = positions(messages)
    context = _flight_context(tlog.parent)
    plan = plan_view(plt, t, pos, ids, leader_links(messages), out_dir / "plan.png")
    sep = separation_plot(plt, t, pos, ids, context, out_dir / "separation.png")
    out = [traj, err, plan, sep]
    if len(context.get("rows") or []) > 1:  # a mesh: its row-by-row errors (summary.json)
        out.append(rows_plot(plt, context["rows"], out_dir / "rows.png"))
    return out


def rows_plot(plt, rows: list[dict], path: Path) -> Path:
    """Peak and RMS error of each row after convergence, against its own
    leaders, with the amplification from the row ahead (the summary's rows)."""
    r = [row["row"] for row in rows]
    peak = [row.get("peak_m") or 0.0 for row in rows]
    rms = [row.get("rms_m") or 0.0 for row in rows]
    fig, ax = plt.subplots(figsize=(max(5, 0.6 * len(r) + 3), 3.8))
    x = np.arange(len(r))
    ax.bar(x - 0.2, peak, 0.4, label="peak after convergence")
    ax.bar(x + 0.2, rms, 0.4, label="RMS after convergence")
    for k, row in enumerate(rows):
        amp = row.get("amplification")
        if amp is not None:
            ax.annotate(f"x{amp:.2f}", (x[k] - 0.2, peak[k]), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [f"{v}\n({len(row['helicopters'])})" for v, row in zip(r, rows, strict=True)])
    ax.set_xlabel("row (helicopters in it)")
    ax.set_ylabel("error to its own leaders [m]")
    ax.set_title("Row by row: peak error and its amplification from the row ahead")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(True, axis="y", lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def positions(messages) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Times [s] at which every vehicle reported LOCAL_POSITION_NED, and the
    positions (T, n, 3) NED [m] then, vehicles in system id order."""
    by: dict[int, dict[int, tuple[float, float, float]]] = {}
    for _, m in messages:
        if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcComponent() == 1:
            by.setdefault(m.get_srcSystem(), {})[m.time_boot_ms] = (m.x, m.y, m.z)
    ids = sorted(by)
    common = sorted(set.intersection(*(set(v) for v in by.values()))) if by else []
    pos = np.array([[by[s][ms] for s in ids] for ms in common]).reshape(len(common), len(ids), 3)
    return np.array(common) / 1000.0, pos, ids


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


def plan_view(plt, t, pos, ids, links, path: Path) -> Path:
    """Top-down plan: paths, and the formation every few seconds with its leader links."""
    n = len(ids)
    fig, ax = plt.subplots(figsize=(9, 9))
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
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _every(snaps: np.ndarray) -> str:
    return f"{snaps[1] - snaps[0]:g}" if len(snaps) > 1 else "-"


def separation_plot(plt, t, pos, ids, context: dict, path: Path) -> Path:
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
        ax.legend(fontsize=8, loc="upper right")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("closest pair [m]")
    ax.set_title(f"Separation of {len(ids)} helicopters (shaded: formation changes)")
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
