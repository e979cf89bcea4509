"""Lossy links (the hardening issue): a relay that drops, delays, duplicates
and reorders datagrams (``tests/support/relay.py``), checked on its own, then put
between a companion and its vehicle and between all six companions of the
paper's scenario."""

from __future__ import annotations

import json
import math
import selectors
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from support.flight import Flight, write_scenario
from support.relay import Impairment, Relay, RelayProcess

from companion.config.statelog import read_state_log
from companion.mav.protocol import COMPANION_COMPID

ROOT = Path(__file__).resolve().parents[2]
PROBE = struct.Struct("<Id")  # sequence number, time.monotonic() at sending (one clock for all processes)


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)  # nothing lost in our own buffers
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _probe(dest: tuple[str, int], relay_addr: tuple[str, int], n: int, rate_hz: float, quiet_s: float = 0.3):
    """Send ``n`` probes at ``rate_hz`` through the relay to the socket ``dest``;
    returns [(seq, one-way delay s)] in arrival order."""
    tx, rx = _udp(), dest
    sel = selectors.DefaultSelector()
    sel.register(rx, selectors.EVENT_READ)
    arrivals = []
    start = time.monotonic()
    sent = 0
    last = start
    try:
        while True:
            now = time.monotonic()
            while sent < n and now >= start + sent / rate_hz:
                tx.sendto(PROBE.pack(sent, time.monotonic()), relay_addr)
                sent += 1
                last = now
            if sent == n and now - last > quiet_s:
                return arrivals
            wait = start + sent / rate_hz - now if sent < n else quiet_s
            for _ in sel.select(max(wait, 0.0)):
                while True:
                    try:
                        data, _ = rx.recvfrom(64)
                    except BlockingIOError:
                        break
                    seq, t_sent = PROBE.unpack(data)
                    arrivals.append((seq, time.monotonic() - t_sent))
    finally:
        sel.close()
        tx.close()


def _within(count: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    """``count`` successes of ``n`` Bernoulli(p) trials within ``sigmas`` binomial standard deviations of n p."""
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


def test_relay_drops_duplicates_reorders_at_the_set_rates():
    """4000 probes at 2 kHz through a relay subprocess. The counts are
    binomial: each of the relay's decisions is an independent Bernoulli draw,
    so 4 standard deviations (two-sided, p = 6e-5 by the normal
    approximation) bound each measured rate (the seed fixes the outcome; the
    bound is what any seed should meet). No jitter here, so that every
    overtaking comes from a held-back datagram and can be counted."""
    imp = Impairment(drop=0.10, delay_s=0.020, duplicate=0.05, reorder=0.05, reorder_s=0.010)
    n = 4000
    dest = _udp()
    with RelayProcess([dest.getsockname()], imp, seed=11) as relay:
        arrivals = _probe(dest, relay.addresses()[0], n, rate_hz=2000.0)
        counters = relay.stop()
    dest.close()
    assert counters["forward_received"] == n  # nothing lost before the relay decided
    seqs = [s for s, _ in arrivals]
    delivered = len(set(seqs))
    dropped = n - delivered
    extra = len(seqs) - delivered
    # What the relay says it did is what the receiver saw ...
    assert counters["forward_dropped"] == dropped
    assert counters["forward_duplicated"] == extra
    # ... and happens at the set rates. A duplicate is drawn for delivered datagrams only.
    assert _within(dropped, n, imp.drop), dropped
    assert _within(extra, delivered, imp.duplicate), extra
    assert _within(counters["forward_held_back"], delivered, imp.reorder), counters["forward_held_back"]
    # Reordering observed: arrivals after a later sequence number. Without
    # jitter only a held-back datagram can be overtaken (a duplicate leaves
    # with its original), and one held 10 ms is passed by the ~20 probes sent
    # meanwhile -- unless it was among the last ones, or the relay process
    # was off the CPU for longer than the hold (2 cores shared with the test):
    # 90 %, measured 99-100 %.
    latest, late = -1, 0
    for s in seqs:
        late += s < latest
        latest = max(latest, s)
    assert 0.9 * counters["forward_held_back"] <= late <= counters["forward_held_back"], (late, counters)
    # Never early: every one-way delay is at least the set one; the held back
    # ones at least that plus the hold.
    delays = np.array([d for _, d in arrivals])
    assert delays.min() >= imp.delay_s
    assert np.sum(delays >= imp.delay_s + imp.reorder_s) >= counters["forward_held_back"]
    # And not much late: the median within 10 ms of the set delay. The relay
    # wakes from epoll in whole milliseconds, and on a 2-core machine with
    # other jobs it (and this test's receiving loop) waits for a CPU: measured
    # 1.1-1.3 ms late with a load average of 5, 3.1 ms with three busy loops
    # besides.
    assert np.median(delays) < imp.delay_s + 0.010, np.median(delays)


def test_relay_is_a_nat_both_ways_with_jitter():
    """Two clients, two destinations: each destination sees one source
    address per client, echoes to it, and each client gets its own echoes
    from the relay port it sent to, after two delays with jitter."""
    imp = Impairment(delay_s=0.010, jitter_s=0.005)
    dests = [_udp(), _udp()]
    clients = [_udp(), _udp()]
    seen_from: dict[int, set] = {0: set(), 1: set()}
    echoes: dict[int, list] = {0: [], 1: []}
    rtts = []
    sel = selectors.DefaultSelector()
    for d in dests:
        sel.register(d, selectors.EVENT_READ, "dest")
    for c in clients:
        sel.register(c, selectors.EVENT_READ, "client")

    def serve(seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            for key, _ in sel.select(left):
                while True:
                    try:
                        data, addr = key.fileobj.recvfrom(64)
                    except BlockingIOError:
                        break
                    ci, di, t0 = struct.unpack("<BBd", data)
                    if key.data == "dest":
                        seen_from[di].add((ci, addr))
                        key.fileobj.sendto(data, addr)  # echo to whoever it came from
                    else:
                        echoes[clients.index(key.fileobj)].append((ci, addr))
                        rtts.append(time.monotonic() - t0)

    n = 50
    with RelayProcess([d.getsockname() for d in dests], imp, seed=3) as relay:
        ports = relay.addresses()
        for k in range(n):
            for ci, c in enumerate(clients):
                c.sendto(struct.pack("<BBd", ci, k % 2, time.monotonic()), ports[k % 2])
            serve(0.002)
        serve(0.3)
        counters = relay.stop()
    sel.close()
    own = {c.getsockname() for c in clients}
    for s in dests + clients:
        s.close()
    # One upstream address per (client, destination), none of them a client's own.
    for di in (0, 1):
        addrs = {a for _, a in seen_from[di]}
        assert len(addrs) == 2 and len(seen_from[di]) == 2
        assert not addrs & own
    assert counters["clients"] == 4
    # Every echo back at the client that sent it, from the port it sent to.
    for ci in (0, 1):
        assert len(echoes[ci]) == n
        assert all(c == ci for c, _ in echoes[ci])
        assert {a for _, a in echoes[ci]} == set(ports)
    # Two one-way delays of 10 ms + U(0, 5 ms) each: at least 20 ms. The
    # jitter is really there: 100 round trips spread over more than half of
    # the 10 ms the two draws can add (the sum of two uniforms falls in the
    # lowest quarter of its range with probability 1/8, and in the highest
    # with 1/8: 100 trips miss one of them with probability <= 2 x 0.875^100
    # = 3e-6). (How late the relay is: the test above; here this loop's own
    # turns add to it.)
    rtts = np.array(rtts)
    assert rtts.min() >= 2 * imp.delay_s
    assert rtts.max() - rtts.min() > 0.5 * 2 * imp.jitter_s


def test_relay_same_seed_same_losses():
    """The pattern is the seed's: the same seed drops the same datagrams, another seed others."""

    def dropped(seed: int) -> set[int]:
        dest = _udp()
        relay = Relay([(("127.0.0.1", 0), dest.getsockname())], Impairment(drop=0.2), seed=seed).start()
        try:
            arrivals = _probe(dest, ("127.0.0.1", relay.ports[0]), 300, rate_hz=3000.0, quiet_s=0.1)
        finally:
            relay.stop()
            relay.close()
            dest.close()
        return set(range(300)) - {s for s, _ in arrivals}

    a, b, c = dropped(5), dropped(5), dropped(6)
    assert a == b and a != c
    assert 0 < len(a) < 300


# ------------------------------------------------------------ companion <-> vehicle

HOVER_NED = (0.0, 0.0, -10.0)


def _hover_through_relay(tmp_path, imp: Impairment, duration: float = 15.0):
    """One helicopter, 1 m and 15 deg from the path's single waypoint, its
    companion talking to the SITL (real time) only through the relay.
    Returns (positions (T, 4): t, north, east, down; sitl summary; companion
    summary; relay counters)."""
    scenario = write_scenario(
        tmp_path / "one.yaml",
        [{"sysid": 1, "north_m": -0.8, "east_m": 0.6, "down_m": -10.3, "yaw_deg": 15.0}],
        waypoints=(HOVER_NED,),
        duration=duration,
    )
    f = Flight(scenario, tmp_path, lockstep=False)
    try:
        with RelayProcess([("127.0.0.1", f.vehicle_base + 1)], imp, seed=2) as relay:
            f.start_sitl(state_log=tmp_path / "states.bin", duration=duration)
            # A second --vehicle overrides the Flight's direct one (argparse keeps the last).
            via = f"udpout:127.0.0.1:{relay.ports[0]}"
            f.start_companion(1, [1], "--role", "leader", "--vehicle", via, duration=duration)
            assert f.wait("sitl", timeout=120) == 0, f.log("sitl")
            assert f.wait("c1", timeout=30) == 0, f.log("companion1")
            counters = relay.stop()
    finally:
        f.close()
    _header, rec = read_state_log(tmp_path / "states.bin")
    sitl = json.loads((tmp_path / "sitl.json").read_text())
    comp = json.loads((tmp_path / "companion1.json").read_text())
    return rec[:, :4], sitl["vehicles"]["1"], comp, counters


def test_hover_through_a_lossy_vehicle_link(tmp_path):
    """Companion <-> vehicle through the relay both ways: 10 % loss, 10 ms +
    U(0, 5 ms) delay, 2 % duplicated, 2 % held back 10 ms (so reordered),
    real-time clock (in lockstep a lost state stalls the step until the
    simulator's timeout). Starting 1 m and 15 deg off the waypoint it
    settles as it does without the relay: over the last 5 s of 15, measured
    0.012-0.014 m from the waypoint with and without loss (the 1.2 cm is
    there without any relay: the hover trim's tilt), at 10 % and 30-40 ms
    per direction too; bound 0.05 m (settled by 6 s without load, so a
    companion that starts a few seconds late on a busy machine still is). (At 50-60 ms per direction it is lost: the
    controller does not compensate its loop's delay.) The vehicle's
    failsafe (its position hold after COM_OF_LOSS_T, 1 s, without a command) must not trip: that
    takes 100 commands lost in a row, probability 0.1^100 at 10 % loss."""
    imp = Impairment(drop=0.10, delay_s=0.010, jitter_s=0.005, duplicate=0.02, reorder=0.02, reorder_s=0.010)
    pos, vehicle, companion, relay = _hover_through_relay(tmp_path, imp)
    # The link was lossy both ways ...
    for way in ("forward", "reverse"):
        assert relay[f"{way}_dropped"] > 0 and relay[f"{way}_duplicated"] > 0 and relay[f"{way}_held_back"] > 0
    assert vehicle["actuator_commands"] < companion["counters"]["commands"]  # some never arrived
    # ... and nothing gave way.
    assert vehicle.get("failsafe_entries", 0) == 0
    for c in ("reinits", "holds", "vehicle_lost"):
        assert companion["counters"].get(c, 0) == 0, (c, companion["counters"])
    t, ned = pos[:, 0], pos[:, 1:4]
    err = np.linalg.norm(ned - np.array(HOVER_NED), axis=1)
    assert err[0] > 0.9  # it did start off the point
    assert err[t >= 10.0].max() < 0.05, err[t >= 10.0].max()


# ------------------------------------------------------------ the formation

INTER_HELI = Impairment(drop=0.10, delay_s=0.030, duplicate=0.02, reorder=0.02, reorder_s=0.020)


@pytest.mark.slow
def test_paper_formation_converges_over_lossy_links(tmp_path):
    """The paper's six (configs/paper_triangle6.yaml) for 40 s, the gust at
    20-30 s and the first half of the turn (32.5-48 s) included, every
    companion <-> companion link through the relay: 10 % loss and 30 ms
    delay (plus 2 % duplicated and 2 % held back 20 ms); the ground station
    talks to the companions directly.

    Real time, not lockstep: in lockstep each step waits for every leader's
    state of that step, so each hop's 30 ms adds up along the triangle's
    chain of leaders, and a lost state stalls the step until the simulator's
    0.5 s lockstep timeout (then flies it with a stale command). Measured:
    3 simulated seconds took 92 s of wall time with 282 lockstep misses, so
    40 s would take ~20 minutes; in real time it takes 52-56 s. Real time is
    also what a lossy radio link means: a follower flies with the latest
    state it has of each leader, forecast over its age.

    Bounds, against this flight without the relay (real time; lockstep gives
    the same errors within 0.01 m) and with it, measured on a 2-core machine
    shared with other jobs (load average 4-6):

    * converged before the gust, 15-20 s: every follower within 0.1 m (the
      bound of the loss-free test_groundstation.py flight); measured max
      0.03-0.05 m without loss, 0.03-0.06 m with;
    * through the gust (1 N, 7 % of the weight): max under 0.3 m (the
      loss-free 100 s test's bound); measured 0.08-0.11 m without, 0.09-0.14 m with;
    * after it, into the turn (a step of the path's yaw rate to 0.1 rad/s at
      32.5 s): max under 0.5 m; measured 0.13-0.30 m without, 0.13-0.34 m
      with (the leader data is 40 ms old instead of 10);
    * at the end, in the turn, within 0.2 m (measured 0.02-0.07 m without,
      0.02-0.11 m with);
    * no re-init anywhere (before the companion bounded its continuation
      step, a stalled process re-initialised 1-6 controllers per flight on
      this machine, relay or not), and no hold after the start: at 10 %
      loss the 0.5 s leader timeout means 50 lost states in a row
      (probability 1e-50). At the start a follower may hold for ~0.1 s: each companion's
      first controller update takes ~0.1 s (numba loading the cached
      kernels; ~0.4 s on a loaded machine), during which that companion
      publishes nothing, and 30 ms more of age can take its followers' data
      past the timeout (measured: 0-1 such hold per follower, all before 4 s);
    * never closer than the formation's minimum separation (2 m).
    """
    from companion.config.scenario import load_scenario
    from groundstation.analysis import read_tlog, status_series
    from groundstation.flight import fly
    from groundstation.formation import formation_of

    scenario = load_scenario(str(ROOT / "configs" / "paper_triangle6.yaml"))
    relays: list[RelayProcess] = []

    def through_relays(listen: dict[int, tuple[str, int]]) -> dict[int, tuple[str, int]]:
        ids = sorted(listen)
        relays.append(RelayProcess([listen[s] for s in ids], INTER_HELI, seed=1))
        return dict(zip(ids, relays[-1].addresses(), strict=True))

    out = tmp_path / "run"
    out.mkdir()
    started = time.monotonic()
    try:
        summary = fly(
            scenario,
            formation_of(scenario),
            out,
            realtime=True,
            duration=40.0,
            progress=False,
            peer_route=through_relays,
        )
    finally:
        counters = [r.stop() for r in relays]
    wall = time.monotonic() - started
    print(f"wall {wall:.1f} s; relay {counters}")
    assert len(counters) == 1
    relay = counters[0]
    assert summary["simulated_s"] == pytest.approx(40.0, abs=0.02)
    # The links were lossy: ~10 % of what the companions sent each other was lost.
    n = relay["forward_received"] + relay["reverse_received"]
    assert n > 20_000
    assert _within(relay["forward_dropped"] + relay.get("reverse_dropped", 0), n, INTER_HELI.drop)
    messages = read_tlog(out / "flight.tlog")
    ferr = status_series(messages, "ferr_m")
    age = status_series(messages, "age1_ms")
    followers = [s for s in scenario.sysids if s != scenario.group_leader]
    assert sorted(ferr) == sorted(scenario.sysids)
    for s in followers:
        t, e = ferr[s][:, 0], ferr[s][:, 1]
        # The leader data really crossed the relay: at least 30 ms old when used.
        flying = age[s][age[s][:, 0] >= 10.0, 1]
        assert np.median(flying) >= 30.0, (s, np.median(flying))
        assert np.nanmax(e[(t >= 15) & (t < 20)]) < 0.1, s
        h = summary["helicopters"][str(s)]
        fe = h["formation_error"]
        assert fe["during_gust"]["max_m"] < 0.3, (s, fe)
        assert fe["after_gust"]["max_m"] < 0.5, (s, fe)
        assert fe["last_m"] < 0.2, (s, fe)
    for s, h in summary["helicopters"].items():
        assert h["reinits"] == 0 and h["holds"] <= 1, (s, h)
    late = [(t, m.get_srcSystem(), m.text) for t, m in _texts(messages) if t >= 5.0 and "hold" in m.text]
    assert not late, late
    assert summary["min_distance"]["distance_m"] >= summary["min_separation_m"]


def _texts(messages) -> list[tuple[float, object]]:
    """(simulated time, STATUSTEXT) of a flight's companions: the time is
    the last vehicle time the ground station had seen (10 Hz telemetry)."""
    t, out = 0.0, []
    for _, m in messages:
        if m.get_type() == "LOCAL_POSITION_NED":
            t = max(t, m.time_boot_ms / 1000.0)
        elif m.get_type() == "STATUSTEXT" and m.get_srcComponent() == COMPANION_COMPID:
            out.append((t, m))
    return out
