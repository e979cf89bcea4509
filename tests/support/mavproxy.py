"""MAVProxy as a user starts it beside a flight: a daemon on a UDP port,
its state and log in a folder of the test's, its HOME there too (it
writes its settings under HOME)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

# The one in this venv first (the test extra installs it), else any on PATH.
MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")


def start_mavproxy(port: int, folder: Path, log: Path | None = None) -> subprocess.Popen:
    """``mavproxy.py --master=udpin:127.0.0.1:PORT --daemon`` with its
    output (stdout and stderr) on a text pipe."""
    return subprocess.Popen(
        [
            MAVPROXY,
            f"--master=udpin:127.0.0.1:{port}",
            "--daemon",
            "--non-interactive",
            f"--state-basedir={folder}",
            f"--logfile={log if log is not None else folder / 'mav.tlog'}",
        ],
        cwd=folder,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "HOME": str(folder)},
    )
