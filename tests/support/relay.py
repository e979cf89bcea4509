"""A lossy UDP relay for tests: drop, delay, duplicate and reorder datagrams.

The ``netem`` qdisc is not available everywhere the tests run, so this is
the lossy link: one listening port per destination, forwarding both ways
like a full-cone NAT. A datagram from client C to listening port L (route
L -> D) leaves from an upstream socket of its own for C, so whatever D (or
anyone) sends back to that socket returns to C from L: a MAVLink peer that
answers the address it heard from stays behind the relay in both
directions.

Every datagram, in either direction, independently (one seeded generator,
the same number of draws per datagram, so a seed fixes the whole pattern):

* dropped with probability ``drop``;
* otherwise delivered after ``delay_s`` + U(0, ``jitter_s``), plus
  ``reorder_s`` with probability ``reorder`` (held back, so the datagrams
  behind it overtake it);
* and with probability ``duplicate`` delivered a second time, with its own
  delay.

A datagram is never sent before it is due, so every delay is at least the
set one; how late the relay itself was is counted (``late_max_s``).

As a subprocess, so that it shares no GIL with the test (``RelayProcess``)::

    python tests/support/relay.py --route 127.0.0.1:0=127.0.0.1:14701 \\
        --route 127.0.0.1:0=127.0.0.1:14702 --drop 0.1 --delay 0.03 --jitter 0.005 --seed 1

prints ``{"ports": [...]}`` (the bound listening ports, in route order) on
one line once it listens, relays until SIGTERM, SIGINT or the end of its
stdin (a pipe), then prints ``{"counters": {...}}`` and exits 0. ``Relay``
is the same in a thread (``start`` / ``stop``).
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import os
import random
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

MAX_DATAGRAMS_PER_READ = 256  # per socket per wake-up: one flooded socket cannot starve the others


@dataclass(frozen=True)
class Impairment:
    """What the link does to each datagram (probabilities per datagram; seconds)."""

    drop: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.005

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        for name in ("delay_s", "jitter_s", "reorder_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0 s, got {getattr(self, name)}")


@dataclass
class _Route:
    listen: socket.socket
    dest: tuple[str, int]
    upstream: dict[tuple[str, int], socket.socket]  # client address -> its socket towards dest


class Relay:
    """Relay ``routes`` (listen (host, port) -> destination (host, port));
    port 0 listens on an ephemeral port (``ports`` after construction)."""

    def __init__(
        self,
        routes: list[tuple[tuple[str, int], tuple[str, int]]],
        impairment: Impairment = Impairment(),
        seed: int = 0,
    ) -> None:
        self.impairment = impairment
        self.rng = random.Random(seed)
        self.counters: Counter[str] = Counter()
        self.late_max_s = 0.0
        self.sel = selectors.DefaultSelector()
        self.routes: list[_Route] = []
        self._queue: list[tuple[float, int, socket.socket, bytes, tuple[str, int]]] = []
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        for listen, dest in routes:
            sock = self._socket(listen)
            route = _Route(sock, dest, {})
            self.routes.append(route)
            self.sel.register(sock, selectors.EVENT_READ, (route, None))

    @property
    def ports(self) -> list[int]:
        return [r.listen.getsockname()[1] for r in self.routes]

    @staticmethod
    def _socket(bind: tuple[str, int]) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        s.bind(bind)
        s.setblocking(False)
        return s

    # ------------------------------------------------------------ the link

    def _impair(self, data: bytes, out: socket.socket, to: tuple[str, int], direction: str) -> None:
        imp = self.impairment
        r = self.rng.random
        # Always five draws, whatever happens: the pattern depends on the seed and the count only.
        drop, dup, reorder, j1, j2 = r(), r(), r(), r(), r()
        self.counters[f"{direction}_received"] += 1
        if drop < imp.drop:
            self.counters[f"{direction}_dropped"] += 1
            return
        now = time.monotonic()
        delay = imp.delay_s + j1 * imp.jitter_s
        if reorder < imp.reorder:
            delay += imp.reorder_s
            self.counters[f"{direction}_held_back"] += 1
        self._schedule(now + delay, out, data, to)
        if dup < imp.duplicate:
            self.counters[f"{direction}_duplicated"] += 1
            self._schedule(now + imp.delay_s + j2 * imp.jitter_s, out, data, to)

    def _schedule(self, due: float, out: socket.socket, data: bytes, to: tuple[str, int]) -> None:
        self._seq += 1
        heapq.heappush(self._queue, (due, self._seq, out, data, to))
        self.counters["queue_max"] = max(self.counters["queue_max"], len(self._queue))

    def _read(self, key) -> None:
        route, client = key.data
        sock = key.fileobj
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an ICMP error from an earlier send
                self.counters["rx_errors"] += 1
                return
            if client is None:  # client -> listening port: out through the client's own upstream socket
                up = route.upstream.get(addr)
                if up is None:
                    up = self._socket((route.listen.getsockname()[0], 0))
                    route.upstream[addr] = up
                    self.sel.register(up, selectors.EVENT_READ, (route, addr))
                    self.counters["clients"] += 1
                self._impair(data, up, route.dest, "forward")
            else:  # anyone -> an upstream socket: back to its client, from the listening port
                self._impair(data, route.listen, client, "reverse")

    def _send_due(self) -> None:
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now:
            due, _, out, data, to = heapq.heappop(self._queue)
            self.late_max_s = max(self.late_max_s, now - due)
            try:
                out.sendto(data, to)
                self.counters["sent"] += 1
            except OSError:
                self.counters["tx_errors"] += 1

    # ------------------------------------------------------------ running

    def serve(self, stop_fd: int | None = None) -> None:
        """Relay until ``stop``, or until ``stop_fd`` (stdin) reaches its end."""
        if stop_fd is not None:
            with contextlib.suppress(OSError):  # a file epoll cannot watch (stdin from /dev/null): signals only
                self.sel.register(stop_fd, selectors.EVENT_READ, None)
        while not self._stop.is_set():
            timeout = 0.1  # wake at least this often to see stop()
            if self._queue:
                timeout = min(timeout, max(self._queue[0][0] - time.monotonic(), 0.0))
            for key, _ in self.sel.select(timeout):
                if key.data is None:
                    if not os.read(stop_fd, 4096):
                        self._stop.set()
                    continue
                self._read(key)
            self._send_due()

    def start(self) -> Relay:
        self._thread = threading.Thread(target=self.serve, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> dict:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        return self.report()

    def report(self) -> dict:
        return {
            **self.counters,
            "late_max_s": self.late_max_s,
            **{f"set_{k}": v for k, v in asdict(self.impairment).items()},
        }

    def close(self) -> None:
        for key in list(self.sel.get_map().values()):
            if isinstance(key.fileobj, socket.socket):
                key.fileobj.close()
        self.sel.close()


class RelayProcess:
    """``python tests/support/relay.py`` as a child process: ``ports`` once it
    listens, ``stop()`` returns its counters. A context manager."""

    def __init__(
        self, dests: list[tuple[str, int]], impairment: Impairment, seed: int = 0, host: str = "127.0.0.1"
    ) -> None:
        args = [sys.executable, str(Path(__file__).resolve()), "--seed", str(seed)]
        for d in dests:
            args += ["--route", f"{host}:0={d[0]}:{d[1]}"]
        imp = impairment
        args += ["--drop", repr(imp.drop), "--delay", repr(imp.delay_s), "--jitter", repr(imp.jitter_s)]
        args += ["--duplicate", repr(imp.duplicate), "--reorder", repr(imp.reorder), "--reorder-s", repr(imp.reorder_s)]
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait(timeout=10)
            raise RuntimeError(f"relay did not start (exit {self.proc.returncode})")
        self.ports: list[int] = json.loads(line)["ports"]
        self.host = host
        self.counters: dict | None = None

    def addresses(self) -> list[tuple[str, int]]:
        return [(self.host, p) for p in self.ports]

    def stop(self) -> dict:
        if self.counters is None:
            out, _ = self.proc.communicate(timeout=10)  # closes its stdin: the relay's signal to stop
            self.counters = json.loads(out.strip().splitlines()[-1])["counters"]
        return self.counters

    def __enter__(self) -> RelayProcess:
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(timeout=5)


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", int(port)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="relay.py", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--route", action="append", required=True, metavar="LISTEN=DEST", help="HOST:PORT=HOST:PORT (port 0: any)"
    )
    ap.add_argument("--drop", type=float, default=0.0, help="probability a datagram is lost")
    ap.add_argument("--delay", type=float, default=0.0, metavar="S", help="fixed one-way delay")
    ap.add_argument("--jitter", type=float, default=0.0, metavar="S", help="plus U(0, S) per datagram")
    ap.add_argument("--duplicate", type=float, default=0.0, help="probability of a second copy")
    ap.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back")
    ap.add_argument("--reorder-s", type=float, default=0.005, metavar="S", help="how long a held-back datagram waits")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    routes = []
    for r in args.route:
        listen, sep, dest = r.partition("=")
        if not sep:
            ap.error(f"--route {r!r}: expected LISTEN=DEST")
        routes.append((_hostport(listen), _hostport(dest)))
    imp = Impairment(args.drop, args.delay, args.jitter, args.duplicate, args.reorder, args.reorder_s)
    relay = Relay(routes, imp, args.seed)
    signal.signal(signal.SIGTERM, lambda *_: relay.stop())
    signal.signal(signal.SIGINT, lambda *_: relay.stop())
    print(json.dumps({"ports": relay.ports}), flush=True)
    try:
        relay.serve(sys.stdin.fileno())
    finally:
        print(json.dumps({"counters": relay.report()}), flush=True)
        relay.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
