"""A folder made truly read-only for one command.

The tests run as root here, and root writes through any file mode, so a
``chmod`` proves nothing. A read-only bind mount in a mount namespace of
the command's own does: every write under the folder fails with EROFS, for
root too, and nothing outside the command sees the mount.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

_SCRIPT = 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" "$0" && exec "$@"'


def read_only(folder: Path, command: list[str]) -> list[str]:
    """``command`` run with ``folder`` mounted read-only; skips the test
    where mount namespaces are not to be had."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1): a read-only mount needs a mount namespace")
    probe = subprocess.run(["unshare", "-m", "sh", "-c", _SCRIPT, str(folder), "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"no read-only bind mount here: {probe.stderr.decode(errors='replace').strip()}")
    return ["unshare", "-m", "sh", "-c", _SCRIPT, str(Path(folder)), *command]
