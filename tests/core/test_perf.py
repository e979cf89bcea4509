"""CPU time by phase (``companion.core.perf``): every CPU second between the
first and the last switch is charged to exactly one phase."""

from __future__ import annotations

import time

import pytest

from companion.core.perf import ENV, CpuPhases


def _burn(n: int) -> float:
    acc = 0.0
    for i in range(n):
        acc += i * 0.5
    return acc


def test_the_phases_add_up_to_the_thread_time_between_the_first_and_last_switch():
    perf = CpuPhases(enabled=True)
    t0 = time.thread_time()
    perf.begin("a")
    t1 = time.thread_time()
    _burn(20_000)
    assert perf.switch("b") == "a"
    _burn(5_000)
    left = perf.switch("c")  # a nested piece hands back to its caller's phase
    _burn(1_000)
    assert perf.switch(left) == "c"
    _burn(1_000)
    tm = time.thread_time()
    perf.switch("end")
    t2 = time.thread_time()
    totals = perf.totals()
    assert set(totals) == {"a", "b", "c"}
    assert all(v >= 0.0 for v in totals.values())
    # The switches telescope: their sum is the clock's advance from begin (read
    # between t0 and t1) to the last switch (read between tm and t2).
    assert tm - t1 - 1e-9 <= sum(totals.values()) <= t2 - t0 + 1e-9


def test_nothing_is_counted_before_begin_nor_when_off(monkeypatch):
    perf = CpuPhases(enabled=True)
    assert perf.switch("x") == "other"  # before begin: a phase is kept, no time charged
    assert perf.totals() == {}
    off = CpuPhases(enabled=False)
    off.begin("loop")
    assert off.switch("wait") == "loop"
    assert off.totals() == {}
    monkeypatch.setenv(ENV, "1")
    assert CpuPhases().enabled
    monkeypatch.setenv(ENV, "0")
    assert not CpuPhases().enabled


@pytest.mark.parametrize("value", ["", "yes", "true"])
def test_only_1_turns_it_on(monkeypatch, value):
    monkeypatch.setenv(ENV, value)
    assert not CpuPhases().enabled
