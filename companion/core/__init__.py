"""The numeric core: model, formation outputs and NMPC. No I/O of any kind.

Nothing in this package imports sockets, threads, pymavlink or reads files;
the simulator and the companion process both build on it.
"""

from companion.core.jit import invalidate_stale_cache

invalidate_stale_cache()
