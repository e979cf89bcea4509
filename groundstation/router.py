"""The ground station's socket, and the MAVLink router it is for a user's
own ground station (``--gcs-out``).

Every process of a flight sends to this one socket: the simulator's
vehicles (each from its own port) and the companions (each from its
listening port). The ground station reads what it needs from it and sends
its own commands from it. With ``forward`` (a MAVProxy, QGroundControl or
MAVSDK listening there) it is also a router between two sides, the flight
and that ground station, by the MAVLink routing rules (as mavlink-router
and MAVProxy's outputs route):

* every (system, component) heard from the flight is remembered with the
  address it came from; a frame the user's ground station sends goes to
  the address of the component it targets, to every component of the
  system for target component 0 (or a component never heard), and to every
  vehicle and companion for a broadcast (no target, or system 0); a frame
  for a system never heard goes nowhere (counted);
* what the flight sends goes to the user's ground station if it is a
  broadcast (telemetry, status, parameters) or targets a (system,
  component) heard from that side; answers to the ground station's own
  commands stay here.

The flight's processes already talk to each other directly: nothing the
router gets from one of them is sent to another. It runs in ``drain``, in
the ground station's own loop; it adds no message to the lockstep path
(the vehicles take this socket for their ``--out``, whose streams are the
slow ones, never for a peer's), and a flight's states are the same with and
without a ground station attached as long as that ground station only
reads. What it changes it changes as on a real vehicle; every command that
came from outside is recorded (``events``, kind ``outside``), with where
it came from and the answers it got.

Frames pass through unchanged, signatures and all: in a signed flight each
vehicle and companion checks what reaches it as it checks everything else,
so a ground station needs the key to command (``--allow-unsigned-readonly``
lets one without it read).
"""

from __future__ import annotations

import contextlib
import select
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

from companion.mav.codec import Codec, mav, split_frames
from companion.mav.link import AddressError
from companion.mav.protocol import COMPANION_COMPID, GCS_SYSID
from companion.mav.signing import READONLY_COMMANDS, Signing

GCS_COMPID = mav.MAV_COMP_ID_MISSIONPLANNER  # 190
VEHICLE_COMPID = mav.MAV_COMP_ID_AUTOPILOT1

# What a ground station sends that changes something (each is an event):
# commands, modes, parameters, missions, signing.
COMMANDS = frozenset(
    {
        "COMMAND_LONG",
        "COMMAND_INT",
        "SET_MODE",
        "PARAM_SET",
        "MISSION_COUNT",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
        "SETUP_SIGNING",
    }
)
# Set-points and sticks come as streams: the first of each stream (source,
# target, message) is an event, the rest are counted.
STREAMS = frozenset(
    {
        "SET_ACTUATOR_CONTROL_TARGET",
        "SET_ATTITUDE_TARGET",
        "SET_POSITION_TARGET_LOCAL_NED",
        "SET_POSITION_TARGET_GLOBAL_INT",
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
    }
)
# MAVLink FTP opcodes that write (the vehicles refuse FTP, but a write is a command).
FTP_WRITES = {6: "CreateFile", 7: "WriteFile", 8: "RemoveFile", 9: "CreateDirectory", 10: "RemoveDirectory"}
FTP_WRITES |= {11: "OpenFileWO", 12: "TruncateFile", 13: "Rename"}
MAX_PENDING = 64  # commands from outside still waiting for their answers


def targets(m) -> tuple[int, int]:
    """(target system, target component) of a message; (0, 0) for a
    broadcast (no target fields, or fields left 0)."""
    return int(getattr(m, "target_system", 0) or 0), int(getattr(m, "target_component", 0) or 0)


def is_request(command: int) -> bool:
    """Whether a MAV_CMD only asks for something (a message, its rate, a
    capability, the home position): it moves nothing."""
    if command in READONLY_COMMANDS or command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
        return True
    return _name("MAV_CMD", command).startswith(("MAV_CMD_REQUEST_", "MAV_CMD_GET_"))


def _render(entry: dict) -> None:
    """An outside command's event text: what, how often, the answers."""
    what = entry["text"]
    if entry["times"] > 1:
        what += f" (sent {entry['times']} times)"
    if entry["answers"]:
        what += ": " + ", ".join(f"{k} {v}" for k, v in entry["answers"].items())
    entry["event"]["what"] = what


def _name(enum: str, value: int) -> str:
    entry = mav.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else str(value)


def _who(system: int, component: int) -> str:
    if system == 0:
        return "every system"
    if component == VEHICLE_COMPID:
        return f"vehicle {system}"
    if component == COMPANION_COMPID:
        return f"companion {system}"
    return f"system {system}" if component == 0 else f"{system}:{component}"


def _number(v: float) -> str:
    return f"{v:g}"


def describe(m) -> str:
    """A command from outside in a line: what it asks, with its values."""
    kind = m.get_type()
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        p = [m.param1, m.param2, m.param3, m.param4]
        p += [m.param5, m.param6, m.param7] if kind == "COMMAND_LONG" else [m.x, m.y, m.z]
        while p and p[-1] == 0:
            p.pop()
        return f"{kind} {_name('MAV_CMD', m.command)}({', '.join(map(_number, p))})"
    if kind == "SET_MODE":
        return f"SET_MODE base_mode {m.base_mode} custom_mode {m.custom_mode}"
    if kind == "PARAM_SET":
        return f"PARAM_SET {m.param_id} = {_number(m.param_value)}"
    if kind == "MISSION_COUNT":
        return f"MISSION_COUNT {m.count} ({_name('MAV_MISSION_TYPE', getattr(m, 'mission_type', 0))})"
    if kind == "MISSION_SET_CURRENT":
        return f"MISSION_SET_CURRENT {m.seq}"
    if kind == "FILE_TRANSFER_PROTOCOL":
        return f"FTP {FTP_WRITES.get(m.payload[3], m.payload[3])}"
    return kind


@dataclass
class Outside:
    """What came from the user's ground station: its (system, component)
    ids, counts, and the commands still waiting for their answers."""

    ids: set[tuple[int, int]] = field(default_factory=set)
    counters: Counter = field(default_factory=Counter)
    by_type: Counter = field(default_factory=Counter)
    streams: set[tuple] = field(default_factory=set)
    pending: list[dict] = field(default_factory=list)
    requests: dict[tuple, dict] = field(default_factory=dict)


@dataclass
class GroundLink:
    """The ground station's socket: receives telemetry and status, sends
    commands. With ``forward`` it routes between the flight and a user's
    ground station there (module docstring); ``events`` then gets every
    command that came from outside."""

    tlog: object | None  # a TlogWriter (groundstation.flight), or None
    port: int = 0  # 0: a port the system picks, which is never taken
    signing: Signing | None = None
    # 127.0.0.1 for a flight on this machine; "0.0.0.0" to reach other hosts
    # (a socket bound to loopback cannot send off the machine).
    bind_host: str = "127.0.0.1"
    forward: tuple[str, int] | None = None
    events: list[dict] | None = None
    # The flight's time for the events: vehicles' time_boot_ms is the
    # flight's own only in an ideal fleet (one clock for all).
    vehicle_clock: bool = True
    sock: socket.socket = field(init=False)
    codec: Codec = field(init=False)

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((self.bind_host, self.port))
        except OSError as exc:
            self.sock.close()
            raise AddressError(
                f"cannot open the ground station's UDP socket on {self.bind_host}:{self.port}: {exc.strerror or exc}"
            ) from None
        self.sock.setblocking(False)
        self.forwarded = 0
        self.port = self.sock.getsockname()[1]
        self.codec = Codec(GCS_SYSID, GCS_COMPID, self.signing)
        # The user's ground station's frames are read without the key (to
        # route them whatever they carry) and, in a signed flight, judged
        # by the flight's policy too, for the record.
        self._outside_codec = Codec(GCS_SYSID, GCS_COMPID)
        self._policy = Codec(GCS_SYSID, GCS_COMPID, self.signing) if self.signing is not None else None
        self.routes: dict[tuple[int, int], tuple[str, int]] = {}  # the flight's components and their addresses
        self.outside = Outside()
        self.t_s = 0.0  # the flight's time as its messages tell it

    def send(self, msg, addr: tuple[str, int]) -> None:
        data = self.codec.encode(msg)
        if self.tlog is not None:
            self.tlog.write(data)
        with contextlib.suppress(OSError):
            self.sock.sendto(data, addr)

    def drain(self, timeout: float = 0.0) -> list:
        """The flight's messages that arrive within ``timeout`` s; what the
        user's ground station sends is routed on the way, not returned."""
        out = []
        end = time.monotonic() + timeout
        while True:
            remaining = max(end - time.monotonic(), 0.0)
            ready, _, _ = select.select([self.sock], [], [], remaining)
            if not ready:
                return out
            for _ in range(1000):
                try:
                    data, addr = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # an ICMP error of an earlier send (nobody at the forward address)
                    continue
                if self.forward is not None and addr == self.forward:
                    self._from_outside(data)
                    continue
                msgs = self.codec.decode(data)
                if not msgs:
                    continue
                if self.forward is not None:
                    self._from_flight(data, msgs, addr)
                if self.tlog is not None:
                    # The frames that decoded, not the datagram: garbage in
                    # the log would end every reader at the first bad record.
                    self.tlog.write(b"".join(bytes(m.get_msgbuf()) for m in msgs))
                out.extend(msgs)
            if time.monotonic() >= end:
                return out

    # ------------------------------------------------------------ the flight's side

    def _from_flight(self, data: bytes, msgs: list, addr: tuple[str, int]) -> None:
        """Learn where each component is; pass on what is for the outside."""
        ids = self.outside.ids
        keep = []
        for m in msgs:
            src = (m.get_srcSystem(), m.get_srcComponent())
            self.routes[src] = addr  # only frames that decoded (and, signed, passed the check) teach a route
            kind = m.get_type()
            status = kind.startswith("NAMED_VALUE") and src[1] == COMPANION_COMPID
            if status or (kind == "LOCAL_POSITION_NED" and self.vehicle_clock):
                self.t_s = max(self.t_s, m.time_boot_ms / 1000.0)
            ts, tc = targets(m)
            if ts == 0 or (ts, tc) in ids or (tc == 0 and any(s == ts for s, _ in ids)):
                keep.append(m)
                if self.outside.pending and kind in ("COMMAND_ACK", "PARAM_VALUE", "MISSION_ACK"):
                    self._answer(m)
        if not keep:
            return
        # As it came when all of it goes (the usual case: telemetry), else
        # the frames for the outside only.
        out = data if len(keep) == len(msgs) else b"".join(bytes(m.get_msgbuf()) for m in keep)
        with contextlib.suppress(OSError):  # a watcher that is not there costs nothing
            self.sock.sendto(out, self.forward)
            self.forwarded += 1

    # ------------------------------------------------------------ the outside's side

    def _from_outside(self, data: bytes) -> None:
        """Route the frames of a datagram of the user's ground station to
        the components they target; record its commands."""
        c = self.outside.counters
        c["datagrams"] += 1
        frames = split_frames(data)
        if frames is None:  # not whole frames: what the parser finds in it
            msgs = self._outside_codec.decode(data)
            parts = [(m, bytes(m.get_msgbuf())) for m in msgs]
        else:
            parts = []
            for a, b in frames:
                m = self._outside_codec.decode_frame(data[a:b])
                if m is not None:
                    parts.append((m, data[a:b]))
        by_dest: dict[tuple[str, int], list[bytes]] = {}
        for m, raw in parts:
            c["messages"] += 1
            self.outside.ids.add((m.get_srcSystem(), m.get_srcComponent()))
            dests = self._destinations(m)
            if not dests:
                c["no_route"] += 1
            for d in dests:
                by_dest.setdefault(d, []).append(raw)
            self._record(m, raw, dests)
        for d, raws in by_dest.items():
            with contextlib.suppress(OSError):
                self.sock.sendto(b"".join(raws), d)
                c["routed_datagrams"] += 1
        if self.tlog is not None and parts:
            self.tlog.write(b"".join(raw for _, raw in parts))

    def _destinations(self, m) -> list[tuple[str, int]]:
        """The flight's addresses a frame from outside goes to (MAVLink's routing rules)."""
        ts, tc = targets(m)
        if ts == 0:
            return sorted(set(self.routes.values()))
        if tc != 0 and (ts, tc) in self.routes:
            return [self.routes[(ts, tc)]]
        # Component 0, or one never heard: every component of that system.
        return sorted({a for (s, _), a in self.routes.items() if s == ts})

    def _record(self, m, raw: bytes, dests: list) -> None:
        """A command from outside as an event of the flight (kind ``outside``)."""
        kind = m.get_type()
        self.outside.by_type[kind] += 1
        ts, tc = targets(m)
        src = (m.get_srcSystem(), m.get_srcComponent())
        if kind in STREAMS:
            key = (src, ts, tc, kind)
            if key in self.outside.streams:
                return
            self.outside.streams.add(key)
            what = f"started sending {kind}"
        elif kind == "FILE_TRANSFER_PROTOCOL" and m.payload and m.payload[3] in FTP_WRITES:
            what = describe(m)
        elif kind in COMMANDS:
            if kind in ("COMMAND_LONG", "COMMAND_INT") and getattr(m, "confirmation", 0) > 0:
                self.outside.counters["command_retries"] += 1
                return  # the same command again (MAVLink's retransmission): its first is recorded
            what = describe(m)
        else:
            return
        self.outside.counters["commands"] += 1
        request = kind in ("COMMAND_LONG", "COMMAND_INT") and is_request(m.command)
        key = (src, ts, tc, what)
        if request and key in self.outside.requests:
            # A request a ground station repeats (the home position every
            # few seconds): one event, counted.
            entry = self.outside.requests[key]
            entry["times"] += 1
            _render(entry)
            return
        notes = []
        if self._policy is not None and self._policy.decode_frame(raw) is None:
            notes.append("not signed with the flight's key: refused")
        if not dests:
            notes.append(f"no route: {_who(ts, tc)} not heard")
        text = f"outside {src[0]}:{src[1]} ({self.forward[0]}:{self.forward[1]}): {what} to {_who(ts, tc)}"
        if notes:
            text += " (" + "; ".join(notes) + ")"
        event = {"t_s": round(self.t_s, 2), "wall": time.time(), "sysid": ts or None, "what": text, "kind": "outside"}
        if self.events is not None:
            self.events.append(event)
        entry = {"event": event, "text": text, "times": 1, "answers": {}, "msg": m, "src": src}
        if request:
            self.outside.requests[key] = entry
        else:  # a request is not worth a line on the console; a command that changes something is
            tty = "\n" if sys.stderr.isatty() else ""
            print(f"{tty}heliform-gcs: t = {self.t_s:.1f} s: {text}", file=sys.stderr, flush=True)
        if kind in ("COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "MISSION_COUNT", "MISSION_CLEAR_ALL"):
            pending = self.outside.pending
            pending.append(entry)
            del pending[:-MAX_PENDING]

    def _answer(self, m) -> None:
        """A reply from the flight to a recorded command: its result in the event."""
        kind = m.get_type()
        responder = (m.get_srcSystem(), m.get_srcComponent())
        for p in reversed(self.outside.pending):
            asked = p["msg"]
            ts, tc = targets(asked)
            if ts not in (0, responder[0]) or tc not in (0, responder[1]):
                continue
            if kind == "COMMAND_ACK":
                if asked.get_type() not in ("COMMAND_LONG", "COMMAND_INT") or asked.command != m.command:
                    continue
                if m.target_system not in (0, p["src"][0]):
                    continue
                answer = _name("MAV_RESULT", m.result).removeprefix("MAV_RESULT_").lower()
            elif kind == "PARAM_VALUE":
                if asked.get_type() != "PARAM_SET" or asked.param_id != m.param_id:
                    continue
                answer = f"now {_number(m.param_value)}"
            else:  # MISSION_ACK
                if asked.get_type() not in ("MISSION_COUNT", "MISSION_CLEAR_ALL") or m.target_system != p["src"][0]:
                    continue
                answer = _name("MAV_MISSION_RESULT", m.type).removeprefix("MAV_MISSION_").lower()
            p["answers"][_who(*responder)] = answer
            _render(p)
            return

    def record(self, address: str | None) -> dict:
        """The summary's ``gcs_out``: where, what went there, what came back."""
        o = self.outside
        return {
            "address": address,
            "datagrams": self.forwarded,
            "from_outside": {
                **{k: o.counters[k] for k in ("datagrams", "messages", "routed_datagrams", "no_route", "commands")},
                "command_retries": o.counters["command_retries"],
                "ids": sorted(f"{s}:{c}" for s, c in o.ids),
                "messages_by_type": dict(sorted(o.by_type.items())),
                "codec": dict(self._outside_codec.counters),
            },
        }

    def close(self) -> None:
        self.sock.close()


__all__ = ["GCS_COMPID", "GroundLink", "describe", "targets"]
