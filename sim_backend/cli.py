"""``heliform-sitl``: the simulator's command line."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("heliform-sitl: the MAVLink SITL is not built yet (issue 3)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
