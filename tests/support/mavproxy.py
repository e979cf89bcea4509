"""MAVProxy as a user starts it beside a flight: a daemon on a UDP port,
its state and log in a folder of the test's, its HOME there too (it
writes its settings under HOME)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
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


class MavProxyConsole:
    """``mavproxy.py --master=udpin:127.0.0.1:PORT`` as a user types to it:
    commands on its standard input, its console lines collected."""

    def __init__(self, port: int, folder: Path, log: Path | None = None) -> None:
        self.proc = subprocess.Popen(
            [
                MAVPROXY,
                f"--master=udpin:127.0.0.1:{port}",
                f"--state-basedir={folder}",
                f"--logfile={log if log is not None else folder / 'mav.tlog'}",
            ],
            cwd=folder,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={**os.environ, "HOME": str(folder)},
        )
        os.set_blocking(self.proc.stdout.fileno(), False)
        self.text = ""

    def type(self, line: str) -> None:
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def wait_for(self, done, what: str, timeout: float = 300.0) -> None:
        """Until ``done(console text)``; a generous bound, never a window:
        AssertionError with the console if it never comes."""
        end = time.monotonic() + timeout
        while not done(self.text):
            if time.monotonic() > end or self.proc.poll() is not None:
                raise AssertionError(f"MAVProxy: never {what}:\n{self.text}")
            try:
                chunk = os.read(self.proc.stdout.fileno(), 65536)
            except BlockingIOError:
                chunk = b""
            if chunk:
                self.text += chunk.decode(errors="replace")
            else:
                time.sleep(0.05)

    def close(self) -> str:
        """Stop it; all it printed."""
        self.proc.terminate()
        os.set_blocking(self.proc.stdout.fileno(), True)
        try:
            out, _ = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate(timeout=10)
        self.text += (out or b"").decode(errors="replace")
        return self.text
