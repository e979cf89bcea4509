"""numba when it is there, plain Python when it is not.

Every kernel of the numeric core is written in a scalar style that numba
compiles to machine code and that CPython can still run unchanged, only
slower. ``HELIFORM_NO_NUMBA=1`` forces the fallback (the tests use it to
prove the fallback works on a board without numba).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

HAVE_NUMBA = False
if os.environ.get("HELIFORM_NO_NUMBA", "") not in ("1", "true", "yes"):
    try:
        import numba

        HAVE_NUMBA = True
    except ImportError:  # pragma: no cover - exercised on boards without numba
        HAVE_NUMBA = False


FASTMATH = {"contract", "arcp", "reassoc", "nsz", "afn"}


def _compile(fn: Callable[..., Any], **options: Any) -> Callable[..., Any]:
    """``fn`` compiled with numba (cached on disk, ``error_model='numpy'``)
    and ``options``, or ``fn`` itself without numba."""
    if not HAVE_NUMBA:
        return fn
    cache_dir()
    return numba.njit(cache=True, error_model="numpy", **options)(fn)


def njit_inline(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``njit`` for the small per-node kernels of the residual: inlined into
    their callers at numba's IR level, so the hot loop pays no call overhead
    for passing a dozen array arguments per node."""
    return _compile(fn, fastmath=FASTMATH, inline="always")


def njit_exact(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``njit`` without reassociation, for arithmetic whose order is the
    algorithm (the argument reduction of ``dynamics.sincos``). LLVM keeps the
    flags per instruction when it inlines the call."""
    return _compile(fn, fastmath={"contract"})


def njit_ieee(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``njit`` with IEEE arithmetic as written (no fused multiply-adds, no
    reassociation): for a kernel that stands in for numpy code and must give
    its results to the bit (the virtual leader's forecast)."""
    return _compile(fn)


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Compile ``fn`` with numba (cached on disk) or return it unchanged.

    ``cache=True`` writes the machine code into :func:`cache_dir`, so only
    the first run on a machine compiles.
    ``error_model='numpy'`` makes a division by zero give inf/nan instead of
    raising, exactly like the numpy fallback; the callers test finiteness.
    """
    return _compile(fn, fastmath=FASTMATH)


def _writable(path: Path) -> bool:
    """Whether ``path`` is (or can be made) a folder we can write in: tried,
    not inferred from permission bits, which do not tell for root, for a
    read-only mount or for /proc."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError:
        return False
    return True


def default_cache_root() -> Path:
    """Where numba's cache goes unless ``NUMBA_CACHE_DIR`` says otherwise:
    the per-user cache directory (``$XDG_CACHE_HOME/heliform`` or
    ``~/.cache/heliform``), or, for a service user whose home is not
    writable, a per-user folder in the temporary directory. Never beside
    the sources: an installed package is often read-only, and numba then
    refuses to compile at all ("no locator available")."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    home = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    candidate = home / "heliform"
    if _writable(candidate):
        return candidate
    uid = os.getuid() if hasattr(os, "getuid") else os.getpid()
    return Path(tempfile.gettempdir()) / f"heliform-{uid}"


def sources_digest() -> str:
    """A hash of every source file of the core. numba keys a cached kernel
    on its own file only; a kernel that inlines a function from another
    module would otherwise keep running the old code after that module
    changed. The cache lives in a folder named by this hash, so a changed
    core never meets an old cache and nothing has to be deleted."""
    digest = hashlib.sha256()
    core = Path(__file__).resolve().parent
    for src in sorted(core.rglob("*.py")):
        digest.update(src.relative_to(core).as_posix().encode())
        digest.update(src.read_bytes())
    return digest.hexdigest()[:16]


_CACHE_DIR: Path | None = None


def cache_dir() -> Path:
    """The folder the kernels are cached in (created lazily by numba):
    ``NUMBA_CACHE_DIR`` or :func:`default_cache_root`, then a folder per
    version of the core's sources. Set on numba's configuration the first
    time a kernel is declared, so every program (command-line entry points,
    tests, a user's script) caches in the same writable place."""
    global _CACHE_DIR
    if _CACHE_DIR is None:
        env = os.environ.get("NUMBA_CACHE_DIR", "")
        root = Path(env) if env else default_cache_root()
        _CACHE_DIR = root / f"heliform-{sources_digest()}"
        if HAVE_NUMBA:
            numba.config.CACHE_DIR = str(_CACHE_DIR)
    return _CACHE_DIR


def cache_is_warm() -> bool:
    """Whether this version of the kernels has been compiled and cached
    (its folder holds numba index files): a cold cache means a compile of
    about a minute before the first update."""
    if not HAVE_NUMBA:
        return True
    d = cache_dir()
    return d.is_dir() and any(d.rglob("*.nbi"))


class _Compiles:
    """What numba's ``numba:compile`` events told: one per signature
    compiled (a load from the disk cache is none), nested ones (a callee
    typed inside its caller's compile) included."""

    def __init__(self) -> None:
        self.count = 0
        self.names: list[str] = []

    def started(self, data: dict | None) -> None:
        self.count += 1
        data = data or {}
        name = getattr(getattr(data.get("dispatcher"), "py_func", None), "__qualname__", "?")
        self.names.append(f"{name}({', '.join(str(a) for a in data.get('args', ()))})")


def _listen() -> _Compiles:
    from numba.core import event

    compiles = _Compiles()

    class Listener(event.Listener):
        def on_start(self, ev) -> None:
            compiles.started(ev.data)

        def on_end(self, ev) -> None:
            pass

    event.register("numba:compile", Listener())
    return compiles


_LISTENER: _Compiles | None = None


class CompileWatch:
    """The numba compilations of this process: in its warm-up (from the
    watch's creation to ``mark``) and after it.

    A process flies on kernels its warm-up loaded: one that compiles later
    spends a second or more of its flight in the compiler (in a lockstep
    flight whoever waits for it waits), and one that compiled its kernels
    itself flies freshly compiled code, not the cache's (``warm_up_apart``).
    ``mark()`` after the warm-up, ``summary()`` in the process's summary.
    numba's event API counts each compile as it starts; a load from the
    cache is not one. The listener is process-wide and installed once (a
    forked child inherits it with its count: the counts are per watch)."""

    def __init__(self) -> None:
        global _LISTENER
        if HAVE_NUMBA and _LISTENER is None:
            _LISTENER = _listen()
        self._start = self._mark = self._now()

    @staticmethod
    def _now() -> int:
        return _LISTENER.count if _LISTENER is not None else 0

    def mark(self) -> None:
        """From now on: the end of the warm-up."""
        self._mark = self._now()

    @property
    def compiles(self) -> int:
        """Compilations since the mark."""
        return self._now() - self._mark

    def summary(self) -> dict:
        """``compiles_in_warmup``, ``compiles_after_warmup`` and the first
        kernels compiled after it (name and argument types)."""
        names = _LISTENER.names[self._mark : self._mark + 10] if _LISTENER is not None else []
        return {
            "backend": backend(),
            "compiles_in_warmup": self._mark - self._start,
            "compiles_after_warmup": self.compiles,
            "compiled": names,
        }


def warm_up_apart(warm: Callable[[], object]) -> bool:
    """``warm()`` (a program's warm-up: every kernel it calls, once) in a
    forked child first, then here; True if the child ran it.

    Machine code that numba has just compiled in a process and the same
    kernels loaded from the cache give results that differ in the last bits
    (measured: one controller update in three schemes, and a flight's
    states from its twentieth step). A process that compiled its kernels
    would fly a flight of its own; a process that loads them, the flight of
    every other run. So the compile goes to a child that fills the cache
    and exits, and this process loads what it wrote: on a cold cache and a
    warm one alike it runs the cache's code. Where a kernel is still
    compiled here (no ``fork``; a child that failed), a ``CompileWatch``
    counts it in the warm-up. A warm cache costs the child's load of the
    kernels (a second or two of CPU, nothing where this process has them
    already)."""
    if not HAVE_NUMBA or not hasattr(os, "fork"):
        warm()
        return False
    cache_dir()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: the warm-up, and out, never back into the caller's code
        code = 1
        try:
            warm()
            code = 0
        finally:
            os._exit(code)
    try:
        _, status = os.waitpid(pid, 0)
    except BaseException:  # interrupted (a signal's handler raised): no orphan compiling on
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        raise
    warm()
    return os.waitstatus_to_exitcode(status) == 0


def backend() -> str:
    """``"numba <version>"`` or ``"python"``: printed by the benchmark."""
    return f"numba {numba.__version__}" if HAVE_NUMBA else "python"
