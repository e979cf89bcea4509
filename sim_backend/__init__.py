"""The SITL: truth plant, MAVLink vehicle emulation and clocks."""

from pathlib import Path

from companion.core.jit import invalidate_stale_cache

invalidate_stale_cache(Path(__file__).resolve().parent)
