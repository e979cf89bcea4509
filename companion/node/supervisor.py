"""Roles, holds and faults of one companion: a state machine, no sockets, no clock.

Everything it decides comes in as an argument: the simulated (vehicle) time
``t`` for what changes the numerics (when a hold may end), and a wall time
``now`` only for what is liveness (how often to repeat a mode request). A
lockstep flight then takes the same decisions however fast its processes
run.

States (``cstate`` in the status report, ``companion.mav.protocol``):

* ``WAITING`` -- no role yet, or a role whose first solve has not come;
* ``FLYING`` -- the controller flies the vehicle (OFFBOARD);
* ``HOLD_LEADER_LOST`` -- a leader's data went stale: the vehicle's own
  hover-hold until it is fresh again, then a restart of the controller;
* ``HOLD_REINIT`` -- the controller failed (a non-finite or exploding
  residual, or an exception): hover-hold, the controller reset, and a
  rejoin after ``REINIT_HOLD_S`` of simulated time;
* ``VEHICLE_LOST`` -- no state from the vehicle: reported, retried.

Modes are asked for by what they mean (``companion.mav.autopilots``:
OFFBOARD, HOLD), and the vehicle link says them in its firmware's numbers.
The companion arms only if told (``may_arm``) and takes control, i.e. asks
for OFFBOARD, only if told (``may_take_control``); on a fault it asks for
the autopilot's own position hold while the vehicle flies its set-points
(in OFFBOARD), never a manual or acro mode.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Collection
from dataclasses import dataclass, field

from companion.core.formation import TRACK
from companion.mav.autopilots import HOLD, OFFBOARD
from companion.mav.codec import mav
from companion.mav.protocol import (
    FLYING,
    HOLD_LEADER_LOST,
    HOLD_REINIT,
    STATE_NAMES,
    VEHICLE_LOST,
    WAITING,
    Role,
    RoleError,
    validate_role,
)

HOVER_HOLD = HOLD  # the name this module had for it
REINIT_HOLD_S = 0.5  # simulated seconds in hover-hold after a failed solve
MODE_RETRY_S = 0.5  # wall seconds between mode requests the vehicle has not confirmed
OWN_MODE_S = 3.0  # wall seconds a mode it asked for is taken for its own: two 1 Hz heartbeats and a margin


@dataclass(frozen=True)
class RoleAnswer:
    """What to answer a role command: ``accepted``, else ``code`` (a
    ``REASONS`` key) and ``reason``. ``take`` is the role to build a
    controller for now (None: nothing changes now, or it waits for its
    leaders' states as ``Supervisor.pending_role``)."""

    accepted: bool
    code: int = 0
    reason: str = ""
    take: Role | None = None


@dataclass
class Supervisor:
    """Roles, holds and faults. ``texts`` collects the STATUSTEXTs
    (severity, text) for the caller to send; ``counters`` counts events."""

    sysid: int
    known: set[int]
    have_path: bool
    residual_limit: float = 1e5
    role: Role | None = None
    pending_role: Role | None = None
    state: int = WAITING
    hold_since_t: float = -math.inf
    want_mode: str = OFFBOARD
    last_request: float = -math.inf
    may_arm: bool = False  # --arm: arm the vehicle for the takeover
    may_take_control: bool = False  # --take-control: ask for OFFBOARD
    # Someone else (a pilot, a ground station) took the vehicle out of
    # offboard, or disarmed it, while this companion's set-points streamed:
    # it is not taken back until that someone hands it back (OFFBOARD again)
    # or a new role comes. An offboard-loss failsafe happens only when the
    # set-points stopped, and is taken back.
    overridden: bool = False
    last_mode: str | None = None
    last_armed: bool = False
    asked_mode: str | None = None  # the last mode other than OFFBOARD this companion asked for (its hold)
    asked_at: float = -math.inf  # when (wall time)
    counters: Counter = field(default_factory=Counter)
    texts: list[tuple[int, str]] = field(default_factory=list)
    _resume: int = WAITING  # the state to go back to when a lost vehicle link is back

    # ------------------------------------------------------------ roles

    def validate(self, role: Role) -> Role:
        """The role if this companion can fly it, else RoleError."""
        role = validate_role(role, self.sysid, self.known)
        if role.scheme == TRACK and not self.have_path:
            raise RoleError("no path in the configuration")
        return role

    def command(self, role: Role, heard: Collection[int]) -> RoleAnswer:
        """A role command; ``heard`` are the peers whose states have come in."""
        try:
            role = self.validate(role)
        except RoleError as exc:
            return self.refuse(exc)
        if self.pending_role is not None and role.same_as(self.pending_role):
            return RoleAnswer(True)  # a retry of the role that waits for its leaders
        return RoleAnswer(True, take=self.offer(role, heard))

    def refuse(self, exc: RoleError) -> RoleAnswer:
        """A role command that cannot be flown (also one that did not decode to a role)."""
        self.counters["roles_refused"] += 1
        self.texts.append((mav.MAV_SEVERITY_WARNING, f"role refused: {exc}"))
        return RoleAnswer(False, exc.code, str(exc))

    def offer(self, role: Role, heard: Collection[int]) -> Role | None:
        """The role to take now, or None: the same role again (idempotent),
        or one that waits (``pending_role``). A role with new leaders and a
        transition waits until their states have come in, so that its move
        starts from the geometry flown now; the old role flies meanwhile
        (also a first role with a transition: a restarted companion sent
        back to its slot moves from where it is, measured)."""
        if role.same_as(self.role):
            self.pending_role = None
            return None
        new_leaders = self.role is None or role.leaders != self.role.leaders
        if new_leaders and role.transition_s > 0 and not all(s in heard for s in role.leaders):
            self.pending_role = role
            return None
        self.pending_role = None
        return role

    def pending_ready(self, heard: Collection[int]) -> Role | None:
        """The pending role, once every one of its leaders has been heard."""
        if self.pending_role is not None and all(s in heard for s in self.pending_role.leaders):
            role, self.pending_role = self.pending_role, None
            return role
        return None

    def taken(self, role: Role) -> None:
        """The caller built the controller for ``role``: it flies it from now."""
        self.role = role
        self.counters["roles_taken"] += 1
        self.want_mode = OFFBOARD
        self.last_request = -math.inf
        self.overridden = False

    def wanted_leaders(self) -> set[int]:
        """The peers whose states this companion needs (current and pending role)."""
        wanted = set(self.role.leaders) if self.role is not None else set()
        if self.pending_role is not None:
            wanted |= set(self.pending_role.leaders)
        return wanted

    # ------------------------------------------------------------ control outcomes

    def may_solve(self, t: float) -> bool:
        """Whether the controller may run at simulated time ``t``. After a
        re-init it waits ``REINIT_HOLD_S`` of simulated time in hover-hold, so
        that a lockstep flight rejoins at the same step however slow its
        processes are; from a leader-lost hold it rejoins at once. True
        means: solve, and if this ends a hold, ``rejoin`` first."""
        return self.state != HOLD_REINIT or t - self.hold_since_t >= REINIT_HOLD_S - 1e-9

    def in_hold(self) -> bool:
        return self.state in (HOLD_LEADER_LOST, HOLD_REINIT)

    def rejoin(self) -> None:
        """The hold ends: the caller resets the controller and flies again."""
        self.state = FLYING
        self.want_mode = OFFBOARD
        self.last_request = -math.inf
        self.texts.append((mav.MAV_SEVERITY_INFO, "rejoining the formation"))

    def leaders_missing(self, t: float, heard: Collection[int]) -> None:
        """A step without fresh data from every leader. Before every leader
        has been heard once (the subscription still crossing a slow or lossy
        link) nothing was lost, and the takeover waits for them: the vehicle
        is still in its own hover-hold."""
        if self.state != WAITING or (self.role is not None and all(s in heard for s in self.role.leaders)):
            self.hold(HOLD_LEADER_LOST, t)

    def leaders_never_heard(self, t: float, missing: Collection[int], waited_s: float) -> None:
        """Leaders whose first state has not come ``waited_s`` (wall) after
        the role was taken, and that are not heard at all now (gone, or never
        started): the hold a lost leader makes (the vehicle stays in, or goes
        to, its own position hold), named, until their states come."""
        if self.state != WAITING or not missing:
            return
        self.counters["leaders_never_heard"] += 1
        names = ", ".join(map(str, sorted(missing)))
        self.texts.append((mav.MAV_SEVERITY_WARNING, f"no state from leader {names} in {waited_s:g} s"))
        self.hold(HOLD_LEADER_LOST, t)

    def solved(self, t: float, ok: bool, f_norm: float) -> bool:
        """The outcome of one update; False (and a re-init hold) if it failed."""
        if not ok or not f_norm <= self.residual_limit:
            self.counters["reinits"] += 1
            self.texts.append((mav.MAV_SEVERITY_WARNING, f"residual {f_norm:.3g}: re-init, hold"))
            self.hold(HOLD_REINIT, t)
            return False
        if self.state == WAITING:
            self.state = FLYING
        return True

    def crashed(self, t: float, what: str) -> None:
        """The controller raised: counted, reported, the same hold as a re-init."""
        self.counters["controller_errors"] += 1
        self.texts.append((mav.MAV_SEVERITY_ERROR, f"controller error: {what}"))
        self.hold(HOLD_REINIT, t)

    def hold(self, why: int, t: float) -> None:
        if self.state != why:
            self.state = why
            self.hold_since_t = t
            self.want_mode = HOLD
            self.last_request = -math.inf
            self.counters["holds"] += 1
            self.texts.append((mav.MAV_SEVERITY_WARNING, STATE_NAMES[why]))
        elif why == HOLD_REINIT:
            self.hold_since_t = t  # failed again: the wait starts over

    # ------------------------------------------------------------ vehicle

    def vehicle_link(self, alive: bool) -> None:
        """Whether the vehicle's states are coming (``alive``)."""
        if not alive:
            self.last_mode = None  # what the vehicle did meanwhile is not known: no override judged on it
        if not alive and self.state != VEHICLE_LOST:
            self._resume = self.state
            self.state = VEHICLE_LOST
            self.counters["vehicle_lost"] += 1
            self.texts.append((mav.MAV_SEVERITY_ERROR, "vehicle link lost: no state"))
        elif alive and self.state == VEHICLE_LOST:
            # Back to where it was: a role not flown yet still waits (its
            # leaders may be given up), a hold still holds until it ends.
            self.state = self._resume if self.role is not None else WAITING
            self.texts.append((mav.MAV_SEVERITY_INFO, "vehicle link back"))

    def mode_request(
        self,
        now: float,
        mode: str | None,
        armed: bool,
        heard: Collection[int],
        streaming: bool = True,
        paused: bool = True,
    ) -> str | None:
        """The mode to ask the vehicle for now (wall time ``now``; retried
        every ``MODE_RETRY_S`` until the vehicle reports it), or None.
        ``mode`` is what the vehicle's mode means (None: a mode of no
        meaning here, or not known). No takeover (OFFBOARD) unless told to,
        nor before every leader's state has come in once, nor before the
        set-points stream (``streaming``: the last state was answered; PX4
        refuses offboard without them, and a companion that has just taken
        a role, e.g. restarted, has sent none yet); unarmed, only if
        told to arm (else it waits for someone to arm it). A hold is asked
        for only while the vehicle flies this companion's set-points.
        ``paused``: the set-points paused lately, long enough for the
        vehicle's offboard-loss failsafe (``VehicleLink.paused_lately``): a
        mode change then is taken as that failsafe's and taken back; one
        while they streamed is someone else's, and is left alone."""
        self._note_override(now, mode, armed, streaming and not paused)
        if self.role is None:
            return None
        if self.want_mode == OFFBOARD:
            if self.overridden:
                return None
            if not self.may_take_control or not all(s in heard for s in self.role.leaders) or not streaming:
                return None
            if mode == OFFBOARD and armed:
                return None
            if not armed and not self.may_arm:
                return None
        elif mode != OFFBOARD:
            return None  # already in a hold, or flown by someone else: nothing to hand back
        if now - self.last_request <= MODE_RETRY_S:
            return None
        self.last_request = now
        if self.want_mode != OFFBOARD:
            self.asked_mode, self.asked_at = self.want_mode, now
        return self.want_mode

    def _note_override(self, now: float, mode: str | None, armed: bool, streaming: bool) -> None:
        flew = self.last_mode == OFFBOARD and self.last_armed
        # Its own hold, reported by a heartbeat that came after it was over
        # (heartbeats come at 1 Hz; a hold can be shorter): not someone else's.
        own = armed and mode == self.asked_mode and now - self.asked_at <= OWN_MODE_S
        if mode == OFFBOARD and armed:
            self.overridden = False
        elif own:
            pass
        elif flew and streaming and self.want_mode == OFFBOARD and self.role is not None and not self.overridden:
            self.overridden = True
            self.counters["overridden"] += 1
            # (STATUSTEXT carries 50 characters.)
            what = "disarmed" if not armed else "left offboard"
            self.texts.append((mav.MAV_SEVERITY_WARNING, f"vehicle {what} by another: not taken back"))
        self.last_mode, self.last_armed = mode, armed

    def take_texts(self) -> list[tuple[int, str]]:
        texts, self.texts = self.texts, []
        return texts


__all__ = ["HOLD", "HOVER_HOLD", "OFFBOARD", "REINIT_HOLD_S", "RoleAnswer", "Supervisor"]
