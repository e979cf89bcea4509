"""Shared fixtures. Tests mirror the modules they test."""

from __future__ import annotations

import os
import signal

# A suite started in the background (``nohup python -m pytest &``) inherits
# SIGINT ignored, and so would every process it starts: the tests that stop
# a flight with Ctrl-C need it delivered as in a terminal. A handler (not an
# ignore) is reset to the default in the children.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# OpenBLAS busy-waits on its own threads after every call; on a 2-core
# machine that steals the core the tests run on.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest

from companion.config.loader import load_heli_params
from companion.core.params import HeliParams


def pytest_collection_modifyitems(config, items):
    """The board tests (an emulated aarch64 board: a ~450 MB download and
    minutes of compiling) run only when asked for by name (``-m board``).
    Not by ``addopts``' ``-m 'not board'``: a ``-m`` on the command line
    (``-m "not slow"``) replaces that one, and would bring them in."""
    if "board" in (config.getoption("markexpr") or ""):
        return
    board = [item for item in items if item.get_closest_marker("board") is not None]
    if board:
        config.hook.pytest_deselected(items=board)
        items[:] = [item for item in items if item.get_closest_marker("board") is None]


@pytest.fixture(scope="session")
def params() -> HeliParams:
    """The shipped Ikarus ECO parameters."""
    return load_heli_params()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


@pytest.fixture(scope="session", autouse=True)
def numba_cache():
    """Compile (cold cache) or load the controller's kernels once, in this
    process, before any test starts companions: on a fresh clone several
    companion processes would otherwise compile the same kernels at once on
    two cores, for minutes, and flight tests would time out. Compiled in a
    child and loaded here (``jit.warm_up_apart``): the tests' own updates
    run the cache's code, as every flight's processes do."""
    from companion.config.scenario import load_scenario
    from companion.core.jit import warm_up_apart
    from companion.core.warmup import warm_up

    sc = load_scenario()
    warm_up_apart(lambda: warm_up(sc.params, sc.controller, 1.0 / sc.control_rate_hz))
