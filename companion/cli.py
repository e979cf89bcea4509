"""``heliform-companion``: the process that flies one helicopter.

``heliform-companion bench`` measures the controller (see companion.bench).
"""

from __future__ import annotations

import os
import sys

# Before numpy loads: OpenBLAS's worker threads busy-wait after each call and
# steal the core a 100 Hz loop runs on (the core uses no BLAS on that path).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        from companion.bench import main as bench_main

        return bench_main(argv[1:])
    print(
        "heliform-companion: the MAVLink companion process is not built yet (issue 4); "
        "'heliform-companion bench' measures the controller",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())
