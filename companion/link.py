"""MAVLink over UDP, thinly: addresses, a codec per system, and sockets.

Every heliform process talks MAVLink 2 through this module and nothing
else touches pymavlink's parser directly. Addresses are written the way
MAVProxy and ArduPilot's SITL write them:

* ``udpin:HOST:PORT`` -- listen on HOST:PORT (replies go to whoever sent);
* ``udpout:HOST:PORT`` -- send to HOST:PORT from an ephemeral port;
* ``udp:HOST:PORT`` -- the same as ``udpin`` (MAVProxy's meaning);
* ``HOST:PORT`` -- the same as ``udpout``.

A datagram is parsed on its own: a truncated or corrupt frame never leaks
into the next datagram, and every rejection is counted by reason.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from collections import Counter
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

try:  # pymavlink depends on fastcrc and uses it the same way
    from fastcrc.crc16 import mcrf4xx as _fast_crc
except ImportError:  # pragma: no cover
    _fast_crc = None

# pymavlink's dialect module holds the message classes and constants; it is
# the only pymavlink import the rest of heliform needs (``link.mav``).
mav = mavlink2


_SCALAR_SPECS: dict[type, tuple] = {}
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def _crc(data: bytes) -> int:
    """CRC-16/MCRF4XX (X.25) as MAVLink uses it; fastcrc when installed."""
    if _fast_crc is not None:
        return _fast_crc(data)
    return x25crc(data).crc


def split_frames(data: bytes) -> list[tuple[int, int]] | None:
    """[(start, end)] of the MAVLink frames that tile ``data`` exactly, by
    their length fields; None if they do not (then the stream parser decides)."""
    n = len(data)
    pos = 0
    out = []
    while pos < n:
        magic = data[pos]
        if magic == 0xFD:
            if pos + 3 > n:
                return None
            end = pos + data[pos + 1] + 12 + (13 if data[pos + 2] & 1 else 0)
        elif magic == 0xFE:
            if pos + 2 > n:
                return None
            end = pos + data[pos + 1] + 8
        else:
            return None
        if end > n:
            return None
        out.append((pos, end))
        pos = end
    return out or None


def _decode_plan(cls: type) -> tuple:
    """(class, unpacker, crc_extra, [(start, length)] per constructor argument)."""
    lengths = list(cls.lengths)
    starts = [sum(lengths[:k]) for k in range(len(lengths))]
    fields = [(starts[o], lengths[o]) for o in cls.orders]
    return cls, cls.unpacker, cls.crc_extra, fields


_FAST_DECODE = {
    c.id: _decode_plan(c)
    for c in (
        mavlink2.MAVLink_heartbeat_message,
        mavlink2.MAVLink_attitude_message,
        mavlink2.MAVLink_local_position_ned_message,
        mavlink2.MAVLink_set_actuator_control_target_message,
        mavlink2.MAVLink_odometry_message,
    )
}


class AddressError(ValueError):
    """An address that cannot be used; the message says which and why."""


@dataclass(frozen=True)
class Address:
    mode: str  # "in" (bind and listen) or "out" (send to)
    host: str
    port: int

    @property
    def sockaddr(self) -> tuple[str, int]:
        return (self.host, self.port)

    def __str__(self) -> str:
        return f"udp{self.mode}:{self.host}:{self.port}"


def parse_address(text: str) -> Address:
    """Parse a MAVProxy-style UDP address; raises AddressError."""
    raw = str(text).strip()
    if not raw:
        raise AddressError("empty address; expected e.g. udpout:127.0.0.1:14550")
    scheme, _, rest = raw.partition(":") if raw.split(":", 1)[0] in ("udp", "udpin", "udpout", "tcp") else ("", "", raw)
    if scheme == "tcp":
        raise AddressError(f"{raw!r}: only UDP is supported (udpin:, udpout:, udp:)")
    mode = {"": "out", "udpout": "out", "udpin": "in", "udp": "in"}[scheme]
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise AddressError(f"{raw!r}: expected HOST:PORT after the scheme (e.g. udpout:127.0.0.1:14550)")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise AddressError(f"{raw!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536 and not (mode == "in" and port == 0):
        raise AddressError(f"{raw!r}: port {port} is outside 1..65535")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        try:
            host = socket.gethostbyname(host)
        except OSError:
            raise AddressError(f"{raw!r}: cannot resolve host {host!r}") from None
    return Address(mode, host, port)


class Codec:
    """One MAVLink system's encoder and a per-datagram parser with counters.

    ``counters`` keys: ``rx_datagrams``, ``rx_messages``, ``bad_crc``,
    ``unknown_id``, ``truncated``, ``malformed``, ``tx_messages``.
    """

    def __init__(self, sysid: int, compid: int = 1) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.sysid = sysid
        self.compid = compid
        self.counters: Counter[str] = Counter()

    def encode(self, msg: Any) -> bytes:
        """One frame, with the sequence number advanced as MAVLink.send does
        (receivers count lost packets by its gaps)."""
        self.counters["tx_messages"] += 1
        mav_ = self.mav
        buf = msg.pack(mav_)
        mav_.seq = (mav_.seq + 1) % 256
        mav_.total_packets_sent += 1
        mav_.total_bytes_sent += len(buf)
        return buf

    def encode_scalars(self, cls: type, *values: float) -> bytes:
        """The frame ``cls(*values).pack()`` would give, built without the
        message object: the simulator sends two of these per vehicle per
        step. Only for messages of scalar fields whose wire order is their
        declaration order (checked); signing falls back to pymavlink."""
        self.counters["tx_messages"] += 1
        mav_ = self.mav
        if mav_.signing.sign_outgoing:
            self.counters["tx_messages"] -= 1
            return self.encode(cls(*values))
        spec = _SCALAR_SPECS.get(cls)
        if spec is None:
            if list(cls.fieldnames) != list(cls.ordered_fieldnames) or any(cls.array_lengths):
                raise TypeError(f"{cls.__name__} is not a plain scalar message")
            spec = _SCALAR_SPECS[cls] = (cls.unpacker, cls.id, cls.crc_extra)
        unpacker, msgid, crc_extra = spec
        payload = unpacker.pack(*values)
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
            frame = datagram[a:b]
            if frame[0] == 0xFD and frame[2] == 0:
                plan = _FAST_DECODE.get(frame[7] | frame[8] << 8 | frame[9] << 16)
                if plan is not None:
                    out.extend(self._decode_fast(frame, plan))
                    continue
            try:
                m = self.mav.decode(bytearray(frame))
            except mavlink2.MAVError as exc:
                self._count_reason(str(exc))
                continue
            except Exception:
                self.counters["malformed"] += 1
                continue
            if isinstance(m, mavlink2.MAVLink_unknown):
                self.counters["unknown_id"] += 1
                continue
            self.counters["rx_messages"] += 1
            out.append(m)
        return out

    def _decode_stream(self, datagram: bytes) -> list[Any]:
        out = []
        parser = self.mav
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
        return out

    def _decode_fast(self, datagram: bytes, plan: tuple) -> list[Any]:
        """An unsigned MAVLink 2 frame of a hot message (the state and
        actuator messages sent at 100 Hz): the same checks and result as
        pymavlink's decoder (a differential test holds them together)."""
        cls, unpacker, crc_extra, fields = plan
        plen = datagram[1]
        msgid = datagram[7] | datagram[8] << 8 | datagram[9] << 16
        if self.mav.signing.secret_key is not None:  # signing is verified by pymavlink only
            try:
                m = self.mav.decode(bytearray(datagram))
            except mavlink2.MAVError as exc:
                self._count_reason(str(exc))
                return []
            self.counters["rx_messages"] += 1
            return [m]
        if _crc(datagram[1 : 10 + plen] + bytes((crc_extra,))) != (datagram[-2] | datagram[-1] << 8):
            self.counters["bad_crc"] += 1
            return []
        payload = datagram[10 : 10 + plen]
        if plen < unpacker.size:
            payload = payload + bytes(unpacker.size - plen)
        t = unpacker.unpack(payload[: unpacker.size])
        m = cls(*[t[a] if length == 1 else list(t[a : a + length]) for a, length in fields])
        m._header = mavlink2.MAVLink_header(msgid, 0, datagram[3], plen, datagram[4], datagram[5], datagram[6])
        m._payload = payload[:plen]
        m._crc = datagram[-2] | datagram[-1] << 8
        self.counters["rx_messages"] += 1
        return [m]

    def _count_reason(self, reason: str) -> None:
        if "CRC" in reason:
            self.counters["bad_crc"] += 1
        elif "signature" in reason.lower():
            self.counters["bad_signature"] += 1
        elif "unknown MAVLink message ID" in reason:
            self.counters["unknown_id"] += 1
        else:
            self.counters["malformed"] += 1


def udp_socket(bind: tuple[str, int] | None = None, buffer_bytes: int = 1 << 20) -> socket.socket:
    """A non-blocking UDP socket, bound if asked; raises AddressError."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, buffer_bytes)
        if bind is not None:
            s.bind(bind)
    except OSError as exc:
        s.close()
        where = f"{bind[0]}:{bind[1]}" if bind else "an ephemeral port"
        raise AddressError(f"cannot bind UDP {where}: {exc.strerror or exc}") from None
    return s
