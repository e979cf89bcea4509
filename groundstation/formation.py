"""Formation files: a mesh of triangular cells, in metres and degrees.

    schema: heliform/formation/1
    name: triangle of six
    min_separation_m: 2.0
    helicopters:
      1: {role: leader}                                   # tracks the path
      2: {scheme: l-alpha, leader: 1, l_m: 4, alpha_deg: -150, z_m: 0, yaw_deg: 0}
      5: {scheme: l-l, leaders: [2, 3], l1_m: 4, l2_m: 4, beta_deg: 90, yaw_deg: 0}

Validated before anything flies: every id is a helicopter of the scenario,
exactly one group leader, every follower reaches it through its leaders
(no cycles), l-l has two distinct leaders, nobody leads itself, every l-l
triangle exists, and no two slots are closer than ``min_separation_m``.
Each error is one ``ConfigError`` naming the file and the entry.

``slots`` places every helicopter's control point in the group leader's
frame (leader at the origin heading north), from the roles alone; the
separation check and the reconfiguration planner use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.config.loader import ConfigError, Section, load_yaml
from companion.config.scenario import DEFAULT_MIN_SEPARATION_M
from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.mav.protocol import Role

SCHEMA = "heliform/formation/1"


@dataclass(frozen=True)
class Formation:
    name: str
    file: str
    min_separation_m: float
    leader: int
    roles: dict[int, Role]  # every helicopter, the leader's a TRACK role

    def order(self) -> list[int]:
        """System ids leaders first (a topological order of the mesh)."""
        done: list[int] = [self.leader]
        pending = [s for s in self.roles if s != self.leader]
        while pending:
            for s in list(pending):
                if all(ld in done for ld in self.roles[s].leaders):
                    done.append(s)
                    pending.remove(s)
        return done


def _role(entry: Section, sysid: int) -> Role | None:
    """None for the group leader."""
    if entry.has("role"):
        entry.string("role", choices=("leader",))
        off = entry.section("offset_m", {"x": 0.0, "y": 0.0, "z": 0.0})
        x, y, z = off.number("x", 0.0), off.number("y", 0.0), off.number("z", 0.0)
        off.done()
        yaw = math.radians(entry.number("yaw_deg", 0.0))
        entry.done()
        return Role(TRACK, (), (x, y, z, yaw))
    scheme = entry.string("scheme", choices=("l-alpha", "l-l"))
    if scheme == "l-alpha":
        leader = entry.integer("leader")
        if leader == sysid:
            raise entry.error(f"helicopter {sysid} cannot lead itself", "leader")
        l_m = entry.number("l_m", above=0.0)
        role = Role(
            L_ALPHA,
            (leader,),
            (
                l_m,
                math.radians(entry.number("alpha_deg")),
                entry.number("z_m", 0.0),
                math.radians(entry.number("yaw_deg", 0.0)),
            ),
        )
    else:
        raw = entry.raw("leaders")
        if (
            not isinstance(raw, list)
            or len(raw) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in raw)
        ):
            raise entry.error("l-l needs a list of two leader system ids", "leaders")
        if raw[0] == raw[1]:
            raise entry.error(f"l-l needs two distinct leaders, got {raw[0]} twice", "leaders")
        if sysid in raw:
            raise entry.error(f"helicopter {sysid} cannot lead itself", "leaders")
        role = Role(
            L_L,
            (raw[0], raw[1]),
            (
                entry.number("l1_m", above=0.0),
                entry.number("l2_m", above=0.0),
                math.radians(entry.number("beta_deg")),
                math.radians(entry.number("yaw_deg", 0.0)),
            ),
        )
    entry.done()
    return role


def parse_formation(data: Any, file: str | Path, sysids: tuple[int, ...] | None = None) -> Formation:
    top = Section(data, file)
    top.string("schema", choices=(SCHEMA,))
    name = top.string("name", Path(str(file)).stem)
    min_sep = top.number("min_separation_m", DEFAULT_MIN_SEPARATION_M, above=0.0)
    heli = top.section("helicopters")
    roles: dict[int, Role] = {}
    leader = None
    for key in list(heli.data):
        entry_name = str(key)
        try:
            sysid = int(key)
        except (TypeError, ValueError):
            raise heli.error("helicopters are keyed by their system id (an integer)", entry_name) from None
        if sysids is not None and sysid not in sysids:
            raise heli.error(f"system id {sysid} is not a helicopter of the scenario ({list(sysids)})", entry_name)
        role = _role(heli.section(key), sysid)
        if role is None or role.scheme == TRACK:
            if leader is not None:
                raise heli.error(f"a second group leader (already {leader})", entry_name)
            leader = sysid
        roles[sysid] = role
    heli.done()
    top.done()
    where = f"{file}: helicopters"
    if leader is None:
        raise ConfigError(f"{where}: no group leader (one entry needs role: leader)")
    for sysid, role in roles.items():
        for ld in role.leaders:
            if ld not in roles:
                raise ConfigError(f"{where}.{sysid}: leader {ld} is not in the formation")
    if sysids is not None:
        missing = [s for s in sysids if s not in roles]
        if missing:
            raise ConfigError(f"{where}: helicopters {missing} of the scenario have no role")
    formation = Formation(name, str(file), min_sep, leader, roles)
    _check_acyclic(formation, where)
    slots = slot_positions(formation, where=where)
    _check_separation(formation, slots, where)
    return formation


def _check_acyclic(f: Formation, where: str) -> None:
    state: dict[int, int] = {}

    def visit(s: int, chain: list[int]) -> None:
        if state.get(s) == 2:
            return
        if state.get(s) == 1:
            cycle = [*chain[chain.index(s) :], s]
            raise ConfigError(f"{where}.{s}: leader cycle {' -> '.join(map(str, cycle))}")
        state[s] = 1
        for ld in f.roles[s].leaders:
            visit(ld, [*chain, s])
        state[s] = 2

    for s in f.roles:
        visit(s, [])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def place(role: Role, leaders: list[np.ndarray], where: str = "", sysid: int = 0) -> np.ndarray:
    """A slot's control point from its leaders' slots (NED, leader heading north)."""
    if role.scheme == L_ALPHA:
        l_m, alpha, z, _ = role.desired
        return leaders[0] + np.array([l_m * math.cos(alpha), l_m * math.sin(alpha), z])
    l13, l23, beta, _ = role.desired
    p1, p2 = leaders
    c = p2 - p1
    l12 = float(np.linalg.norm(c))
    if l12 <= 0 or not (l13 + l23 > l12 and l13 + l12 > l23 and l23 + l12 > l13):
        raise ConfigError(
            f"{where}.{sysid}: no triangle has sides {l13:g}, {l23:g} m and the leaders' "
            f"{l12:g} m (triangle inequality)"
        )
    ch = c / l12
    n = _unit(np.cross([0.0, 0.0, 1.0], ch))
    m = np.cross(ch, n)
    a = (l13 * l13 - l23 * l23 + l12 * l12) / (2 * l12)
    rho = math.sqrt(max(l13 * l13 - a * a, 0.0))
    return p1 + a * ch + rho * (math.cos(beta) * m + math.sin(beta) * n)


def slot_positions(f: Formation, roles: dict[int, Role] | None = None, where: str = "") -> dict[int, np.ndarray]:
    """Every helicopter's slot (its control point) with the leader at the origin."""
    roles = roles or f.roles
    out = {f.leader: np.zeros(3)}
    for s in f.order():
        if s == f.leader:
            continue
        out[s] = place(roles[s], [out[ld] for ld in roles[s].leaders], where, s)
    return out


def _check_separation(f: Formation, slots: dict[int, np.ndarray], where: str) -> None:
    ids = sorted(slots)
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            d = float(np.linalg.norm(slots[a] - slots[b]))
            if d < f.min_separation_m:
                raise ConfigError(
                    f"{where}.{b}: its slot is {d:.2f} m from helicopter {a}'s, closer than "
                    f"min_separation_m = {f.min_separation_m:g}"
                )


def load_formation(path: str | Path, sysids: tuple[int, ...] | None = None, base: Path | None = None) -> Formation:
    p = Path(path)
    if not p.is_absolute() and base is not None and not p.exists():
        p = base / p
    return parse_formation(load_yaml(p), p, sysids)


def formation_of(scenario) -> Formation:
    """The scenario's formation (a file next to it, or inline)."""
    if scenario.formation is None:
        raise ConfigError(f"{scenario.file}: formation: the scenario has no formation")
    if isinstance(scenario.formation, dict):
        return parse_formation(scenario.formation, f"{scenario.file} (formation)", scenario.sysids)
    return load_formation(scenario.formation, scenario.sysids, Path(scenario.file).parent)


# ---------------------------------------------------------------- transitions


def plan_transition(old: Formation, new: Formation, duration_s: float, samples: int = 50) -> tuple[float, tuple]:
    """The smallest distance between any two slots while every role moves
    from ``old`` to ``new`` as the companions do (desired values along a
    quintic smoothstep, angles the shorter way; a new scheme starts from
    the old geometry measured in it). Returns (min distance, (time, a, b))."""
    start_slots = slot_positions(old)
    start_roles = {}
    for s, r in new.roles.items():
        start_roles[s] = Role(r.scheme, r.leaders, measure(r, s, start_slots))
    worst = (math.inf, (0.0, 0, 0))
    for k in range(samples + 1):
        tau = k / samples
        w = tau * tau * tau * (10 + tau * (-15 + 6 * tau))
        roles = {}
        for s, r in new.roles.items():
            a0 = np.array(start_roles[s].desired)
            a1 = np.array(r.desired)
            d = a1 - a0
            for j in _angle_indices(r.scheme):
                d[j] = math.remainder(d[j], 2 * math.pi)
            roles[s] = Role(r.scheme, r.leaders, tuple(a0 + w * d))
        try:
            slots = slot_positions(new, roles)
        except ConfigError:
            return 0.0, (tau * duration_s, 0, 0)
        ids = sorted(slots)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                dist = float(np.linalg.norm(slots[a] - slots[b]))
                if dist < worst[0]:
                    worst = (dist, (tau * duration_s, a, b))
    return worst


def _angle_indices(scheme: int) -> tuple[int, ...]:
    return {TRACK: (3,), L_ALPHA: (1, 3), L_L: (2, 3)}[scheme]


def measure(role: Role, sysid: int, slots: dict[int, np.ndarray]) -> tuple[float, float, float, float]:
    """The role's outputs at a geometry of slots (all headings north)."""
    p = slots[sysid]
    if role.scheme == TRACK:
        return (0.0, 0.0, 0.0, role.desired[3])
    if role.scheme == L_ALPHA:
        r = p - slots[role.leaders[0]]
        return (math.hypot(r[0], r[1]), math.atan2(r[1], r[0]), r[2], role.desired[3])
    p1, p2 = slots[role.leaders[0]], slots[role.leaders[1]]
    a = p - p1
    ch = _unit(p2 - p1)
    n = np.cross([0.0, 0.0, 1.0], ch)
    m = np.cross(ch, n)
    return (float(np.linalg.norm(a)), float(np.linalg.norm(p - p2)), math.atan2(a @ n, a @ m), role.desired[3])


def relabel(f: Formation, owner: dict[int, int], name: str | None = None) -> Formation:
    """The same slots flown by other helicopters: ``owner`` maps each system
    id of ``f`` to the helicopter that takes its slot (a permutation), and
    every role's leaders are renamed alike."""
    roles = {owner[s]: Role(r.scheme, tuple(owner[ld] for ld in r.leaders), r.desired) for s, r in f.roles.items()}
    return Formation(name or f.name, f.file, f.min_separation_m, owner[f.leader], roles)


# ---------------------------------------------------------------- generated formations

SHAPES = ("triangle", "v", "line", "grid", "circle")


def _generated_slots(shape: str, n: int, spacing: float) -> tuple[list[np.ndarray], list[tuple[int, ...]]]:
    """Slot k's control point (leader frame: north ahead, east right) and the
    indices of its leaders (one: l-alpha, two: l-l; slot 0 is the leader)."""
    pts: list[np.ndarray] = [np.zeros(3)]
    links: list[tuple[int, ...]] = [()]
    if shape == "line":  # a column astern, each behind the one ahead
        for k in range(1, n):
            pts.append(np.array([-k * spacing, 0.0, 0.0]))
            links.append((k - 1,))
    elif shape == "v":  # two arms opening backwards at 45 deg, alternating left and right
        c = spacing * math.sqrt(0.5)
        last = {-1: 0, 1: 0}
        for k in range(1, n):
            side = -1 if k % 2 else 1
            depth = (k + 1) // 2
            pts.append(np.array([-depth * c, side * depth * c, 0.0]))
            links.append((last[side],))
            last[side] = k
    elif shape == "triangle":
        # Rows of a triangular mesh. Inner slots hold l-l links to their two
        # neighbours ahead. The first row's two follow the leader (l-alpha);
        # every later row's ends hold an l-l link to the end ahead and its
        # inner neighbour, not an l-alpha link to the end alone: an l-alpha
        # slot swings with its leader's heading, and down a deep mesh in a
        # turn those swings add up (docs/string_stability.md measures both).
        h = spacing * math.sqrt(3.0) / 2.0
        index = {(0, 0): 0}
        r = 1
        while len(pts) < n:
            for i in range(r + 1):
                if len(pts) == n:
                    break
                index[(r, i)] = len(pts)
                pts.append(np.array([-r * h, (i - r / 2.0) * spacing, 0.0]))
                if i == 0:
                    links.append((index[(r - 1, 0)],) if r < 2 else (index[(r - 1, 0)], index[(r - 1, 1)]))
                elif i == r:
                    end = index[(r - 1, r - 1)]
                    links.append((end,) if r < 2 else (end, index[(r - 1, r - 2)]))
                else:
                    links.append((index[(r - 1, i - 1)], index[(r - 1, i)]))
            r += 1
    elif shape == "grid":  # rows abreast, the leader in the middle of the first; each behind the one ahead
        width = max(1, math.ceil(math.sqrt(n)))
        cols = [0, *[c for j in range(1, width) for c in (j, -j)][: width - 1]]
        cols.sort(key=lambda c: (abs(c), c))
        index: dict[tuple[int, int], int] = {}
        row = 0
        while len(pts) < n or row == 0:
            for c in cols:
                if (row, c) == (0, 0):
                    index[(0, 0)] = 0
                    continue
                if len(pts) == n:
                    break
                index[(row, c)] = len(pts)
                pts.append(np.array([-row * spacing, c * spacing, 0.0]))
                if row == 0:
                    links.append((index[(0, c - 1 if c > 0 else c + 1)],))
                else:
                    links.append((index[(row - 1, c)],))
            row += 1
    elif shape == "circle":  # on a circle behind the leader, neighbours spacing apart, chained down both sides
        radius = spacing / (2.0 * math.sin(math.pi / n)) if n > 1 else 0.0
        prev = {-1: 0, 1: 0}
        for k in range(1, n):
            side = -1 if k % 2 else 1
            step = (k + 1) // 2
            theta = 2.0 * math.pi * step / n
            pts.append(np.array([-radius * (1 - math.cos(theta)), side * radius * math.sin(theta), 0.0]))
            links.append((prev[side],))
            prev[side] = k
    else:
        raise ConfigError(f"unknown shape {shape!r} (choose from {', '.join(SHAPES)})")
    return pts, links


def generate_formation(shape: str, n: int, spacing_m: float, min_separation_m: float | None = None) -> dict:
    """A formation document of ``n`` helicopters (system ids 1..n, 1 the
    group leader) in ``shape`` with neighbours ``spacing_m`` apart; every
    desired value is measured from the slots, so the file places them
    exactly. Validated by ``parse_formation`` before it is returned."""
    if not 2 <= n <= 250:
        raise ConfigError(f"--n {n}: a formation has 2..250 helicopters")
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise ConfigError(f"--spacing {spacing_m:g}: must be a distance > 0 in m")
    limit = spacing_m / 2.0 if min_separation_m is None else min_separation_m
    pts, links = _generated_slots(shape, n, spacing_m)
    ids = list(range(1, n + 1))
    slots = {ids[k]: pts[k] for k in range(n)}
    helis: dict[int, dict] = {1: {"role": "leader"}}
    for k in range(1, n):
        leaders = tuple(ids[j] for j in links[k])
        if len(leaders) == 1:
            l_m, alpha, z, _ = measure(Role(L_ALPHA, leaders, (0.0, 0.0, 0.0, 0.0)), ids[k], slots)
            helis[ids[k]] = {
                "scheme": "l-alpha",
                "leader": leaders[0],
                "l_m": round(float(l_m), 6),
                "alpha_deg": round(math.degrees(float(alpha)), 6),
                "z_m": round(float(z), 6),
                "yaw_deg": 0,
            }
        else:
            l1, l2, beta, _ = measure(Role(L_L, leaders, (0.0, 0.0, 0.0, 0.0)), ids[k], slots)
            helis[ids[k]] = {
                "scheme": "l-l",
                "leaders": list(leaders),
                "l1_m": round(float(l1), 6),
                "l2_m": round(float(l2), 6),
                "beta_deg": round(math.degrees(float(beta)), 6),
                "yaw_deg": 0,
            }
    doc = {
        "schema": SCHEMA,
        "name": f"{shape} of {n}, {spacing_m:g} m spacing",
        "min_separation_m": float(limit),
        "helicopters": helis,
    }
    parse_formation(doc, f"generated {shape} of {n}", tuple(ids))
    return doc


def start_positions(
    f: Formation, north_m: float = 0.0, east_m: float = 0.0, down_m: float = -10.0
) -> list[dict[str, float]]:
    """A scenario's ``vehicles:`` entries near the slots (the leader at the
    given point heading north): each off its slot by a fixed pattern of up
    to 0.6 m horizontally and 0.3 m in height (an initial formation error,
    as in the paper's Section V), shrunk where it would bring two closer
    than the formation's limit."""
    slots = slot_positions(f)
    ids = sorted(slots)
    for scale in (1.0, 0.5, 0.25, 0.0):
        out = {}
        for k, s in enumerate(ids):
            off = (
                np.zeros(3)
                if s == f.leader
                else scale * np.array([0.6 * math.cos(2.4 * k), 0.6 * math.sin(2.4 * k), 0.3 * (-1) ** k])
            )
            out[s] = slots[s] + off + np.array([north_m, east_m, down_m])
        closest = min(
            (float(np.linalg.norm(out[a] - out[b])) for i, a in enumerate(ids) for b in ids[i + 1 :]), default=math.inf
        )
        if closest >= f.min_separation_m:
            break
    return [
        {
            "sysid": s,
            "north_m": round(float(out[s][0]), 3),
            "east_m": round(float(out[s][1]), 3),
            "down_m": round(float(out[s][2]), 3),
            "yaw_deg": 0,
        }
        for s in ids
    ]
