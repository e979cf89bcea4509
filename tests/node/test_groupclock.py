"""The group clock: GPS time from SYSTEM_TIME, TIMESYNC between companions, the state filter."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from companion.mav.codec import Codec, mav
from companion.node.estimator import StateFilter
from companion.node.groupclock import GpsClock, TimeSync

EPOCH_US = 1_781_006_400_000_000


def test_gps_clock_maps_boards_minutes_apart_to_one_time():
    """Two boards booted 7 minutes apart, one drifting +30 ppm: a stamp
    taken at the same true instant maps to the same group time, within the
    drift since the last SYSTEM_TIME (30 µs per second) and the whole
    millisecond of time_boot_ms."""
    true_s = 12.345
    boards = []
    for boot_age_s, ppm in ((40.0, 0.0), (460.0, 30.0)):
        rate = 1 + ppm * 1e-6
        boot_ms = int((true_s - 1.0 + boot_age_s) * rate * 1e3)  # SYSTEM_TIME a second earlier
        unix_us = EPOCH_US + round((boot_ms * 1e-3 / rate - boot_age_s) * 1e6)
        clock = GpsClock(EPOCH_US)
        assert not clock.system_time(unix_us, boot_ms)
        boards.append(clock.group_us(round((true_s + boot_age_s) * rate * 1e6)))
    for g in boards:
        assert g * 1e-6 == pytest.approx(true_s, abs=30e-6 + 1e-3)
    assert abs(boards[0] - boards[1]) < 1100  # µs: not the 420 s of their boot clocks


def test_gps_clock_sees_a_reboot_and_waits_for_the_next_system_time():
    clock = GpsClock(EPOCH_US)
    clock.system_time(EPOCH_US + 500_000_000, 300_000)
    assert clock.group_us(300_000_000) == 500_000_000
    assert clock.system_time(EPOCH_US + 503_000_000, 500)  # time_boot_ms went back: a reboot
    clock.rebooted()
    assert clock.group_us(500_000) is None
    clock.system_time(EPOCH_US + 503_000_000, 500)
    assert clock.group_us(600_000) == 503_100_000


def test_timesync_between_two_companions_over_udp():
    """Two companions whose clocks differ by 7 min 13.4 s (boot) and whose
    wall clocks disagree by 350 ms exchange TIMESYNC over real sockets; the
    estimated offset is the true one within half the measured round trip.
    The clocks are injected: each is the same monotonic clock plus its offset."""
    import time

    offset_ns = (7 * 60 + 13) * 10**9 + 400_000_000 + 350_000_000
    a_clock = lambda: time.monotonic_ns()  # noqa: E731
    b_clock = lambda: time.monotonic_ns() + offset_ns  # noqa: E731
    a, b = TimeSync(a_clock), TimeSync(b_clock)
    sa, sb = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sa.bind(("127.0.0.1", 0))
    sb.bind(("127.0.0.1", 0))
    sa.settimeout(2.0)
    ca, cb = Codec(1, 191), Codec(2, 191)
    stop = threading.Event()

    def responder():
        sb.settimeout(0.1)
        while not stop.is_set():
            try:
                data, addr = sb.recvfrom(65535)
            except TimeoutError:
                continue
            for m in cb.decode(data):
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    tc1, ts1 = b.answer(m.ts1)
                    sb.sendto(cb.encode(mav.MAVLink_timesync_message(tc1, ts1)), addr)

    th = threading.Thread(target=responder, daemon=True)
    th.start()
    try:
        for _ in range(10):
            sa.sendto(ca.encode(mav.MAVLink_timesync_message(0, a.request())), sb.getsockname())
            data, _ = sa.recvfrom(65535)
            for m in ca.decode(data):
                assert a.reply(m.tc1, m.ts1)
    finally:
        stop.set()
        th.join(timeout=2)
        sa.close()
        sb.close()
    assert a.offset_ns is not None
    assert abs(a.offset_ns - offset_ns) <= a.rtt_ns / 2 + 1
    assert not a.reply(123, 456)  # an answer to nothing we asked


def test_state_filter_noise_and_no_lag_in_cruise():
    """White position noise comes out reduced by sqrt(g / (2 - g)) plus the
    integrated velocity noise (tolerance 15 %, 20,000 samples); a constant
    velocity is followed without lag (the prediction uses the velocity)."""
    rng = np.random.default_rng(1)
    f = StateFilter(0.2, 0.3)
    dt, sp, sv = 0.01, 0.01, 0.03
    out = []
    for k in range(20000):
        z = np.zeros(12)
        z[0] = 1.5 * k * dt + sp * rng.standard_normal()
        z[3] = 1.5 + sv * rng.standard_normal()
        x = f.update(k * dt, z)
        out.append((x[0] - 1.5 * k * dt, x[3] - 1.5))
    e = np.array(out[100:])
    g = 0.2
    # Position: the position noise filtered, and the velocity noise integrated over (1 - g) / g steps.
    expected = np.hypot(sp * StateFilter.noise_factor(g), sv * dt * np.sqrt((1 - g) / (g * (2 - g))))
    assert np.std(e[:, 0]) == pytest.approx(expected, rel=0.15)
    assert abs(np.mean(e[:, 0])) < 3 * expected / np.sqrt(len(e) / 10)
    assert np.std(e[:, 1]) == pytest.approx(sv * StateFilter.noise_factor(0.3), rel=0.05)


def test_state_filter_gates_a_jump_then_accepts_it():
    f = StateFilter(0.2, 0.3, gate_m=3.0, gate_s=0.5)
    z = np.zeros(12)
    for k in range(10):
        f.update(k * 0.01, z)
    z[0] = 10.0  # a jump of 10 m
    held = f.update(0.10, z)
    assert held[0] == pytest.approx(0.0) and f.gated == 1
    for k in range(11, 70):
        x = f.update(k * 0.01, z)
    assert x[0] == pytest.approx(10.0)  # persisted past 0.5 s: taken


def test_gps_clock_falls_back_to_timesync_without_gps_time():
    """SYSTEM_TIME with Unix time 0 (MAVLink's "unknown") gives no mapping;
    a TIMESYNC offset does, until SYSTEM_TIME brings GPS time, which wins."""
    clock = GpsClock(EPOCH_US)
    clock.system_time(0, 300_000)
    assert clock.no_gps_time and clock.group_us(300_000_000) is None and clock.source is None
    clock.sync_offset_us = EPOCH_US - 290_000_000  # board 290 s ahead of the group's time
    assert clock.group_us(300_000_000) == 10_000_000 and clock.source == "timesync"
    clock.system_time(EPOCH_US + 10_500_000, 300_000)  # GPS time now: 0.5 s from the TIMESYNC estimate
    assert clock.group_us(300_000_000) == 10_500_000 and clock.source == "gps" and not clock.no_gps_time
    clock.rebooted()
    assert clock.group_us(1_000) is None and clock.sync_offset_us is None


def test_timesync_keeps_the_median_of_the_shortest_round_trips():
    """Round trips counted in whole telemetry periods: several samples share
    the shortest, one of which met a peer a period behind (10 ms low); the
    median of those is the offset, not their minimum. Reference: the
    offsets given."""
    now = [0]
    sync = TimeSync(lambda: now[0])
    for offset_ns, rtt_ns in ((5_000_000, 0), (-5_000_000, 0), (5_000_000, 0), (9_000_000, 10_000_000)):
        ts1 = sync.request()
        now[0] += rtt_ns
        assert sync.reply(ts1 + rtt_ns // 2 + offset_ns, ts1)
        now[0] += 1_000_000_000
    assert sync.offset_ns == 5_000_000 and sync.rtt_ns == 0
    assert not sync.reply(123, 456)  # an answer to nothing asked
    sync.clear()
    assert sync.offset_ns is None
