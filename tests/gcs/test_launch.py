"""A flight's children forked from the ground station: the same program,
output, exit codes and signals as the command line's, and nothing of the
parent's but its output."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from groundstation import launch

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "configs" / "two_helicopters.yaml")


def _start(tmp_path: Path, name: str, args: list[str]):
    log = (tmp_path / f"{name}.log").open("w")
    try:
        return launch.start(name, [sys.executable, "-m", *args], log, {"PATH": "/usr/bin:/bin"})
    finally:
        log.close()  # the child has its own copy


@pytest.mark.skipif(not launch.can_fork(), reason="fork is Linux-only here")
def test_a_forked_child_says_and_exits_what_its_command_line_does(tmp_path):
    args = ["companion.cli", "--sysid", "0"]
    forked = _start(tmp_path, "forked", args)
    assert isinstance(forked, launch.ForkedChild)
    assert forked.wait(timeout=60) == 2
    by_hand = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert by_hand.returncode == 2
    assert (tmp_path / "forked.log").read_text() == by_hand.stderr
    assert "--sysid 0: must be 1..250" in by_hand.stderr


@pytest.mark.skipif(not launch.can_fork(), reason="fork is Linux-only here")
def test_a_forked_child_is_its_own_process_and_reports_the_signal_that_ended_it(tmp_path):
    # The parent's socket: a child that kept it would keep its port bound.
    parent_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    parent_sock.bind(("127.0.0.1", 0))
    port = parent_sock.getsockname()[1]
    child = _start(
        tmp_path,
        "companion7",
        [
            "companion.cli",
            "--sysid",
            "7",
            "--config",
            CONFIG,
            "--listen",
            "udpin:127.0.0.1:0",
            "--vehicle",
            "udpout:127.0.0.1:9",
        ],
    )
    try:
        deadline = time.monotonic() + 60
        while "ready" not in (tmp_path / "companion7.log").read_text():
            assert child.poll() is None, (tmp_path / "companion7.log").read_text()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert Path(f"/proc/{child.pid}/comm").read_text().strip() == "companion7"
        # Its own session, as start_new_session gives a Popen child.
        assert Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()[3] == str(child.pid)
        parent_sock.close()
        again = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        again.bind(("127.0.0.1", port))  # free: the child holds no copy of it
        again.close()
        with pytest.raises(subprocess.TimeoutExpired):
            child.wait(timeout=0.2)
        child.kill()
        assert child.wait(timeout=30) == -signal.SIGKILL
        assert child.returncode == -signal.SIGKILL
    finally:
        parent_sock.close()
        child.kill()


def test_with_a_thread_running_the_child_is_started_by_popen(tmp_path):
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert not launch.can_fork()
        child = _start(tmp_path, "popen", ["companion.cli", "--sysid", "0"])
        assert isinstance(child, subprocess.Popen)
        assert child.wait(timeout=60) == 2
    finally:
        stop.set()
        t.join()
    assert "--sysid 0: must be 1..250" in (tmp_path / "popen.log").read_text()
