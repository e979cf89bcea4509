"""Helpers for the tests that hold the codec's short ways to its general path."""

from __future__ import annotations

from pymavlink.dialects.v10 import common as mavlink1


def count_short_ways(obj, name: str) -> list:
    """Wrap ``obj.name`` (a short-way reader of the codec) so that every
    datagram it takes (a result that is not None) is kept in the list
    returned: the test then knows the object under test went that way."""
    taken: list = []
    method = getattr(obj, name)

    def counted(*args):
        result = method(*args)
        if result is not None:
            taken.append(result)
        return result

    setattr(obj, name, counted)
    return taken


def mavlink1_frames(sysid: int, compid: int, *msgs) -> bytes:
    """``msgs`` (MAVLink 2 dialect messages of ids below 256) packed as MAVLink 1 frames."""
    link = mavlink1.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    out = b""
    for m in msgs:
        cls = getattr(mavlink1, type(m).__name__)
        out += cls(*(getattr(m, f) for f in cls.fieldnames)).pack(link)
        link.seq = (link.seq + 1) % 256
    return out
