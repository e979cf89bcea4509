"""A forked child started through ``groundstation.launch`` in a fresh
interpreter, as ``heliform-gcs fly`` starts one: the test suite's own
process may hold threads (a dask cluster's, a relay's), and then the
launcher rightly falls back to Popen. Prints what it saw as JSON.

    python tests/support/launch_child.py exit|signal FOLDER
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from groundstation import launch

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "configs" / "two_helicopters.yaml")


def start(folder: Path, name: str, args: list[str]):
    with (folder / f"{name}.log").open("w") as log:  # the child has its own copy
        return launch.start(name, [sys.executable, "-m", *args], log, dict(os.environ))


def exit_case(folder: Path) -> dict:
    child = start(folder, "forked", ["companion.cli", "--sysid", "0"])
    return {"forked": isinstance(child, launch.ForkedChild), "code": child.wait(timeout=60)}


def signal_case(folder: Path) -> dict:
    # A socket of the parent's: a child that kept it would keep its port bound.
    parent_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    parent_sock.bind(("127.0.0.1", 0))
    port = parent_sock.getsockname()[1]
    args = ["companion.cli", "--sysid", "7", "--config", CONFIG, "--listen", "udpin:127.0.0.1:0"]
    child = start(folder, "companion7", [*args, "--vehicle", "udpout:127.0.0.1:9"])
    out: dict = {"forked": isinstance(child, launch.ForkedChild)}
    try:
        deadline = time.monotonic() + 60
        while "ready" not in (folder / "companion7.log").read_text():
            if child.poll() is not None or time.monotonic() > deadline:
                out["not_ready"] = (folder / "companion7.log").read_text()
                return out
            time.sleep(0.05)
        out["comm"] = Path(f"/proc/{child.pid}/comm").read_text().strip()
        out["session"] = int(Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()[3])
        out["pid"] = child.pid
        parent_sock.close()
        again = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            again.bind(("127.0.0.1", port))
            out["port_free"] = True
        except OSError:
            out["port_free"] = False
        again.close()
        try:
            child.wait(timeout=0.2)
            out["wait_timed_out"] = False
        except subprocess.TimeoutExpired:
            out["wait_timed_out"] = True
        child.kill()
        out["code"] = child.wait(timeout=30)
        out["returncode"] = child.returncode
    finally:
        parent_sock.close()
        child.send_signal(signal.SIGKILL)
    return out


if __name__ == "__main__":
    case, folder = sys.argv[1], Path(sys.argv[2])
    print(json.dumps({"exit": exit_case, "signal": signal_case}[case](folder)))
