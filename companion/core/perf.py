"""CPU time by phase of a process's loop.

A sampling profiler counts a process as busy whenever it is on a stack
outside a wait, also while it is runnable but preempted (on two cores, six
companions and a simulator preempt each other at every datagram that wakes
one), so its busy time is not the CPU a phase costs. This clock reads the
thread's own CPU time at every switch of phase and charges the difference
to the phase it leaves: what each phase of a step costs, however the
scheduler interleaved the processes. (PX4's perf counters time their
phases by the wall clock, which a preempted thread's phase also runs on.)

``HELIFORM_CPU_PHASES=1`` turns it on in the companion and the simulator
(their summaries then carry ``cpu_phases_s``); each switch costs one
``clock_gettime`` (about 1 µs), so it is off unless asked for, and a switch
is then one attribute test.
"""

from __future__ import annotations

import os
import time

ENV = "HELIFORM_CPU_PHASES"


class CpuPhases:
    """``switch(phase)`` charges the thread's CPU time since the last switch
    to the current phase and makes ``phase`` current; it returns the phase
    it left, so that a nested piece can hand back to its caller's.

    The clock is the calling thread's, so one thread switches: the loop's.
    ``begin`` starts the count in it (a simulator may be built in one thread
    and run in another)."""

    def __init__(self, enabled: bool | None = None) -> None:
        self.enabled = os.environ.get(ENV, "") == "1" if enabled is None else enabled
        self.cpu_s: dict[str, float] = {}
        self.phase = "other"
        self._t: float | None = None  # None: not counting yet (before ``begin``)

    def begin(self, phase: str) -> None:
        """Start counting now, in this thread, in ``phase``."""
        self.phase = phase
        self._t = time.thread_time() if self.enabled else None

    def switch(self, phase: str) -> str:
        left = self.phase
        if self._t is not None:
            t = time.thread_time()
            self.cpu_s[left] = self.cpu_s.get(left, 0.0) + (t - self._t)
            self._t = t
        self.phase = phase
        return left

    def totals(self) -> dict[str, float]:
        """CPU seconds by phase up to the last switch (any thread may ask:
        it reads no clock)."""
        return dict(sorted(self.cpu_s.items()))


__all__ = ["ENV", "CpuPhases"]
