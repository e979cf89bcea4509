"""Readiness and liveness before a flight, and what the ground station calls
a lost companion during one: role assignment against a scripted companion
on a real UDP socket, GroupWatch against scripted processes."""

from __future__ import annotations

import socket
import threading

import pytest

from companion.core.formation import L_ALPHA
from companion.mav.codec import Codec, mav
from companion.mav.protocol import COMPANION_COMPID, ROLE_COMMAND, Role, ack
from groundstation.flight import NO_ANSWER, GroundLink, GroupWatch, assign_roles

ROLE = Role(L_ALPHA, (1,), (4.0, 3.14159, 0.0, 0.0))


class ScriptedCompanion:
    """A companion on a real socket that loads for ``boot_probes`` probes
    (answering each with a BOOT heartbeat), refuses the first
    ``reject_roles`` role commands as TEMPORARILY_REJECTED, then accepts.
    ``legacy``: no readiness probes (today's companions): an active
    heartbeat once, UNSUPPORTED for a probe, roles acknowledged at once."""

    def __init__(
        self, sysid: int, boot_probes: int = 0, reject_roles: int = 0, legacy: bool = False, deaf: bool = False
    ) -> None:
        self.sysid, self.boot_probes, self.reject_roles, self.legacy = sysid, boot_probes, reject_roles, legacy
        self.deaf = deaf  # answers probes, never a role
        self.on_role = lambda: None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.addr = self.sock.getsockname()
        self.codec = Codec(sysid, COMPANION_COMPID)
        self.probes = self.roles = 0
        self.roles_before_ready = 0
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _heartbeat(self, status: int):
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, status, 3
        )

    def _run(self) -> None:
        while not self._stop:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            for m in self.codec.decode(data):
                if m.get_type() != "COMMAND_LONG":
                    continue
                reply = []
                if m.command == mav.MAV_CMD_REQUEST_MESSAGE:
                    self.probes += 1
                    if self.legacy:
                        reply.append(ack(m.command, mav.MAV_RESULT_UNSUPPORTED, 0, 255, 190))
                    else:
                        booting = self.probes <= self.boot_probes
                        reply.append(self._heartbeat(mav.MAV_STATE_BOOT if booting else mav.MAV_STATE_STANDBY))
                elif m.command == ROLE_COMMAND:
                    self.roles += 1
                    self.on_role()
                    if self.deaf:
                        continue
                    if self.probes <= self.boot_probes:
                        self.roles_before_ready += 1
                    result = mav.MAV_RESULT_ACCEPTED
                    if self.roles <= self.reject_roles:
                        result = mav.MAV_RESULT_TEMPORARILY_REJECTED
                    reply.append(ack(ROLE_COMMAND, result, 0, 255, 190))
                for r in reply:
                    self.sock.sendto(self.codec.encode(r), addr)

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=5)
        self.sock.close()


@pytest.fixture
def link():
    gl = GroundLink(None, 0)
    yield gl
    gl.close()


def test_roles_wait_for_readiness_and_retry_a_temporary_refusal(link):
    """Three probes answered 'still loading', then two roles refused for the
    moment: the role is accepted, and none was sent before the companion said
    it was ready. No clock bounds it: the companion kept answering."""
    c = ScriptedCompanion(2, boot_probes=3, reject_roles=2)
    notes = []
    try:
        res = assign_roles(link, {2: ROLE}, {2: c.addr}, wait_ready=True, on_loading=lambda s, h: notes.append(s))
    finally:
        c.close()
    assert res == {2: (mav.MAV_RESULT_ACCEPTED, 0)}
    assert c.probes >= 4 and c.roles == 3
    assert c.roles_before_ready == 0


def test_no_role_before_every_companion_is_ready(link):
    """1 is ready at once, 2 loads for three probes: 1's role waits for 2
    (a follower given its role long before its leader would start without
    the leader's state), then both go, and both are accepted."""
    leader, follower = ScriptedCompanion(1, boot_probes=3), ScriptedCompanion(2)
    seen: list[int] = []
    follower.on_role = lambda: seen.append(leader.probes)
    try:
        res = assign_roles(
            link, {1: ROLE, 2: ROLE}, {1: leader.addr, 2: follower.addr}, wait_ready=True, on_loading=None
        )
    finally:
        leader.close()
        follower.close()
    assert res == {1: (mav.MAV_RESULT_ACCEPTED, 0), 2: (mav.MAV_RESULT_ACCEPTED, 0)}
    assert seen and seen[0] > 3  # the follower's first role came after the leader's ready heartbeat


def test_roles_with_companions_that_know_no_probe(link):
    """Today's companions refuse the probe (UNSUPPORTED): they answer
    commands, so they are ready."""
    c = ScriptedCompanion(3, legacy=True)
    try:
        res = assign_roles(link, {3: ROLE}, {3: c.addr}, wait_ready=True)
    finally:
        c.close()
    assert res == {3: (mav.MAV_RESULT_ACCEPTED, 0)}


def test_a_companion_is_given_up_on_silence_or_exit(link):
    """Nothing listens at 4's address: given up after the silence bound
    (small here, so the test is quick). 5 answers nothing but its process
    has ended: given up at once, long before any silence bound."""
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    quiet.bind(("127.0.0.1", 0))  # a real, busy port that never answers
    try:
        res = assign_roles(link, {4: ROLE}, {4: quiet.getsockname()}, silence_s=0.5, wait_ready=True)
        assert res == {4: (NO_ANSWER, 0)}
        quiet.setblocking(False)
        while True:  # what the first call sent
            try:
                quiet.recv(65535)
            except BlockingIOError:
                break
        res = assign_roles(
            link, {5: ROLE}, {5: quiet.getsockname()}, silence_s=3600.0, exited=lambda s: True, wait_ready=True
        )
        assert res == {5: (NO_ANSWER, 0)}
        with pytest.raises(BlockingIOError):  # given up before anything was sent to it
            quiet.recv(65535)
    finally:
        quiet.close()


def test_a_companion_that_answers_no_role_is_given_up(link):
    """Ready and heard, but no role command answered: given up after the
    same bound as silence, not retried for ever."""
    c = ScriptedCompanion(7, deaf=True)
    try:
        res = assign_roles(link, {7: ROLE}, {7: c.addr}, silence_s=0.5, wait_ready=True)
    finally:
        c.close()
    assert res == {7: (NO_ANSWER, 0)}
    assert c.roles >= 1


def test_a_working_process_counts_as_alive_before_its_first_word(link):
    """A companion that loads before it opens its loop says nothing; while
    its process works (``working``), the silence bound does not run out."""
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    quiet.bind(("127.0.0.1", 0))
    calls = []

    def working(s: int) -> bool:
        calls.append(s)
        return len(calls) < 20  # works for 20 looks, then stops

    try:
        res = assign_roles(link, {6: ROLE}, {6: quiet.getsockname()}, silence_s=0.3, working=working, wait_ready=True)
    finally:
        quiet.close()
    assert res == {6: (NO_ANSWER, 0)}
    assert len(calls) >= 20  # it was not given up while it worked


class FakeProc:
    def __init__(self, code: int | None) -> None:
        self.code = code

    def poll(self) -> int | None:
        return self.code


class FakeMsg:
    def __init__(self, sysid: int) -> None:
        self.sysid = sysid

    def get_srcSystem(self) -> int:  # pymavlink's name
        return self.sysid


def _watch(sysids=(1, 2)) -> tuple[GroupWatch, list]:
    events: list = []
    watch = GroupWatch({}, {s: ("127.0.0.1", 9) for s in sysids}, None, events, "run")
    watch.SILENT_S = 0.0  # every look is past the bound: what is judged is who, not how long
    return watch, events


def test_the_end_of_a_flight_is_no_loss():
    """Companions that finished (code 0) and a flight at its end raise no
    event; a companion silent mid-flight and one killed do."""
    watch, events = _watch()
    procs = {"sitl": FakeProc(None), "companion1": FakeProc(0), "companion2": FakeProc(None)}
    watch.check(procs, 99.9, over=True)
    assert events == []
    watch.check({"sitl": FakeProc(None), "companion1": FakeProc(0), "companion2": FakeProc(0)}, 99.9)
    assert events == []
    watch, events = _watch()
    watch.check({"companion1": FakeProc(None), "companion2": FakeProc(-9)}, 8.0)
    whats = sorted(e["what"] for e in events)
    assert len(whats) == 3
    assert whats[0].startswith("companion 1 silent") and whats[1].startswith("companion 2 silent")
    assert whats[2].startswith("companion2 exited (signal 9)")
    watch.heard_from(FakeMsg(1), 9.0)
    assert events[-1]["what"] == "companion 1 is back"
