"""``heliform-gcs``: the ground station's command line."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("heliform-gcs: the ground station is not built yet (issue 5)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
