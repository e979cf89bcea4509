"""Reconfigurations that plan themselves: a safe way from one formation to another.

A change of formation moves every follower's desired values along a quintic
smoothstep (the paper's time-varying formation parameters, end of Section
III), each in its own scheme: an l-alpha follower swings around its leader
on an arc, not along a straight line. Two helicopters can meet on the way
although both formations are well separated. ``plan`` sweeps the change
on the slots' ideal geometry and, when the direct change comes closer than
the new formation's ``min_separation_m``, tries in turn:

1. **reassignment**: the same slots, taken by other helicopters. Which
   helicopter takes which slot solves a linear assignment on the squared
   distance from each helicopter's slot now to each new slot (the group
   leader keeps the path). The assignment that minimises the sum of squared
   distances is the one whose straight moves never cross in the plane, the
   usual reason to choose it; the sweep then checks the arcs actually flown;
2. **height layers** (staging): the helicopters that would meet climb or
   descend to layers ``min_separation_m`` + 1 m apart while holding their
   slots (the first quarter of the time), make the change in their layers
   (the middle half) and come back to one height (the last quarter);
3. both together.

The first plan whose sweep keeps everyone at least ``min_separation_m`` +
``PLAN_MARGIN_M`` apart is chosen (else the first that keeps the limit);
``keep_order`` leaves reassignment out (the file's
helicopters go to the file's slots). When none does, ``PlanError`` says how
close the best one came.

The assignment uses ``scipy.optimize.linear_sum_assignment`` when scipy is
installed. It is not a requirement of the ground station: without it an
exact search over subsets (dynamic programming, fine up to 12 helicopters)
or, beyond that, a greedy assignment improved by pairwise exchanges stands
in. Each candidate is checked by the same sweep, so a weaker assignment can
only cost a layer, never safety.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.config.loader import ConfigError
from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.mav.protocol import Role
from groundstation.formation import Formation, measure, relabel, slot_positions

SAMPLES = 60  # sweep points per stage: a follower moving 10 m in 10 s moves < 0.3 m between two
LAYER_MARGIN_M = 1.0  # layers this much further apart than the limit
# A plan's sweep is the ideal geometry; the helicopters lag it by tenths of a
# metre in a change (measured: 0.6 m in a 6 s swap of a V's arms). A plan
# that keeps this margin too is preferred to one that only keeps the limit.
PLAN_MARGIN_M = 0.5


class PlanError(ConfigError):
    """No plan keeps the helicopters apart; the message gives the best one found."""


@dataclass(frozen=True)
class Stage:
    """Roles sent ``start_s`` after the change begins, each moving over ``duration_s``."""

    start_s: float
    duration_s: float
    roles: dict[int, Role]


@dataclass(frozen=True)
class Plan:
    """A way from one formation to another, with the closest pass it allows."""

    kind: str  # "direct", "reassigned", "height layers", "reassigned, height layers"
    target: Formation  # the new formation as flown (its roles keyed by the helicopter that flies them)
    stages: tuple[Stage, ...]
    closest_m: float
    closest_t_s: float
    closest_pair: tuple[int, int]
    owner: dict[int, int] = field(default_factory=dict)  # the file's system id -> helicopter taking its slot
    layers_m: dict[int, float] = field(default_factory=dict)  # helicopter -> height offset during the change [m, NED]
    tried: tuple[tuple[str, float], ...] = ()  # (kind, closest pass) of every plan swept, in order

    @property
    def duration_s(self) -> float:
        return max((st.start_s + st.duration_s for st in self.stages), default=0.0)

    def describe(self) -> str:
        """One paragraph for the operator: what moves where, and how close it comes."""
        parts = [f"plan: {self.kind}"]
        moved = {k: h for k, h in self.owner.items() if k != h}
        if moved:
            parts.append(
                "slots taken by other helicopters: " + ", ".join(f"{k}'s by {h}" for k, h in sorted(moved.items()))
            )
        layered = {s: z for s, z in self.layers_m.items() if z != 0.0}
        if layered:
            parts.append(
                "height layers: "
                + ", ".join(f"{s} {'up' if z < 0 else 'down'} {abs(z):.1f} m" for s, z in sorted(layered.items()))
            )
        a, b = self.closest_pair
        parts.append(
            f"closest pass {self.closest_m:.2f} m ({a} and {b}, {self.closest_t_s:.1f} s into the change; "
            f"minimum {self.target.min_separation_m:g} m)"
        )
        return "; ".join(parts)


# ---------------------------------------------------------------- the sweep


def _angle_indices(scheme: int) -> tuple[int, ...]:
    return {TRACK: (3,), L_ALPHA: (1, 3), L_L: (2, 3)}[scheme]


def wrap(a: float) -> float:
    """Into [-pi, pi) as the companions wrap a transition's angle (the
    shorter arc; an exact half turn goes the negative way)."""
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


AMBIGUOUS_RAD = math.radians(20.0)  # a turn this close to a half turn may go either way
MAX_AMBIGUOUS = 6  # beyond 2^6 combinations of directions a plan is not judged safe


def sweep(
    structure: Formation,
    start: dict[int, tuple[float, ...]],
    end: dict[int, tuple[float, ...]],
    duration_s: float,
    t0: float = 0.0,
    samples: int = SAMPLES,
) -> tuple[float, float, tuple[int, int]]:
    """The closest two slots come while every role of ``structure`` moves
    from ``start`` to ``end`` desired values as the companions move them
    (quintic smoothstep, angles the shorter way). Returns (distance, time
    from the change's start, pair). A geometry with no triangle is 0 m.

    An angle that turns by nearly half a turn goes whichever way the
    helicopter's start measures (a few degrees of formation error decide):
    every combination of directions is swept and the worst is returned."""
    ids = sorted(structure.roles)
    a0 = {s: np.array(start[s], dtype=float) for s in ids}
    delta = {}
    ambiguous = []
    for s in ids:
        d = np.array(end[s], dtype=float) - a0[s]
        for j in _angle_indices(structure.roles[s].scheme):
            d[j] = wrap(d[j])
            if abs(d[j]) > math.pi - AMBIGUOUS_RAD:
                ambiguous.append((s, j))
        delta[s] = d
    if len(ambiguous) > MAX_AMBIGUOUS:
        return 0.0, t0, (ambiguous[0][0], ambiguous[1][0])
    worst = (math.inf, t0, (0, 0))
    for mask in range(1 << len(ambiguous)):
        flipped = {s: d.copy() for s, d in delta.items()}
        for bit, (s, j) in enumerate(ambiguous):
            if mask >> bit & 1:
                flipped[s][j] -= math.copysign(2 * math.pi, flipped[s][j])
        got = _sweep_once(structure, ids, a0, flipped, duration_s, t0, samples)
        if got[0] < worst[0]:
            worst = got
    return worst


def _sweep_once(structure, ids, a0, delta, duration_s, t0, samples) -> tuple[float, float, tuple[int, int]]:
    best = (math.inf, t0, (0, 0))
    iu = np.triu_indices(len(ids), 1)
    for k in range(samples + 1):
        tau = k / samples
        w = tau * tau * tau * (10 + tau * (-15 + 6 * tau))  # the companions' quintic smoothstep
        roles = {s: Role(r.scheme, r.leaders, tuple(a0[s] + w * delta[s])) for s, r in structure.roles.items()}
        try:
            slots = slot_positions(structure, roles)
        except ConfigError:
            if k == 0:
                # The start is the geometry flown (separated); an l-l slot measured
                # on a straight line of its leaders is a flat triangle, placed or not.
                continue
            return 0.0, t0 + tau * duration_s, (0, 0)
        p = np.array([slots[s] for s in ids])
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)[iu]
        j = int(np.argmin(d))
        if d[j] < best[0]:
            best = (float(d[j]), t0 + tau * duration_s, (ids[iu[0][j]], ids[iu[1][j]]))
    return best


def _desired_at(structure: Formation, slots: dict[int, np.ndarray]) -> dict[int, tuple[float, ...]]:
    """Every role of ``structure`` measured at a geometry of slots."""
    return {s: measure(r, s, slots) for s, r in structure.roles.items()}


# ---------------------------------------------------------------- assignment


def assign(cost: np.ndarray) -> list[int]:
    """Column of each row minimising the total cost (a square matrix)."""
    n = cost.shape[0]
    try:
        from scipy.optimize import linear_sum_assignment
    except ImportError:
        linear_sum_assignment = None
    if linear_sum_assignment is not None:
        rows, cols = linear_sum_assignment(cost)
        return [int(c) for _, c in sorted(zip(rows, cols, strict=True))]
    if n <= 12:
        return _assign_exact(cost)
    return _assign_greedy(cost)


def _assign_exact(cost: np.ndarray) -> list[int]:
    """Dynamic programming over the set of columns used (rows in order): exact, O(n^2 2^n)."""
    n = cost.shape[0]
    full = (1 << n) - 1
    best = np.full(1 << n, math.inf)
    choice = np.zeros(1 << n, dtype=np.int64)
    best[0] = 0.0
    for mask in range(1 << n):
        if not math.isfinite(best[mask]):
            continue
        row = bin(mask).count("1")
        if row == n:
            continue
        for c in range(n):
            if not mask & (1 << c):
                nxt = mask | (1 << c)
                v = best[mask] + cost[row, c]
                if v < best[nxt]:
                    best[nxt] = v
                    choice[nxt] = c
    out = [0] * n
    mask = full
    for row in range(n - 1, -1, -1):
        c = int(choice[mask])
        out[row] = c
        mask &= ~(1 << c)
    return out


def _assign_greedy(cost: np.ndarray) -> list[int]:
    """Cheapest pairs first, then exchanges of two rows' columns while any lowers the total."""
    n = cost.shape[0]
    out = [-1] * n
    used: set[int] = set()
    for flat in np.argsort(cost, axis=None):
        r, c = divmod(int(flat), n)
        if out[r] < 0 and c not in used:
            out[r] = c
            used.add(c)
    improved = True
    while improved:
        improved = False
        for i in range(n):
            for j in range(i + 1, n):
                a, b = out[i], out[j]
                if cost[i, b] + cost[j, a] < cost[i, a] + cost[j, b] - 1e-12:
                    out[i], out[j] = b, a
                    improved = True
    return out


def reassignment(old: Formation, new: Formation) -> dict[int, int]:
    """The file's system id -> helicopter that takes its slot: least total
    squared distance from each helicopter's slot in ``old`` to its new one;
    the group leader keeps the path (its slot is the new leader's)."""
    old_slots = slot_positions(old)
    new_slots = slot_positions(new)
    helis = sorted(s for s in old_slots if s != new.leader)
    places = sorted(s for s in new_slots if s != new.leader)
    owner = {new.leader: old.leader}
    if old.leader != new.leader:
        helis = sorted(s for s in old_slots if s != old.leader)
    cost = np.array([[float(np.sum((old_slots[h] - new_slots[k]) ** 2)) for k in places] for h in helis])
    for row, col in enumerate(assign(cost)):
        owner[places[col]] = helis[row]
    return owner


# ---------------------------------------------------------------- plans


def _roles_of(structure: Formation, desired: dict[int, tuple[float, ...]], duration_s: float) -> dict[int, Role]:
    return {
        s: Role(r.scheme, r.leaders, tuple(float(v) for v in desired[s]), duration_s)
        for s, r in structure.roles.items()
    }


def _direct(old: Formation, target: Formation, duration_s: float) -> tuple[tuple[Stage, ...], tuple]:
    start = _desired_at(target, slot_positions(old))
    end = {s: r.desired for s, r in target.roles.items()}
    closest = sweep(target, start, end, duration_s)
    return (Stage(0.0, duration_s, _roles_of(target, end, duration_s)),), closest


def _layered(
    old: Formation, target: Formation, layers: dict[int, float], duration_s: float
) -> tuple[tuple[Stage, ...], tuple]:
    """Climb (or descend) to the layers holding the old slots, change in the
    layers, come back to one height: a quarter, a half, a quarter of the time."""
    old_slots = slot_positions(old)
    new_slots = slot_positions(target)
    up = {s: np.array([0.0, 0.0, layers.get(s, 0.0)]) for s in target.roles}
    a = _desired_at(target, {s: p + up[s] for s, p in old_slots.items()})
    b = _desired_at(target, {s: p + up[s] for s, p in new_slots.items()})
    c = {s: r.desired for s, r in target.roles.items()}
    start = _desired_at(target, old_slots)
    q, h = 0.25 * duration_s, 0.5 * duration_s
    parts = [sweep(target, start, a, q), sweep(target, a, b, h, q), sweep(target, b, c, q, q + h)]
    stages = (
        Stage(0.0, q, _roles_of(target, a, q)),
        Stage(q, h, _roles_of(target, b, h)),
        Stage(q + h, q, _roles_of(target, c, q)),
    )
    return stages, min(parts, key=lambda p: p[0])


def _layer_heights(old: Formation, target: Formation, duration_s: float) -> dict[int, float]:
    """Layers for the helicopters that meet: whenever the change in layers
    brings a pair too close, one of them (not the group leader) moves to the
    next free layer (up first, then down, alternating)."""
    step = target.min_separation_m + LAYER_MARGIN_M
    levels = [-step, step, -2 * step, 2 * step, -3 * step, 3 * step]
    layers = dict.fromkeys(target.roles, 0.0)
    for _ in range(len(target.roles)):
        _, (d, _, (a, b)) = _layered(old, target, layers, duration_s)
        if d >= target.min_separation_m + PLAN_MARGIN_M or a not in layers:
            break  # apart enough, or a geometry that no layer mends (no triangle for an l-l slot)
        # The follower of the pair with the fewest helicopters behind it moves:
        # its followers in l-alpha links inherit a height change.
        movable = [s for s in (b, a) if s != target.leader and layers[s] == 0.0]
        if not movable:
            movable = [s for s in (b, a) if s != target.leader]
        if not movable:
            break
        s = movable[0]
        taken = {layers[o] for o in (a, b) if o != s}
        layers[s] = next((z for z in levels if z not in taken and z != layers[s]), layers[s])
    return layers


def plan(old: Formation, new: Formation, duration_s: float, keep_order: bool = False) -> Plan:
    """The first safe plan of: direct, reassigned, height layers, both
    (``keep_order``: only direct and height layers). PlanError when none is."""
    if set(old.roles) != set(new.roles):
        raise ConfigError(f"{new.file}: its helicopters {sorted(new.roles)} are not the flight's {sorted(old.roles)}")
    limit = new.min_separation_m
    candidates: list[tuple[str, Formation, dict[int, int]]] = [("direct", new, {s: s for s in new.roles})]
    tried: list[tuple[str, float]] = []
    best: Plan | None = None

    def consider(kind: str, target: Formation, owner: dict[int, int], layers: dict[int, float]) -> Plan:
        nonlocal best
        if layers:
            stages, (d, t, pair) = _layered(old, target, layers, duration_s)
        else:
            stages, (d, t, pair) = _direct(old, target, duration_s)
        tried.append((kind, d))
        p = Plan(kind, target, stages, d, t, pair, owner, layers)
        if best is None or d > best.closest_m:
            best = p
        return p

    plans = [consider("direct", new, candidates[0][2], {})]
    if plans[0].closest_m >= limit + PLAN_MARGIN_M:
        return _with_tried(plans[0], tried)  # the usual case: nothing more to compute
    if not keep_order:
        owner = reassignment(old, new)
        if any(k != h for k, h in owner.items()):
            candidates.append(("reassigned", relabel(new, owner), owner))
            plans.append(consider("reassigned", candidates[-1][1], owner, {}))
            if plans[-1].closest_m >= limit + PLAN_MARGIN_M:
                return _with_tried(plans[-1], tried)
    for kind, target, owner in candidates:
        layers = _layer_heights(old, target, duration_s)
        name = "height layers" if kind == "direct" else "reassigned, height layers"
        plans.append(consider(name, target, owner, layers))
        if plans[-1].closest_m >= limit + PLAN_MARGIN_M:
            return _with_tried(plans[-1], tried)
    for p in plans:  # none with the margin: the first that keeps the limit
        if p.closest_m >= limit:
            return _with_tried(p, tried)
    assert best is not None
    a, b = best.closest_pair
    what = f"brings helicopters {a} and {b} to {best.closest_m:.2f} m" if a else "passes a slot with no triangle"
    raise PlanError(
        f"{new.file}: no safe plan from {Path(old.file).name}: the best ({best.kind}) {what} "
        f"({best.closest_t_s:.1f} s into the change), below min_separation_m = {limit:g}; tried "
        + ", ".join(f"{k} ({d:.2f} m)" for k, d in tried)
        + "; a longer transition does not help (the paths are the same), a larger spacing does"
    )


def _with_tried(p: Plan, tried: list[tuple[str, float]]) -> Plan:
    return Plan(
        p.kind, p.target, p.stages, p.closest_m, p.closest_t_s, p.closest_pair, p.owner, p.layers_m, tuple(tried)
    )


def switch_roles(old: Formation, p: Plan) -> dict[int, Role]:
    """For a change taken at an exact simulated time (a scenario's schedule):
    the helicopters whose scheme or leaders change take the new ones at once
    (no transition), holding the old slots measured in them; the plan's
    first stage then moves from there. A companion that measured its start
    itself would read its leaders' states at whatever moment its role came:
    this way every number is known before the flight."""
    old_slots = slot_positions(old)
    out = {}
    for s, r in p.target.roles.items():
        o = old.roles[s]
        if (o.scheme, o.leaders) != (r.scheme, r.leaders):
            out[s] = Role(r.scheme, r.leaders, measure(r, s, old_slots), 0.0)
    return out


@dataclass(frozen=True)
class ScheduledChange:
    """One entry of a scenario's schedule, planned: from ``before`` (as flown)
    to ``plan.target`` at simulated time ``at_s``."""

    at_s: float
    file: str
    before: Formation
    plan: Plan

    def timed_roles(self) -> list[tuple[float, int, Role]]:
        """(simulated s, helicopter, role): the switch of scheme or leaders at
        once, then each stage at its time."""
        out = [(self.at_s, s, r) for s, r in sorted(switch_roles(self.before, self.plan).items())]
        for st in self.plan.stages:
            out += [(self.at_s + st.start_s, s, r) for s, r in sorted(st.roles.items())]
        return out


def plan_schedule(scenario, formation: Formation) -> list[ScheduledChange]:
    """Every change of ``scenario.schedule`` planned in turn, each from the
    formation the one before leaves (PlanError / ConfigError naming the entry)."""
    from groundstation.formation import load_formation

    out = []
    current = formation
    for i, entry in enumerate(scenario.schedule):
        where = f"{scenario.file}: schedule[{i}]"
        try:
            new = load_formation(entry.formation, scenario.sysids, Path(scenario.file).parent)
            p = plan(current, new, entry.transition_s, keep_order=entry.keep_order)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        out.append(ScheduledChange(entry.at_s, str(new.file), current, p))
        current = p.target
    return out


def timed_roles_document(changes: list[ScheduledChange]) -> dict[str, list[dict]]:
    """What ``heliform-companion --timed-roles`` reads: per helicopter, its
    roles in time order."""
    doc: dict[str, list[dict]] = {}
    for ch in changes:
        for t, s, r in ch.timed_roles():
            doc.setdefault(str(s), []).append(
                {
                    "t_s": t,
                    "scheme": r.scheme,
                    "leaders": list(r.leaders),
                    "desired": [float(v) for v in r.desired],
                    "transition_s": r.transition_s,
                }
            )
    return doc


__all__ = [
    "Plan",
    "PlanError",
    "ScheduledChange",
    "Stage",
    "assign",
    "plan",
    "plan_schedule",
    "reassignment",
    "sweep",
    "switch_roles",
    "timed_roles_document",
]
