"""Starting a flight's programs: the simulator and one companion per helicopter.

Each is its own process, as on the helicopters, talking MAVLink over UDP.
They are started from this process with ``fork`` when they can be, after it
has imported the programs and loaded their kernels (``preload``): a child
then begins with its libraries and its machine code in place instead of
importing numpy, numba and pymavlink and loading some twenty kernels anew,
about 1.5 s of CPU each on a 2-core x86 machine (a mesh of 48 helicopters
spent some 70 CPU-s on it, most of a minute of wall time). What a child
does from there is what ``python -m companion.cli ...`` does: the same
``main`` with the same arguments, its output in its log, its own session
(a process group the flight stops as one), its exit code or signal as
``Popen`` reports it.

Without ``fork`` (not Linux), or with threads running here (a child of a
threaded process may inherit a lock some other thread held), or for a
program not named below, the child is started with ``subprocess.Popen``,
as before.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from typing import IO

# The programs a flight starts: their ``python -m`` module and its ``main``.
PROGRAMS = ("companion.cli", "sim_backend.cli")
# What their mains import lazily, imported here once before the first fork.
PRELOAD = ("companion.node.process", "companion.node.control_step", "sim_backend.simulator")


class ForkedChild:
    """A forked child as the flight handles a ``Popen``: ``pid``, ``poll``,
    ``wait``, ``terminate``, ``kill`` and ``returncode`` (negative: the
    signal that ended it)."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: its code is lost
                self.returncode = 1
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        delay = 0.001
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(delay)
            delay = min(delay * 2, 0.05)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):  # it ended since
                os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _name_process(name: str) -> None:
    """The kernel's name of this process (15 bytes), where Linux has it."""
    with contextlib.suppress(ImportError, OSError, AttributeError):  # no libc prctl: the name stays
        import ctypes

        ctypes.CDLL(None).prctl(15, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)  # PR_SET_NAME


def can_fork() -> bool:
    """Whether children can be forked from here now."""
    return hasattr(os, "fork") and sys.platform.startswith("linux") and threading.active_count() == 1


def preload() -> None:
    """Import the programs and what their mains import, once, here."""
    for name in (*PROGRAMS, *PRELOAD):
        importlib.import_module(name)


def start(name: str, args: list[str], log: IO, env: dict[str, str]) -> subprocess.Popen | ForkedChild:
    """Start ``args`` (``[python, "-m", program, ...]``) with its output in
    ``log``, in its own session and environment: forked when it can be.
    A forked child's command line in ``ps`` is this process's; its name
    (``ps -o comm``, ``top``, ``pgrep NAME``) is ``name``."""
    program = args[2] if len(args) > 2 and args[1] == "-m" else None
    if program not in PROGRAMS or not can_fork():
        return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    main = importlib.import_module(program).main
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid:
        return ForkedChild(pid, args)
    code = 1
    try:
        os.setsid()
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        # Nothing of this process's but its output: not the ground
        # station's socket, its tlog, the other children's logs.
        os.closerange(3, os.sysconf("SC_OPEN_MAX"))
        _name_process(name)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        # This process's own streams on them (a caller's sys.stdout may be
        # anything: a terminal's, a test's capture).
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        os.environ.clear()
        os.environ.update(env)
        sys.argv = [program, *args[3:]]
        code = main(args[3:])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
    except BaseException:
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            # Never back into the ground station's code, its atexit hooks or
            # its objects' finalizers: this process is the program only.
            os._exit(code if isinstance(code, int) else 1)


__all__ = ["PROGRAMS", "ForkedChild", "can_fork", "preload", "start"]
