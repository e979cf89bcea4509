"""numba when it is there, plain Python when it is not.

Every kernel of the numeric core is written in a scalar style that numba
compiles to machine code and that CPython can still run unchanged, only
slower. ``HELIFORM_NO_NUMBA=1`` forces the fallback (the tests use it to
prove the fallback works on a board without numba).
"""

from __future__ import annotations

import hashlib
import os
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


def njit_inline(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``njit`` for the small per-node kernels of the residual: inlined into
    their callers at numba's IR level, so the hot loop pays no call overhead
    for passing a dozen array arguments per node."""
    if not HAVE_NUMBA:
        return fn
    return numba.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")(fn)


def njit_exact(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``njit`` without reassociation, for arithmetic whose order is the
    algorithm (the argument reduction of ``dynamics.sincos``). LLVM keeps the
    flags per instruction when it inlines the call."""
    if not HAVE_NUMBA:
        return fn
    return numba.njit(cache=True, error_model="numpy", fastmath={"contract"})(fn)


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Compile ``fn`` with numba (cached on disk) or return it unchanged.

    ``cache=True`` writes the machine code next to the module (or into
    ``NUMBA_CACHE_DIR``), so only the first run on a machine compiles.
    ``error_model='numpy'`` makes a division by zero give inf/nan instead of
    raising, exactly like the numpy fallback; the callers test finiteness.
    """
    if not HAVE_NUMBA:
        return fn
    return numba.njit(cache=True, error_model="numpy", fastmath=FASTMATH)(fn)


def invalidate_stale_cache(*package_dirs: Path) -> None:
    """Drop numba's cached machine code when the core's source changed.

    numba keys a cached kernel on its own file only; a kernel that inlines a
    function from another module of the core would otherwise keep running the
    old code after that module changed. A hash of every source file of the
    core, kept beside the cache, catches that.
    """
    if not HAVE_NUMBA:
        return
    core = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for src in sorted(core.glob("*.py")):
        digest.update(src.name.encode())
        digest.update(src.read_bytes())
    stamp = digest.hexdigest()
    for d in (core, *package_dirs):
        cache = Path(d) / "__pycache__"
        mark = cache / "heliform-core.sha256"
        try:
            if mark.read_text() == stamp:
                continue
        except OSError:
            pass
        try:
            cache.mkdir(exist_ok=True)
            for f in list(cache.glob("*.nbi")) + list(cache.glob("*.nbc")):
                f.unlink(missing_ok=True)
            mark.write_text(stamp)
        except OSError:  # a read-only install: numba then caches elsewhere or not at all
            pass


def backend() -> str:
    """``"numba <version>"`` or ``"python"``: printed by the benchmark."""
    return f"numba {numba.__version__}" if HAVE_NUMBA else "python"
