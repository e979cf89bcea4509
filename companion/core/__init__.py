"""The numeric core: model, formation outputs and NMPC. No I/O of any kind.

Nothing in this package imports sockets, threads or pymavlink, or reads
configuration files; the simulator and the companion process both build on
it. (numba's machine-code cache is the one file it touches, in a per-user
cache folder: ``companion.core.jit.cache_dir``.)
"""
