"""The group clock: one time base for every companion's shared states.

Autopilots stamp their telemetry with time since boot, and no two boards
booted together (nor does a reboot keep the count). A state shared with the
group is stamped on the group clock instead:

* **GPS time** (``GpsClock``): SYSTEM_TIME pairs the autopilot's Unix time,
  set from its GPS receiver, with its ``time_boot_ms``; their difference maps
  any stamp of that board to Unix time, and so to the group's time (seconds
  since the group epoch, the same for every companion). A board clock's
  drift (tens of ppm) moves the mapping by tens of µs per second: each
  SYSTEM_TIME renews it. A reboot (``time_boot_ms`` going back) drops it
  until the next SYSTEM_TIME.
* **TIMESYNC** (``TimeSync``): where a vehicle has no GPS time (its
  SYSTEM_TIME carries Unix time 0, or it sends none), its companion
  estimates the offset of its board's clock from GPS time with MAVLink's
  TIMESYNC exchange with the companions that have it: ``ts1`` our board's
  time when sent, ``tc1`` their GPS time when answered, our board's time
  ``t3`` when the answer came; offset ``tc1 - (ts1 + t3) / 2``, uncertain by
  half the round trip, so the samples of the shortest round trip in a
  window are kept (their median). A companion knows its board's time only
  from the stamps of its telemetry, so the offset is good to about one
  telemetry period (10 ms at 100 Hz), against about a millisecond from GPS
  time. Its clock is injectable (tests).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

REBOOT_BACK_MS = 1000  # a stamp this far behind the last one: the board rebooted


class GpsClock:
    """Board time since boot -> group time, from SYSTEM_TIME."""

    def __init__(self, epoch_us: int) -> None:
        self.epoch_us = int(epoch_us)
        self.offset_us: int | None = None  # Unix µs minus board µs, from SYSTEM_TIME
        self.sync_offset_us: int | None = None  # the same from TIMESYNC, where SYSTEM_TIME has no Unix time
        self.last_boot_ms = -1
        self.updates = 0
        self.no_gps_time = False  # a SYSTEM_TIME came without Unix time

    def system_time(self, unix_us: int, boot_ms: int) -> bool:
        """One SYSTEM_TIME; True if it shows a reboot (the board clock went back)."""
        rebooted = self.last_boot_ms >= 0 and boot_ms + REBOOT_BACK_MS < self.last_boot_ms
        self.last_boot_ms = boot_ms
        if unix_us <= 0:  # no GPS time (yet): no mapping from SYSTEM_TIME
            self.offset_us = None
            self.no_gps_time = True
            return rebooted
        self.no_gps_time = False
        self.offset_us = int(unix_us) - int(boot_ms) * 1000
        self.updates += 1
        return rebooted

    def rebooted(self) -> None:
        """The board clock restarted: the mapping is void until the next SYSTEM_TIME."""
        self.offset_us = None
        self.sync_offset_us = None
        self.last_boot_ms = -1

    @property
    def offset(self) -> int | None:
        """Unix µs minus board µs as used: SYSTEM_TIME's, else TIMESYNC's."""
        return self.offset_us if self.offset_us is not None else self.sync_offset_us

    @property
    def source(self) -> str | None:
        """Where the mapping comes from: ``gps``, ``timesync`` or None (no mapping yet)."""
        if self.offset_us is not None:
            return "gps"
        return "timesync" if self.sync_offset_us is not None else None

    def group_us(self, boot_us: int) -> int | None:
        """A board stamp [µs] on the group clock [µs since the epoch], or None
        before SYSTEM_TIME (or, without GPS time, before TIMESYNC)."""
        offset = self.offset
        if offset is None:
            return None
        return int(boot_us) + offset - self.epoch_us


class TimeSync:
    """The offset of a peer's clock from ours, by TIMESYNC (nanoseconds).

    ``now_ns`` is our clock (injectable). ``request`` gives the ``ts1`` to
    send; ``answer`` the reply to a peer's request; ``reply`` takes the
    peer's answer. ``offset_ns`` (peer minus ours) is that of the shortest
    round trip among the last ``window`` samples; ``rtt_ns`` that round trip.
    """

    def __init__(self, now_ns: Callable[[], int], window: int = 16) -> None:
        self.now_ns = now_ns
        self.samples: deque[tuple[int, int]] = deque(maxlen=window)  # (rtt, offset)
        self.pending: set[int] = set()

    def request(self) -> int:
        ts1 = self.now_ns()
        self.pending.add(ts1)
        if len(self.pending) > 64:
            self.pending = set(sorted(self.pending)[-32:])
        return ts1

    def answer(self, ts1: int) -> tuple[int, int]:
        """(tc1, ts1) for a peer's request ``ts1``: our clock now."""
        return self.now_ns(), ts1

    def reply(self, tc1: int, ts1: int) -> bool:
        """A peer's answer to our ``ts1``; False if it answers nothing we asked."""
        if ts1 not in self.pending:
            return False
        self.pending.discard(ts1)
        t3 = self.now_ns()
        rtt = t3 - ts1
        if rtt < 0:
            return False
        self.samples.append((rtt, tc1 - (ts1 + t3) // 2))
        return True

    def clear(self) -> None:
        """Forget every sample (our clock restarted)."""
        self.samples.clear()
        self.pending.clear()

    @property
    def offset_ns(self) -> int | None:
        """The median offset of the samples with the shortest round trip
        (where the round trip is counted in whole telemetry periods, several
        samples share the shortest; one of them may have met a peer a period
        behind)."""
        if not self.samples:
            return None
        rtt = min(self.samples)[0]
        best = sorted(o for r, o in self.samples if r == rtt)
        return best[len(best) // 2]

    @property
    def rtt_ns(self) -> float:
        return min(self.samples)[0] if self.samples else math.inf


__all__ = ["REBOOT_BACK_MS", "GpsClock", "TimeSync"]
