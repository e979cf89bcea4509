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
    min_sep = top.number("min_separation_m", 1.5, above=0.0)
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
