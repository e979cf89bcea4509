"""Addresses and sockets, written the way MAVProxy and ArduPilot's SITL write them.

* ``udpin:HOST:PORT`` -- listen on HOST:PORT (replies go to whoever sent);
* ``udpout:HOST:PORT`` -- send to HOST:PORT from an ephemeral port;
* ``udp:HOST:PORT`` -- the same as ``udpin`` (MAVProxy's meaning);
* ``HOST:PORT`` -- the same as ``udpout``.
"""

from __future__ import annotations

import ipaddress
import socket
from dataclasses import dataclass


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
