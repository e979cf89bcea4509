"""The supervisor alone: roles, holds and faults, without sockets or a clock."""

from __future__ import annotations

import math

import pytest

from companion.core.formation import L_ALPHA, L_L, TRACK
from companion.mav.codec import mav
from companion.mav.protocol import FLYING, HOLD_LEADER_LOST, HOLD_REINIT, VEHICLE_LOST, WAITING, Role
from companion.node.supervisor import HOVER_HOLD, OFFBOARD, REINIT_HOLD_S, Supervisor

BEHIND_1 = Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0))


def follower(sysid: int = 2, told: bool = True) -> Supervisor:
    """A follower told to arm and take control (as ``heliform-gcs fly`` tells it in SITL), unless ``told`` is False."""
    return Supervisor(sysid, known={1, 2, 3}, have_path=True, may_arm=told, may_take_control=told)


def texts(sup: Supervisor) -> list[str]:
    return [t for _, t in sup.take_texts()]


def test_a_valid_role_is_taken_and_a_repeat_changes_nothing():
    sup = follower()
    answer = sup.command(BEHIND_1, heard=())
    assert answer.accepted and answer.take == BEHIND_1
    sup.taken(answer.take)
    assert sup.role == BEHIND_1 and sup.want_mode == OFFBOARD
    # The ground station retries until it has an ACK: the same role again
    # (up to the wire's float32 rounding) is accepted and taken no second time.
    again = Role(L_ALPHA, (1,), (4.0 + 1e-7, math.pi, 0.0, 0.0))
    answer = sup.command(again, heard=())
    assert answer.accepted and answer.take is None
    assert sup.counters["roles_taken"] == 1


@pytest.mark.parametrize(
    ("role", "code", "words"),
    [
        (Role(L_ALPHA, (2,), (4.0, math.pi, 0.0, 0.0)), 3, "cannot lead itself"),
        (Role(L_ALPHA, (7,), (4.0, math.pi, 0.0, 0.0)), 5, "unknown leader"),
        (Role(L_L, (1, 1), (4.0, 4.0, 1.0, 0.0)), 4, "two distinct leaders"),
        (Role(L_ALPHA, (1,), (math.nan, math.pi, 0.0, 0.0)), 2, "non-finite"),
    ],
)
def test_an_invalid_role_is_refused_with_its_reason_and_the_old_one_flies_on(role, code, words):
    sup = follower()
    sup.taken(BEHIND_1)
    answer = sup.command(role, heard=(1,))
    assert not answer.accepted and answer.code == code and answer.take is None
    assert sup.role == BEHIND_1
    assert any(words in t for t in texts(sup))
    assert sup.counters["roles_refused"] == 1


def test_track_without_a_path_is_refused():
    sup = Supervisor(1, known={1, 2}, have_path=False)
    answer = sup.command(Role(TRACK, (), (0.0, 0.0, 0.0, 0.0)), heard=())
    assert not answer.accepted and answer.code == 10


def test_a_role_with_new_leaders_and_a_transition_waits_for_their_states():
    sup = follower(3)
    sup.taken(Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0)))
    move = Role(L_L, (1, 2), (4.0, 4.0, math.pi / 2, 0.0), transition_s=5.0)
    answer = sup.command(move, heard=(1,))
    assert answer.accepted and answer.take is None
    assert sup.pending_role == move and sup.role.leaders == (1,)  # the old role flies meanwhile
    assert sup.wanted_leaders() == {1, 2}  # ... and the new leader's stream is asked for
    assert sup.command(move, heard=(1,)).take is None  # a retry while it waits
    assert sup.pending_ready(heard=(1,)) is None
    assert sup.pending_ready(heard=(1, 2)) == move
    assert sup.pending_role is None


def test_a_first_role_with_a_transition_also_waits():
    """A restarted companion sent back to its slot moves from where it is, measured."""
    sup = follower()
    role = Role(L_ALPHA, (1,), (4.0, math.pi, 0.0, 0.0), transition_s=10.0)
    assert sup.command(role, heard=()).take is None and sup.pending_role == role
    assert sup.pending_ready(heard=(1,)) == role


def test_leader_lost_holds_and_rejoins_when_its_data_is_back():
    sup = follower()
    sup.taken(BEHIND_1)
    # Before the leader was ever heard nothing is lost: no hold, no takeover.
    sup.leaders_missing(0.0, heard=())
    assert sup.state == WAITING
    assert sup.mode_request(now=0.0, mode=HOVER_HOLD, armed=True, heard=()) is None
    assert sup.solved(0.0, ok=True, f_norm=1.0)
    assert sup.state == FLYING
    assert sup.mode_request(now=0.0, mode=HOVER_HOLD, armed=True, heard=(1,)) == OFFBOARD
    # Its data goes stale: the vehicle's own hover-hold.
    sup.leaders_missing(3.0, heard=(1,))
    assert sup.state == HOLD_LEADER_LOST and sup.want_mode == HOVER_HOLD
    assert "hold: leader lost" in texts(sup)
    assert sup.mode_request(now=10.0, mode=OFFBOARD, armed=True, heard=(1,)) == HOVER_HOLD
    # Fresh data again: it may solve at once, and rejoins.
    assert sup.in_hold() and sup.may_solve(3.01)
    sup.rejoin()
    assert sup.state == FLYING and sup.want_mode == OFFBOARD
    assert "rejoining the formation" in texts(sup)
    assert sup.counters["holds"] == 1


def test_an_exploding_residual_holds_for_a_fixed_span_of_simulated_time():
    sup = follower()
    sup.taken(BEHIND_1)
    assert sup.solved(1.0, ok=True, f_norm=10.0)
    assert not sup.solved(1.01, ok=True, f_norm=1e7)  # beyond residual_limit (1e5)
    assert sup.state == HOLD_REINIT and sup.counters["reinits"] == 1
    assert any("re-init" in t for t in texts(sup))
    # The rejoin comes after REINIT_HOLD_S of the vehicle's time, however
    # much or little wall time passes: a lockstep flight rejoins at the same step.
    assert not sup.may_solve(1.01 + REINIT_HOLD_S - 0.01)
    assert sup.may_solve(1.01 + REINIT_HOLD_S)
    sup.rejoin()
    assert sup.state == FLYING


def test_a_non_finite_residual_and_a_failed_solve_are_failures():
    for ok, f_norm in ((True, math.nan), (False, 1.0), (True, math.inf)):
        sup = follower()
        sup.taken(BEHIND_1)
        assert not sup.solved(0.5, ok=ok, f_norm=f_norm)
        assert sup.state == HOLD_REINIT


def test_a_controller_exception_holds_like_a_reinit_and_is_counted():
    sup = follower()
    sup.taken(BEHIND_1)
    sup.solved(0.0, ok=True, f_norm=1.0)
    sup.crashed(2.0, "ValueError: math domain error")
    assert sup.state == HOLD_REINIT and sup.want_mode == HOVER_HOLD
    assert sup.counters["controller_errors"] == 1
    severities = dict((t, s) for s, t in sup.take_texts())
    assert severities["controller error: ValueError: math domain error"] == mav.MAV_SEVERITY_ERROR
    # Failing again while holding starts the wait over.
    sup.crashed(2.3, "again")
    assert not sup.may_solve(2.0 + REINIT_HOLD_S)
    assert sup.may_solve(2.3 + REINIT_HOLD_S)


def test_vehicle_lost_and_back():
    sup = follower()
    sup.taken(BEHIND_1)
    sup.solved(0.0, ok=True, f_norm=1.0)
    sup.vehicle_link(alive=False)
    sup.vehicle_link(alive=False)
    assert sup.state == VEHICLE_LOST and sup.counters["vehicle_lost"] == 1
    assert "vehicle link lost: no state" in texts(sup)
    sup.vehicle_link(alive=True)
    assert sup.state == FLYING and "vehicle link back" in texts(sup)
    # Without a role it goes back to waiting.
    idle = follower()
    idle.vehicle_link(alive=False)
    idle.vehicle_link(alive=True)
    assert idle.state == WAITING
    # A role not flown yet (a start gate, a busy machine's second of silence)
    # still waits, and a leader that never comes is still given up.
    new = follower()
    new.taken(BEHIND_1)
    new.vehicle_link(alive=False)
    new.vehicle_link(alive=True)
    assert new.state == WAITING
    new.leaders_never_heard(0.0, [1], 10.0)
    assert new.state == HOLD_LEADER_LOST and new.counters["leaders_never_heard"] == 1
    assert texts(new)[-2:] == ["no state from leader 1 in 10 s", "hold: leader lost"]
    # A hold still holds when the link is back (its rejoin resets the controller).
    new.vehicle_link(alive=False)
    new.vehicle_link(alive=True)
    assert new.state == HOLD_LEADER_LOST and new.in_hold()


def test_mode_requests_are_retried_until_the_vehicle_confirms():
    sup = follower()
    assert sup.mode_request(now=0.0, mode=HOVER_HOLD, armed=False, heard=(1,)) is None  # no role: no takeover
    sup.taken(BEHIND_1)
    assert sup.mode_request(now=100.0, mode=HOVER_HOLD, armed=False, heard=(1,)) == OFFBOARD
    assert sup.mode_request(now=100.2, mode=HOVER_HOLD, armed=False, heard=(1,)) is None  # asked 0.2 s ago
    assert sup.mode_request(now=100.6, mode=HOVER_HOLD, armed=True, heard=(1,)) == OFFBOARD
    assert sup.mode_request(now=200.0, mode=OFFBOARD, armed=True, heard=(1,)) is None  # confirmed
    assert sup.mode_request(now=200.0, mode=OFFBOARD, armed=False, heard=(1,)) == OFFBOARD  # disarmed under us


def test_a_mode_change_by_someone_else_is_left_alone_a_failsafe_is_taken_back():
    """A pilot or ground station that switches the vehicle out of offboard
    (or disarms it) while this companion's set-points stream has the
    vehicle: the companion says so once and asks for nothing until the
    vehicle is handed back. After a pause of the set-points (the vehicle's
    offboard-loss failsafe) it takes control back, as before."""
    sup = follower()
    sup.taken(BEHIND_1)
    flying = {"armed": True, "heard": (1,), "streaming": True, "paused": False}
    assert sup.mode_request(now=1.0, mode=OFFBOARD, **flying) is None
    assert sup.mode_request(now=2.0, mode=HOVER_HOLD, **flying) is None  # someone else's LOITER
    assert texts(sup) == ["vehicle left offboard by another: not taken back"]
    assert sup.counters["overridden"] == 1
    assert all(sup.mode_request(now=2.0 + k, mode=HOVER_HOLD, **flying) is None for k in range(1, 20))
    assert texts(sup) == []  # said once
    assert sup.mode_request(now=30.0, mode=OFFBOARD, **flying) is None  # handed back: flying again
    assert sup.mode_request(now=31.0, mode=OFFBOARD, **{**flying, "armed": False}) is None  # disarmed by another
    assert texts(sup) == ["vehicle disarmed by another: not taken back"]
    # A new role from the ground station is a new order: control is taken again.
    sup.taken(Role(L_ALPHA, (1,), (5.0, math.pi, 0.0, 0.0)))
    assert sup.mode_request(now=40.0, mode=HOVER_HOLD, **flying) == OFFBOARD
    # Its own hold, over before the heartbeat that reports it came (1 Hz):
    # that LOITER is its own request's, not someone else's.
    own = follower()
    own.taken(BEHIND_1)
    assert own.mode_request(now=1.0, mode=OFFBOARD, **flying) is None
    own.hold(HOLD_LEADER_LOST, t=5.0)
    assert own.mode_request(now=5.0, mode=OFFBOARD, **flying) == HOVER_HOLD
    own.want_mode = OFFBOARD  # the hold ended (its leader back) before the vehicle said LOITER
    assert own.mode_request(now=5.4, mode=OFFBOARD, **flying) is None
    assert own.mode_request(now=6.0, mode=HOVER_HOLD, **flying) == OFFBOARD
    assert own.counters["overridden"] == 0
    # The set-points paused (the companion was stopped, its link lost): the
    # mode change is the vehicle's failsafe, and is taken back.
    back = follower()
    back.taken(BEHIND_1)
    assert back.mode_request(now=1.0, mode=OFFBOARD, **flying) is None
    assert back.mode_request(now=5.0, mode=HOVER_HOLD, **{**flying, "paused": True}) == OFFBOARD
    assert back.counters["overridden"] == 0


def test_without_being_told_it_neither_arms_nor_takes_control():
    """No --arm, no --take-control: no mode request and no arming, ever;
    with --take-control alone it switches an armed vehicle only."""
    sup = follower(told=False)
    sup.taken(BEHIND_1)
    for now in (100.0, 200.0, 300.0):
        assert sup.mode_request(now=now, mode=HOVER_HOLD, armed=True, heard=(1,)) is None
        assert sup.mode_request(now=now + 1, mode=None, armed=False, heard=(1,)) is None
    sup.may_take_control = True
    assert sup.mode_request(now=400.0, mode=HOVER_HOLD, armed=False, heard=(1,)) is None  # nobody armed it
    assert sup.mode_request(now=401.0, mode=HOVER_HOLD, armed=True, heard=(1,)) == OFFBOARD


def test_a_fault_asks_for_the_hold_only_while_flying_offboard():
    """A hold is handed back to the autopilot's own position hold while the
    vehicle flies the companion's set-points; a vehicle a pilot has taken
    (any other mode) is left alone."""
    sup = follower(told=False)
    sup.taken(BEHIND_1)
    sup.leaders_missing(1.0, heard=(1,))
    assert sup.want_mode == HOVER_HOLD
    assert sup.mode_request(now=10.0, mode=OFFBOARD, armed=True, heard=(1,)) == HOVER_HOLD
    assert sup.mode_request(now=20.0, mode=None, armed=True, heard=(1,)) is None  # e.g. the pilot's POSCTL
