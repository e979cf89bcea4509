"""Addresses and links, written the way MAVProxy and ArduPilot's SITL write them.

* ``udpin:HOST:PORT`` -- listen on HOST:PORT (replies go to whoever sent);
* ``udpout:HOST:PORT`` -- send to HOST:PORT from an ephemeral port;
* ``udp:HOST:PORT`` -- the same as ``udpin`` (MAVProxy's meaning);
* ``HOST:PORT`` -- the same as ``udpout``;
* ``tcp:HOST:PORT`` -- connect to a TCP server (an autopilot's SITL, a router);
* ``tcpin:HOST:PORT`` -- accept one TCP client;
* ``DEVICE,BAUD`` -- a serial port, e.g. ``/dev/ttyAMA0,921600`` (a flight
  controller's TELEM port wired to the board).

:func:`open_link` turns an address into a :class:`Link`: datagrams for UDP,
bytes for TCP and serial (to be framed by ``codec.StreamDecoder``).
"""

from __future__ import annotations

import ipaddress
import os
import socket
import time
from dataclasses import dataclass


class AddressError(ValueError):
    """An address that cannot be used; the message says which and why."""


# MAVProxy's default when a serial device is given without a baud rate.
DEFAULT_BAUD = 57600
BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 2000000, 3000000)


@dataclass(frozen=True)
class Address:
    """A MAVLink endpoint as MAVProxy writes it.

    ``mode``: ``"in"`` (UDP, bound; replies go to whoever sent), ``"out"``
    (UDP, sent to), ``"tcp"`` (a TCP client), ``"tcpin"`` (a TCP server,
    one client at a time) or ``"serial"`` (``device`` at ``baud``).
    """

    mode: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def sockaddr(self) -> tuple[str, int]:
        if self.mode == "serial":
            raise AddressError(f"{self}: a serial device has no network address")
        return (self.host, self.port)

    @property
    def is_stream(self) -> bool:
        """Bytes without datagram boundaries (TCP, serial): frames need a stream parser."""
        return self.mode in ("tcp", "tcpin", "serial")

    def __str__(self) -> str:
        if self.mode == "serial":
            return f"{self.device},{self.baud}"
        if self.mode in ("tcp", "tcpin"):
            return f"{self.mode}:{self.host}:{self.port}"
        return f"udp{self.mode}:{self.host}:{self.port}"


def _parse_serial(raw: str) -> Address:
    """``DEVICE,BAUD`` (MAVProxy), ``DEVICE:BAUD`` or ``serial:DEVICE:BAUD``, or a bare device."""
    text = raw.removeprefix("serial:")
    device, sep, baud_text = text.rpartition(",") if "," in text else text.rpartition(":")
    if not sep:
        device, baud_text = text, str(DEFAULT_BAUD)
    try:
        baud = int(baud_text)
    except ValueError:
        raise AddressError(f"{raw!r}: baud rate {baud_text!r} is not a number (e.g. /dev/ttyAMA0,921600)") from None
    if baud not in BAUDS:
        raise AddressError(f"{raw!r}: {baud} is not a serial baud rate ({', '.join(map(str, BAUDS))})")
    return Address("serial", device=device, baud=baud)


def parse_address(text: str) -> Address:
    """Parse a MAVProxy-style address; raises AddressError.

    ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``udp:HOST:PORT`` (= udpin),
    ``HOST:PORT`` (= udpout), ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, and a
    serial device: ``/dev/ttyAMA0,921600`` (also ``/dev/ttyAMA0:921600``,
    ``serial:/dev/ttyAMA0:921600``, or without a baud rate: 57600).
    """
    raw = str(text).strip()
    if not raw:
        raise AddressError("empty address; expected e.g. udpout:127.0.0.1:14550 or /dev/ttyAMA0,921600")
    if raw.startswith(("/", "serial:")) or raw.upper().startswith("COM"):
        return _parse_serial(raw)
    head = raw.split(":", 1)[0]
    scheme, _, rest = raw.partition(":") if head in ("udp", "udpin", "udpout", "tcp", "tcpin") else ("", "", raw)
    mode = {"": "out", "udpout": "out", "udpin": "in", "udp": "in", "tcp": "tcp", "tcpin": "tcpin"}[scheme]
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise AddressError(f"{raw!r}: expected HOST:PORT after the scheme (e.g. udpout:127.0.0.1:14550)")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise AddressError(f"{raw!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536 and not (mode in ("in", "tcpin") and port == 0):
        raise AddressError(f"{raw!r}: port {port} is outside 1..65535")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        try:
            host = socket.gethostbyname(host)
        except OSError:
            raise AddressError(f"{raw!r}: cannot resolve host {host!r}") from None
    return Address(mode, host, port)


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


class Link:
    """One MAVLink link to an autopilot or a peer: ``fileno`` for a selector,
    ``send`` and ``receive``. UDP links deliver datagrams (each parsed on its
    own); stream links (TCP, serial) deliver bytes as they come, to be
    framed by ``codec.StreamDecoder``."""

    stream = False

    def __init__(self, address: Address) -> None:
        self.address = address
        self.counters: dict[str, int] = {"tx_bytes": 0, "rx_bytes": 0, "tx_dropped": 0}

    def fileno(self) -> int:
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        """Send one frame (or several glued); False if it could not go now
        (no peer yet, disconnected, buffer full): counted, never raised."""
        raise NotImplementedError

    def receive(self, limit: int = 256) -> list[tuple[bytes, object]]:
        """What is readable now, as (bytes, sender) pairs: at most ``limit``
        reads, so a flood cannot stall a step (the rest waits in the socket)."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class UdpLink(Link):
    """``udpout`` sends to its address from an ephemeral port; ``udpin`` is
    bound and replies to whoever sent last (MAVProxy's udpin), so an
    autopilot that sends to the board (PX4's usual companion link) is
    answered on the address it came from."""

    def __init__(self, address: Address) -> None:
        super().__init__(address)
        self.sock = udp_socket(address.sockaddr if address.mode == "in" else None)
        self.peer: tuple[str, int] | None = address.sockaddr if address.mode == "out" else None

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> bool:
        if self.peer is None:
            self.counters["tx_dropped"] += 1
            return False
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            self.counters["tx_dropped"] += 1
            return False
        self.counters["tx_bytes"] += len(data)
        return True

    def receive(self, limit: int = 256) -> list[tuple[bytes, object]]:
        out = []
        while len(out) < limit:
            try:
                data, sender = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # ICMP port unreachable from an earlier send: nothing to read
                return out
            self.counters["rx_bytes"] += len(data)
            if self.address.mode == "in":
                self.peer = sender
            out.append((data, sender))
        return out

    def close(self) -> None:
        self.sock.close()


class _StreamLink(Link):
    """A byte stream's send side: what the OS does not take now waits in an
    outbox (a partial frame must never be followed by another frame's
    bytes), up to ``OUTBOX_BYTES``; beyond that new frames are dropped and
    counted, because a link slower than what is sent must lose the newest
    frames whole rather than corrupt the stream."""

    stream = True
    OUTBOX_BYTES = 1 << 16

    def __init__(self, address: Address) -> None:
        super().__init__(address)
        self._outbox = bytearray()

    def _write(self, data: bytes) -> int | None:
        """Bytes the OS took now; None if the link is down."""
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        if self._outbox:
            n = self._write(bytes(self._outbox))
            if n is None:
                self._outbox.clear()
            else:
                del self._outbox[:n]
                self.counters["tx_bytes"] += n
        if self._outbox:
            if len(self._outbox) + len(data) > self.OUTBOX_BYTES:
                self.counters["tx_dropped"] += 1
                return False
            self._outbox += data
            return True
        n = self._write(data)
        if n is None:
            self.counters["tx_dropped"] += 1
            return False
        self.counters["tx_bytes"] += n
        self._outbox += data[n:]
        return True


class TcpLink(_StreamLink):
    """``tcp:HOST:PORT``: a TCP client that reconnects (every second) when
    the server goes away, as MAVProxy does; ``tcpin:HOST:PORT``: a server
    that serves one client at a time, the newest."""

    RETRY_S = 1.0

    def __init__(self, address: Address, connect_timeout_s: float = 5.0) -> None:
        super().__init__(address)
        self._listener: socket.socket | None = None
        self.sock: socket.socket | None = None
        self._next_try = 0.0
        if address.mode == "tcpin":
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                ls.bind(address.sockaddr)
                ls.listen(1)
            except OSError as exc:
                ls.close()
                raise AddressError(
                    f"cannot listen on TCP {address.host}:{address.port}: {exc.strerror or exc}"
                ) from None
            ls.setblocking(False)
            self._listener = ls
        else:
            try:
                self.sock = socket.create_connection(address.sockaddr, timeout=connect_timeout_s)
            except OSError as exc:
                raise AddressError(f"cannot connect to {address}: {exc.strerror or exc}") from None
            self._configure(self.sock)

    @staticmethod
    def _configure(s: socket.socket) -> None:
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a 100 Hz command must not wait for Nagle

    def fileno(self) -> int:
        if self.sock is not None:
            return self.sock.fileno()
        return self._listener.fileno() if self._listener is not None else -1

    def _drop(self) -> None:
        self._outbox.clear()  # a new connection starts on a frame boundary
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self.counters["disconnects"] = self.counters.get("disconnects", 0) + 1
        self._next_try = time.monotonic() + self.RETRY_S

    def _reconnect(self) -> None:
        if self._listener is not None:
            try:
                s, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self.sock is not None:
                self.sock.close()
            self._configure(s)
            self.sock = s
            return
        if self.sock is None and time.monotonic() >= self._next_try:
            self._next_try = time.monotonic() + self.RETRY_S
            try:
                s = socket.create_connection(self.address.sockaddr, timeout=0.2)
            except OSError:
                return
            self._configure(s)
            self.sock = s
            self.counters["reconnects"] = self.counters.get("reconnects", 0) + 1

    def _write(self, data: bytes) -> int | None:
        if self.sock is None:
            self._reconnect()
        if self.sock is None:
            return None
        try:
            return self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._drop()
            return None

    def receive(self, limit: int = 256) -> list[tuple[bytes, object]]:
        self._reconnect()
        out = []
        while self.sock is not None and len(out) < limit:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop()
                break
            if not data:  # the other end closed
                self._drop()
                break
            self.counters["rx_bytes"] += len(data)
            out.append((data, self.address))
        return out

    def close(self) -> None:
        for s in (self.sock, self._listener):
            if s is not None:
                s.close()
        self.sock = self._listener = None


class SerialLink(_StreamLink):
    """A serial device (a flight controller's TELEM port), raw 8N1 with no
    flow control, read and written without blocking (pyserial)."""

    def __init__(self, address: Address) -> None:
        super().__init__(address)
        try:
            import serial  # pyserial: imported here so UDP-only programs never need it
        except ImportError:
            raise AddressError(f"{address}: serial links need pyserial (pip install pyserial)") from None
        try:
            self.port = serial.Serial(address.device, address.baud, timeout=0, write_timeout=0, exclusive=True)
        except (OSError, ValueError, serial.SerialException) as exc:
            code = getattr(exc, "errno", None)
            reason = os.strerror(code) if isinstance(code, int) else str(exc)
            raise AddressError(f"cannot open serial device {address.device}: {reason}") from None
        self._serial_error = serial.SerialException

    def fileno(self) -> int:
        return self.port.fileno()

    def _write(self, data: bytes) -> int | None:
        try:
            return self.port.write(data) or 0
        except (OSError, self._serial_error):
            return None

    def receive(self, limit: int = 256) -> list[tuple[bytes, object]]:
        try:
            data = self.port.read(self.port.in_waiting or 1)
        except (OSError, self._serial_error):
            return []
        if not data:
            return []
        self.counters["rx_bytes"] += len(data)
        return [(data, self.address)]

    def close(self) -> None:
        self.port.close()


def open_link(address: Address) -> Link:
    """The link an address asks for; raises AddressError with one clear
    message (a busy port, an address this host lacks, a missing device)."""
    if address.mode in ("in", "out"):
        return UdpLink(address)
    if address.mode in ("tcp", "tcpin"):
        return TcpLink(address)
    return SerialLink(address)
