"""The two figures of a flight, from its tlog alone (``heliform-gcs plot``).

* ``trajectories.png``: the helicopters' 3-D paths (as Fig. 4 of the paper),
  from LOCAL_POSITION_NED, height up.
* ``errors.png``: each follower's four formation parameters against their
  desired values over simulated time, both from the companions' status:
  the desired values ``d1``..``d4`` (moving during a reconfiguration) and
  desired + error ``e1``..``e4``. A change of role (scheme or leaders)
  changes what the four parameters are: it is marked with a vertical line.

Needs matplotlib (the ``plot`` extra).
"""

from __future__ import annotations

import math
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
    fig, axes = plt.subplots(max(len(followers), 1), 4, figsize=(14, 2.2 * max(len(followers), 1)), squeeze=False)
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
    fig.suptitle("Formation parameters against their desired values")
    fig.tight_layout()
    err = out_dir / "errors.png"
    fig.savefig(err, dpi=100)
    plt.close(fig)
    return [traj, err]
