"""The MAVLink 2 wire, thinly: one codec per system, checked against pymavlink.

Every heliform process encodes and decodes MAVLink through this module and
nothing else touches pymavlink's parser directly. A datagram is parsed on
its own: a truncated or corrupt frame never leaks into the next datagram,
and every rejection is counted by reason.

With a :class:`~companion.mav.signing.Signing` every frame sent is signed,
and a frame received is accepted only with a good signature and a timestamp
newer than the last one of its stream (link id, system, component) -- or,
unsigned, when the policy lets read-only requests in. The signature is
checked before the stream's timestamp moves, so a forged frame with a
far-future timestamp cannot lock the real sender out (docs/security.md).
"""

from __future__ import annotations

import hashlib
import struct
from collections import Counter
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from companion.mav.signing import SIGNING_NEW_STREAM_S, Signing, is_readonly, signing_timestamp

try:  # pymavlink depends on fastcrc and uses it the same way
    from fastcrc.crc16 import mcrf4xx as _fast_crc
except ImportError:  # pragma: no cover
    _fast_crc = None

# pymavlink's dialect module holds the message classes and constants; it is
# the only pymavlink import the rest of heliform needs (``link.mav``).
mav = mavlink2


_ENCODE_SPECS: dict[type, tuple] = {}
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def _crc(data: bytes) -> int:
    """CRC-16/MCRF4XX (X.25) as MAVLink uses it; fastcrc when installed."""
    if _fast_crc is not None:
        return _fast_crc(data)
    return x25crc(data).crc


def frame_end(data: bytes, pos: int) -> int | None:
    """Where the MAVLink frame starting at ``pos`` ends, by its length
    fields (the signature counted); None if no frame starts there or its
    header is cut short. The end may lie beyond ``data``."""
    n = len(data)
    magic = data[pos]
    if magic == 0xFD:
        if pos + 3 > n:
            return None
        return pos + data[pos + 1] + 12 + (13 if data[pos + 2] & 1 else 0)
    if magic == 0xFE:
        if pos + 2 > n:
            return None
        return pos + data[pos + 1] + 8
    return None


def split_frames(data: bytes) -> list[tuple[int, int]] | None:
    """[(start, end)] of the MAVLink frames that tile ``data`` exactly, by
    their length fields; None if they do not (then the stream parser decides)."""
    n = len(data)
    pos = 0
    out = []
    while pos < n:
        end = frame_end(data, pos)
        if end is None or end > n:
            return None
        out.append((pos, end))
        pos = end
    return out or None


def _decode_plan(cls: type) -> tuple:
    """(class, unpacker, crc_extra, [(name, start, length, raw name)] per
    constructor argument (length 0: a char field), and the attributes its
    ``__init__`` sets to the same values for every message of the class)."""
    lengths = list(cls.lengths)
    starts = [sum(lengths[:k]) for k in range(len(lengths))]
    fields = [
        (name, starts[o], 0 if cls.fieldtypes[k] == "char" else lengths[o], f"_{name}_raw")
        for k, (name, o) in enumerate(zip(cls.fieldnames, cls.orders, strict=True))
    ]
    fixed = {
        "_fieldnames": cls.fieldnames,
        "_type": cls.msgname,
        "_signed": False,
        "_link_id": None,
        "_instances": None,
        "_instance_field": cls.instance_field,
        "_instance_offset": cls.instance_offset,
    }
    return cls, cls.unpacker, cls.crc_extra, fields, fixed


def _encode_plan(cls: type) -> tuple:
    """(packer, id, crc_extra, wire): ``wire`` the (constructor index,
    array length or 0) of each field in wire order, or None when the wire
    order is the constructor's and no field is an array (no reordering)."""
    plain = list(cls.fieldnames) == list(cls.ordered_fieldnames) and not any(cls.array_lengths)
    wire = None
    if not plain:
        index = {name: k for k, name in enumerate(cls.fieldnames)}
        wire = []
        for w, name in enumerate(cls.ordered_fieldnames):  # array_lengths is in wire order
            k = index[name]
            # A char array packs as one bytes value (struct's "Ns").
            wire.append((k, 0 if cls.fieldtypes[k] == "char" else cls.array_lengths[w]))
    return cls.unpacker, cls.id, cls.crc_extra, wire


_FAST_DECODE = {
    c.id: _decode_plan(c)
    for c in (
        mavlink2.MAVLink_heartbeat_message,
        mavlink2.MAVLink_attitude_message,
        mavlink2.MAVLink_local_position_ned_message,
        mavlink2.MAVLink_set_actuator_control_target_message,
        mavlink2.MAVLink_odometry_message,
        mavlink2.MAVLink_trajectory_representation_bezier_message,
        mavlink2.MAVLink_named_value_float_message,
        mavlink2.MAVLink_named_value_int_message,
        # The rest of what a vehicle streams (10 Hz and 1 Hz), and the
        # commands and texts: every frame of a flight's log is one of these.
        mavlink2.MAVLink_global_position_int_message,
        mavlink2.MAVLink_attitude_quaternion_message,
        mavlink2.MAVLink_actuator_control_target_message,
        mavlink2.MAVLink_sys_status_message,
        mavlink2.MAVLink_system_time_message,
        mavlink2.MAVLink_gps_global_origin_message,
        mavlink2.MAVLink_home_position_message,
        mavlink2.MAVLink_statustext_message,
        mavlink2.MAVLink_timesync_message,
        mavlink2.MAVLink_command_long_message,
        mavlink2.MAVLink_command_ack_message,
    )
}


class _Plain:
    """A message as the short ways read it (``Codec.state_pair``,
    ``peer_state``, ``actuator_command``): an unsigned MAVLink 2 frame whose
    payload fills it (untrimmed), its ``fields`` (default: all, in the
    constructor's order) picked by name from the unpacked wire tuple (a
    scalar's value, an array's as a tuple)."""

    def __init__(self, cls: type, fields: tuple[str, ...] | None = None) -> None:
        self.id, self.unpacker = cls.id, cls.unpacker
        self.length = 12 + cls.unpacker.size
        self.extra = bytes((cls.crc_extra,))
        where = {name: (a, n) for name, a, n, _ in _decode_plan(cls)[3]}
        self.spans = [where[name] for name in (cls.fieldnames if fields is None else fields)]

    def at(self, d: bytes, at: int) -> bool:
        """Whether ``d[at:at + length]`` is such a frame, its CRC holding."""
        end = at + self.length
        return (
            d[at] == 0xFD
            and d[at + 1] == self.length - 12
            and not d[at + 2]
            and d[at + 7] | d[at + 8] << 8 | d[at + 9] << 16 == self.id
            and _crc(d[at + 1 : end - 2] + self.extra) == d[end - 2] | d[end - 1] << 8
        )

    def values(self, d: bytes, at: int) -> tuple:
        t = self.unpacker.unpack_from(d, at + 10)
        return tuple(t[a] if n == 1 else t[a : a + n] for a, n in self.spans)


# What the short ways read: a vehicle's state datagram as SITLs and
# autopilots send it at the control rate (ATTITUDE, then LOCAL_POSITION_NED);
# a companion's (ODOMETRY, and when it shares a plan its
# TRAJECTORY_REPRESENTATION_BEZIER: their last fields, quality and
# valid_points, are never zero when sent); a rotor command. The fields of a
# companion's state are the arguments of protocol.state_from_odometry after
# the stamp, and of protocol.plan_from_bezier.
ODOMETRY_FIELDS = ("time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed")
ODOMETRY_FIELDS += ("child_frame_id",)
BEZIER_FIELDS = ("time_usec", "valid_points", "pos_x", "pos_y", "pos_z", "delta", "pos_yaw")
_ATT = _Plain(mavlink2.MAVLink_attitude_message)
_POS = _Plain(mavlink2.MAVLink_local_position_ned_message)
_ODO = _Plain(mavlink2.MAVLink_odometry_message, ODOMETRY_FIELDS)
_BEZ = _Plain(mavlink2.MAVLink_trajectory_representation_bezier_message, BEZIER_FIELDS)
_ACT = _Plain(mavlink2.MAVLink_set_actuator_control_target_message)


# Every reason a Codec drops a frame, as counter keys.
REJECTIONS = ("bad_crc", "unknown_id", "truncated", "malformed", "bad_signature", "replay", "unsigned_rejected")


class Codec:
    """One MAVLink system's encoder and a per-datagram parser with counters.

    ``counters`` keys: ``rx_datagrams``, ``rx_messages``, ``bad_crc``,
    ``unknown_id``, ``truncated``, ``malformed``, ``tx_messages``; with
    signing also ``bad_signature``, ``replay`` (a timestamp not newer than
    its stream's, or a new stream more than a minute old),
    ``unsigned_rejected`` and ``unsigned_accepted`` (read-only requests let
    in by the policy).
    """

    def __init__(self, sysid: int, compid: int = 1, signing: Signing | None = None) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        # Frames are parsed by a second MAVLink object that holds no key:
        # signatures and replays are checked here (``_admit``), in an order
        # pymavlink does not use (signature first, then the timestamp).
        self._rx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx.robust_parsing = True
        self.sysid = sysid
        self.compid = compid
        self.counters: Counter[str] = Counter()
        self.signing = signing
        self._streams: dict[tuple[int, int, int], int] = {}
        self._newest = 0  # the newest good timestamp seen, ours included
        if signing is not None:
            sg = self.mav.signing
            sg.secret_key = signing.key
            sg.link_id = signing.link_id
            sg.sign_outgoing = True
            sg.timestamp = signing_timestamp()

    def encode(self, msg: Any) -> bytes:
        """One frame, with the sequence number advanced as MAVLink.send does
        (receivers count lost packets by its gaps); signed with a timestamp
        that never goes back and never falls behind the clock."""
        self.counters["tx_messages"] += 1
        mav_ = self.mav
        if self.signing is not None:
            mav_.signing.timestamp = max(mav_.signing.timestamp, signing_timestamp())
        buf = msg.pack(mav_)
        mav_.seq = (mav_.seq + 1) % 256
        mav_.total_packets_sent += 1
        mav_.total_bytes_sent += len(buf)
        return buf

    def encode_values(self, cls: type, *values: Any) -> bytes:
        """The frame ``cls(*values).pack()`` would give, built without the
        message object: for the messages sent at the control rate (a
        vehicle's state, a companion's state, plan and rotor command).
        ``values`` in the constructor's order, arrays as sequences of their
        length; signing falls back to pymavlink."""
        if self.signing is not None:
            return self.encode(cls(*values))
        self.counters["tx_messages"] += 1
        mav_ = self.mav
        spec = _ENCODE_SPECS.get(cls)
        if spec is None:
            spec = _ENCODE_SPECS[cls] = _encode_plan(cls)
        unpacker, msgid, crc_extra, wire = spec
        if wire is None:
            payload = unpacker.pack(*values)
        else:
            flat: list = []
            for k, length in wire:
                if length:
                    flat.extend(values[k])
                else:
                    flat.append(values[k])
            payload = unpacker.pack(*flat)
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:  # MAVLink 2 trims trailing zeros
            plen -= 1
        head = _HEADER.pack(0xFD, plen, 0, 0, mav_.seq, mav_.srcSystem, mav_.srcComponent, msgid & 0xFFFF, msgid >> 16)
        body = head + payload[:plen]
        crc = _crc(body[1:] + bytes((crc_extra,)))
        mav_.seq = (mav_.seq + 1) % 256
        mav_.total_packets_sent += 1
        mav_.total_bytes_sent += len(body) + 2
        return body + _CRC.pack(crc)

    def decode(self, datagram: bytes) -> list[Any]:
        """The valid messages in one datagram; everything else is counted.

        A datagram that is a whole number of frames (the usual case: one, or
        a vehicle's state messages sent together) is decoded frame by frame
        with pymavlink's frame decoder, or for the hot 100 Hz messages a
        faster one giving the same result; anything else goes through
        pymavlink's byte-at-a-time parser.
        """
        self.counters["rx_datagrams"] += 1
        frames = split_frames(datagram)
        if frames is None:
            return self._decode_stream(datagram)
        out = []
        for a, b in frames:
            m = self.decode_frame(datagram[a:b])
            if m is not None:
                out.append(m)
        return out

    def state_pair(self, d: bytes, sysid: int) -> tuple | None:
        """The 100 Hz state datagram of ``sysid``'s autopilot, without
        message objects: ((time_boot_ms, roll, pitch, yaw, rollspeed,
        pitchspeed, yawspeed), (time_boot_ms, x, y, z, vx, vy, vz)), the
        values ``decode`` gives its ATTITUDE and LOCAL_POSITION_NED, and
        counted as it counts them. None, with nothing counted, for any other
        datagram (a trimmed payload, another sender, a bad CRC, signing on):
        ``decode`` then decides. A differential test holds the two together.
        A companion's vehicle sends little else, and its cost was half a
        step's reading of the vehicle (the messages' objects)."""
        e = _ATT.length
        if (
            len(d) != e + _POS.length
            or self.signing is not None
            or d[5] != sysid
            or d[e + 5] != sysid
            or not _ATT.at(d, 0)
            or not _POS.at(d, e)
        ):
            return None
        self._count(1, 2)
        return _ATT.values(d, 0), _POS.values(d, e)

    def peer_state(self, d: bytes) -> tuple | None:
        """A companion's state datagram, without message objects: (sysid,
        compid, ODOMETRY's values, its plan's or None), the values as
        ``ODOMETRY_FIELDS`` and ``BEZIER_FIELDS`` name them, and counted as
        ``decode`` counts them. None, with nothing counted, for any other
        datagram (a trimmed payload, two senders, a bad CRC, signing on):
        ``decode`` then decides. A differential test holds the two
        together."""
        n, e = len(d), _ODO.length
        if (n != e and n != e + _BEZ.length) or self.signing is not None or not _ODO.at(d, 0):
            return None
        plan = None
        if n > e:
            if d[e + 5] != d[5] or d[e + 6] != d[6] or not _BEZ.at(d, e):
                return None
            plan = _BEZ.values(d, e)
        self._count(1, 1 if plan is None else 2)
        return d[5], d[6], _ODO.values(d, 0), plan

    def actuator_command(self, d: bytes) -> tuple | None:
        """A datagram of one SET_ACTUATOR_CONTROL_TARGET (a companion's
        rotor command, every step), without its message object: (sysid,
        compid, its constructor's values), counted as ``decode`` counts it.
        None, with nothing counted, for any other datagram (a trimmed
        payload, a bad CRC, signing on): ``decode`` then decides."""
        if len(d) != _ACT.length or self.signing is not None or not _ACT.at(d, 0):
            return None
        self._count(1, 1)
        return d[5], d[6], _ACT.values(d, 0)

    def _count(self, datagrams: int, messages: int) -> None:
        c = self.counters
        c["rx_datagrams"] += datagrams
        c["rx_messages"] += messages

    def decode_frame(self, frame: bytes) -> Any | None:
        """One whole frame (its length fields agree with its size): the
        message, or None with the reason counted."""
        m = None
        if frame[0] == 0xFD and frame[2] & ~1 == 0:
            plan = _FAST_DECODE.get(frame[7] | frame[8] << 8 | frame[9] << 16)
            if plan is not None:
                m = self._decode_fast(frame, plan)
                if m is None:
                    return None
        if m is None:
            try:
                m = self._rx.decode(bytearray(frame))
            except mavlink2.MAVError as exc:
                self._count_reason(str(exc))
                return None
            except Exception:
                self.counters["malformed"] += 1
                return None
            if isinstance(m, mavlink2.MAVLink_unknown):
                self.counters["unknown_id"] += 1
                return None
        if self.signing is not None and not self._admit(m, frame):
            return None
        self.counters["rx_messages"] += 1
        return m

    def _decode_stream(self, datagram: bytes) -> list[Any]:
        """A datagram that is not a whole number of frames: its valid frames,
        and at least one rejection counted for the rest (pymavlink's parser
        skips some garbage, such as bytes before a start marker, silently)."""
        out = []
        parser = self._rx
        rejected = sum(self.counters[k] for k in REJECTIONS)
        try:
            msgs = parser.parse_buffer(datagram) or []
        except Exception:
            self.counters["malformed"] += 1
            msgs = []
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self._count_reason(str(getattr(m, "reason", "")))
                continue
            if kind == "UNKNOWN" or isinstance(m, mavlink2.MAVLink_unknown):
                self.counters["unknown_id"] += 1
                continue
            if self.signing is not None and not self._admit(m, bytes(m.get_msgbuf())):
                continue
            out.append(m)
        self.counters["rx_messages"] += len(out)
        # A frame cut short by the end of the datagram stays in the parser's
        # buffer: count it and drop it, so it cannot corrupt the next one.
        if len(parser.buf) - parser.buf_index > 0:
            self.counters["truncated"] += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
            parser.have_prefix_error = False
        if sum(self.counters[k] for k in REJECTIONS) == rejected:
            self.counters["malformed"] += 1
        return out

    def _admit(self, m: Any, frame: bytes) -> bool:
        """Signing policy for one CRC-valid frame: a good signature and a
        fresh timestamp, or an unsigned read-only request if allowed."""
        signed = frame[0] == 0xFD and frame[2] & 1 and len(frame) >= 25
        if not signed:
            if self.signing.allow_unsigned_readonly and is_readonly(m):
                self.counters["unsigned_accepted"] += 1
                return True
            self.counters["unsigned_rejected"] += 1
            return False
        sig = hashlib.sha256(self.signing.key + frame[:-6]).digest()[:6]
        if sig != frame[-6:]:
            self.counters["bad_signature"] += 1
            return False
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])
        last = self._streams.get(stream)
        now = max(self._newest, signing_timestamp())
        if (last is not None and stamp <= last) or (last is None and stamp < now - int(SIGNING_NEW_STREAM_S * 1e5)):
            self.counters["replay"] += 1
            return False
        self._streams[stream] = stamp
        self._newest = max(self._newest, stamp)
        m._signed = True
        return True

    def _decode_fast(self, frame: bytes, plan: tuple) -> Any | None:
        """A MAVLink 2 frame of a hot message (the state and actuator
        messages sent at 100 Hz): the same checks and result as pymavlink's
        decoder (a differential test holds them together); None if rejected."""
        cls, unpacker, crc_extra, fields, fixed = plan
        plen = frame[1]
        end = 10 + plen
        if len(frame) != end + 2 + (13 if frame[2] & 1 else 0):
            self.counters["malformed"] += 1
            return None
        crc = frame[end] | frame[end + 1] << 8
        if _crc(frame[1:end] + bytes((crc_extra,))) != crc:
            self.counters["bad_crc"] += 1
            return None
        payload = frame[10:end]
        size = unpacker.size
        t = unpacker.unpack(payload[:size] if plen >= size else payload + bytes(size - plen))
        # The message as pymavlink's constructor leaves it, without running
        # it (half of this decoder's time went there): the attributes its
        # __init__ sets alike for the class, then the header and the fields.
        m = object.__new__(cls)
        d = m.__dict__
        d.update(fixed)
        d["_header"] = mavlink2.MAVLink_header(
            frame[7] | frame[8] << 8 | frame[9] << 16, frame[2], frame[3], plen, frame[4], frame[5], frame[6]
        )
        d["_payload"] = payload
        d["_crc"] = crc
        d["_msgbuf"] = bytearray(frame)
        for name, a, n, raw_name in fields:  # length 1: a scalar; more: an array; 0: a char field
            if n == 1:
                d[name] = t[a]
            elif n:
                d[name] = list(t[a : a + n])
            else:  # as the constructor keeps it: the bytes (NULs stripped), and the text to the first NUL
                raw = d[raw_name] = t[a].rstrip(b"\x00")
                d[name] = raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")
        return m

    def _count_reason(self, reason: str) -> None:
        if "CRC" in reason:
            self.counters["bad_crc"] += 1
        elif "signature" in reason.lower():
            self.counters["bad_signature"] += 1
        elif "unknown MAVLink message ID" in reason:
            self.counters["unknown_id"] += 1
        else:
            self.counters["malformed"] += 1


class StreamDecoder:
    """Frames out of a byte stream (serial, TCP), where a frame may arrive
    in pieces and several in one read.

    Bytes are kept until a whole frame (by its length fields) is there; it
    is then decoded by the codec like a datagram's frame. A start marker
    whose frame fails its CRC was not a frame start (noise on a serial
    line, or a payload byte after lost bytes): the search resumes one byte
    later, so one corrupt frame costs that frame, not the stream. Only a
    frame whose CRC held but which the signing policy refused is skipped
    whole. Bytes
    skipped on the way are counted (``stream_skipped_bytes``).
    """

    MAX_BUFFER = 1 << 16

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Any]:
        buf = self._buf
        buf += data
        c = self.codec.counters
        out = []
        pos = 0
        n = len(buf)
        while pos < n:
            fd, fe = buf.find(0xFD, pos), buf.find(0xFE, pos)
            starts = [s for s in (fd, fe) if s >= 0]
            if not starts:
                c["stream_skipped_bytes"] += n - pos
                pos = n
                break
            start = min(starts)
            c["stream_skipped_bytes"] += start - pos
            pos = start
            if buf[start] == 0xFD:
                if start + 3 <= n and buf[start + 2] & ~1:
                    # No MAVLink 2 frame has incompat flags beyond signing: a
                    # marker in noise, rejected now rather than after waiting
                    # for up to 280 bytes it claims.
                    pos = start + 1
                    continue
                if start + 10 > n:
                    break
                end = start + buf[start + 1] + 12 + (13 if buf[start + 2] & 1 else 0)
            else:
                if start + 6 > n:
                    break
                end = start + buf[start + 1] + 8
            if end > n:
                break
            policy = c["bad_signature"] + c["replay"] + c["unsigned_rejected"]
            m = self.codec.decode_frame(bytes(buf[start:end]))
            if m is None and c["bad_signature"] + c["replay"] + c["unsigned_rejected"] == policy:
                # Not a frame we could check (bad CRC, an unknown id whose CRC
                # cannot be checked, bad flags): the marker was noise or a
                # payload byte; look for the next marker inside it.
                pos = start + 1
                continue
            if m is not None:
                out.append(m)
            pos = end
        del buf[:pos]
        if len(buf) > self.MAX_BUFFER:  # cannot happen with valid lengths (<= 280 bytes); a guard
            c["stream_skipped_bytes"] += len(buf)
            buf.clear()
        return out
