"""Addresses as MAVProxy writes them, and the links behind them: UDP in and
out, TCP client and server, a serial line (a real pseudo-terminal pair),
and the stream decoder that frames TCP and serial bytes.

The reference for decoding is pymavlink's own parser fed the same bytes.
"""

from __future__ import annotations

import os
import selectors
import socket
import time

import numpy as np
import pytest

from companion.mav.codec import Codec, StreamDecoder, mav
from companion.mav.link import AddressError, TcpLink, open_link, parse_address


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14550"),
        ("udpin:0.0.0.0:14561", "udpin:0.0.0.0:14561"),
        ("udp:127.0.0.1:14550", "udpin:127.0.0.1:14550"),
        ("127.0.0.1:5000", "udpout:127.0.0.1:5000"),
        ("udpout:localhost:14550", "udpout:127.0.0.1:14550"),
        ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760"),
        ("tcpin:0.0.0.0:5760", "tcpin:0.0.0.0:5760"),
        ("/dev/ttyAMA0,921600", "/dev/ttyAMA0,921600"),
        ("/dev/ttyAMA0:921600", "/dev/ttyAMA0,921600"),
        ("serial:/dev/ttyS0:115200", "/dev/ttyS0,115200"),
        ("/dev/ttyUSB0", "/dev/ttyUSB0,57600"),
    ],
)
def test_addresses_in_mavproxy_form(text, expected):
    assert str(parse_address(text)) == expected


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("udpout:127.0.0.1:0", "'udpout:127.0.0.1:0': port 0 is outside 1..65535"),
        ("tcp:127.0.0.1:99999", "'tcp:127.0.0.1:99999': port 99999 is outside 1..65535"),
        ("udpout:127.0.0.1:http", "'udpout:127.0.0.1:http': port 'http' is not a number"),
        (
            "udpout:no-such-host.invalid:14550",
            "'udpout:no-such-host.invalid:14550': cannot resolve host 'no-such-host.invalid'",
        ),
        ("14550", "'14550': expected HOST:PORT after the scheme (e.g. udpout:127.0.0.1:14550)"),
        ("", "empty address; expected e.g. udpout:127.0.0.1:14550 or /dev/ttyAMA0,921600"),
        ("/dev/ttyAMA0,fast", "'/dev/ttyAMA0,fast': baud rate 'fast' is not a number (e.g. /dev/ttyAMA0,921600)"),
    ],
)
def test_bad_addresses_say_what_is_wrong(text, message):
    with pytest.raises(AddressError) as info:
        parse_address(text)
    assert str(info.value) == message


def test_a_bad_baud_rate_names_the_rates():
    with pytest.raises(AddressError, match=r"921601 is not a serial baud rate \(9600, .*921600"):
        parse_address("/dev/ttyAMA0,921601")


def test_opening_what_is_not_there_says_so_in_one_line(tmp_path):
    with pytest.raises(AddressError, match=r"^cannot open serial device .*/nothing: No such file or directory$"):
        open_link(parse_address(f"{tmp_path}/nothing,921600"))
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    with pytest.raises(AddressError, match=rf"^cannot bind UDP 127.0.0.1:{port}: Address already in use$"):
        open_link(parse_address(f"udpin:127.0.0.1:{port}"))
    busy.close()
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nobody listens there now
    with pytest.raises(AddressError, match=rf"^cannot connect to tcp:127.0.0.1:{port}: Connection refused$"):
        open_link(parse_address(f"tcp:127.0.0.1:{port}"))
    with pytest.raises(AddressError, match=r"^cannot bind UDP 192.0.2.1:14550: Cannot assign requested address$"):
        open_link(parse_address("udpin:192.0.2.1:14550"))  # TEST-NET-1: an address this host lacks


def frames(n: int, sysid: int = 1) -> list[bytes]:
    """n distinct, valid MAVLink 2 frames of several kinds."""
    c = Codec(sysid, 1)
    out = []
    for k in range(n):
        if k % 3 == 0:
            msg = mav.MAVLink_attitude_message(k, 0.1 * k, 0.2, 0.3, 0.0, 0.0, 0.0)
        elif k % 3 == 1:
            msg = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_HELICOPTER, mav.MAV_AUTOPILOT_PX4, 0, k, 4, 3)
        else:
            msg = mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, f"frame {k}".encode())
        out.append(c.encode(msg))
    return out


def test_the_stream_decoder_reassembles_frames_cut_anywhere():
    """Frames cut into random pieces (a serial read returns whatever is
    there) come out whole, in order, exactly as pymavlink parses them."""
    rng = np.random.default_rng(1)
    data = b"".join(frames(300))
    dec = StreamDecoder(Codec(9, 1))
    got = []
    pos = 0
    while pos < len(data):
        step = int(rng.integers(1, 40))
        got += dec.feed(data[pos : pos + step])
        pos += step
    ref = mav.MAVLink(None)
    want = ref.parse_buffer(data)
    assert [m.get_msgbuf() for m in got] == [m.get_msgbuf() for m in want]
    assert len(got) == 300


def test_the_stream_decoder_loses_only_what_noise_hit():
    """Noise between frames and a corrupted byte inside one: every frame the
    noise did not touch is decoded; the hit frame is lost and counted."""
    rng = np.random.default_rng(2)
    good = frames(60)
    stream = bytearray()
    hit = set(range(5, 60, 10))
    for k, f in enumerate(good):
        stream += bytes(rng.integers(0, 256, int(rng.integers(0, 12)), dtype=np.uint8))  # line noise, markers too
        f = bytearray(f)
        if k in hit:
            f[len(f) // 2] ^= 0x5A
        stream += f
    codec = Codec(9, 1)
    dec = StreamDecoder(codec)
    got = []
    for pos in range(0, len(stream), 17):
        got += dec.feed(bytes(stream[pos : pos + 17]))
    bufs = {bytes(m.get_msgbuf()) for m in got}
    assert all(bytes(good[k]) in bufs for k in range(60) if k not in hit)
    assert codec.counters["bad_crc"] >= len(hit)


def pump(link, until, timeout=5.0):
    end = time.monotonic() + timeout
    got = b""
    while time.monotonic() < end:
        for data, _ in link.receive():
            got += data
        if until(got):
            return got
        time.sleep(0.005)
    return got


def test_udpin_replies_to_whoever_sent():
    server = open_link(parse_address("udpin:127.0.0.1:0"))
    port = server.sock.getsockname()[1]
    assert not server.send(b"nobody yet")  # no peer: counted, not raised
    assert server.counters["tx_dropped"] == 1
    client = open_link(parse_address(f"udpout:127.0.0.1:{port}"))
    assert client.send(b"hello")
    assert pump(server, lambda g: g == b"hello") == b"hello"
    assert server.send(b"back")
    assert pump(client, lambda g: g == b"back") == b"back"
    server.close()
    client.close()


def test_tcp_link_carries_frames_and_reconnects():
    server = open_link(parse_address("tcpin:127.0.0.1:0"))
    port = server._listener.getsockname()[1]
    client = open_link(parse_address(f"tcp:127.0.0.1:{port}"))
    data = b"".join(frames(50))
    assert client.send(data)
    got = pump(server, lambda g: len(g) >= len(data))
    assert got == data
    # The server goes away and comes back: the client reconnects by itself.
    server.close()
    pump(client, lambda g: client.sock is None, timeout=2.0)
    server = TcpLink(parse_address(f"tcpin:127.0.0.1:{port}"))
    end = time.monotonic() + 10
    while time.monotonic() < end and not (client.send(data[:10]) and client.sock is not None):
        time.sleep(0.05)
    client._outbox.clear()
    assert client.sock is not None and client.counters.get("reconnects", 0) >= 1
    client.close()
    server.close()


def test_serial_link_over_a_pseudo_terminal():
    """A real pty pair stands for the TELEM cable: what the companion writes
    arrives at the flight controller's end whole, and back."""
    fc, board = os.openpty()
    link = open_link(parse_address(f"{os.ttyname(board)},921600"))
    os.close(board)
    try:
        os.set_blocking(fc, False)
        data = b"".join(frames(40))
        assert link.send(data)
        got = b""
        end = time.monotonic() + 5
        while len(got) < len(data) and time.monotonic() < end:
            try:
                got += os.read(fc, 4096)
            except BlockingIOError:
                time.sleep(0.005)
        assert got == data
        os.write(fc, data)
        dec = StreamDecoder(Codec(9, 1))
        msgs = []
        sel = selectors.DefaultSelector()
        sel.register(link, selectors.EVENT_READ)
        end = time.monotonic() + 5
        while len(msgs) < 40 and time.monotonic() < end:
            sel.select(0.1)
            for chunk, _ in link.receive():
                msgs += dec.feed(chunk)
        assert len(msgs) == 40
    finally:
        link.close()
        os.close(fc)


def test_a_flood_is_read_in_bounded_batches():
    """At most ``limit`` datagrams per call: a flood cannot stall a step; the
    rest waits in the socket for the next call, none lost."""
    server = open_link(parse_address("udpin:127.0.0.1:0"))
    client = open_link(parse_address(f"udpout:127.0.0.1:{server.sock.getsockname()[1]}"))
    for k in range(300):
        client.send(k.to_bytes(2, "little"))
    time.sleep(0.2)
    first = server.receive(256)
    rest = server.receive(256)
    assert len(first) == 256 and len(rest) == 44
    assert [int.from_bytes(d, "little") for d, _ in first + rest] == list(range(300))
    server.close()
    client.close()
