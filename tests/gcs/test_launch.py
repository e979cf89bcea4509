"""A flight's children forked from the ground station: the same program,
output, exit codes and signals as the command line's, and nothing of the
parent's but its output. The forks happen in a fresh interpreter
(tests/support/launch_child.py), as in ``heliform-gcs fly``: this suite's
own process may hold threads."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from groundstation import launch

ROOT = Path(__file__).resolve().parents[2]
HELPER = ROOT / "tests" / "support" / "launch_child.py"
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork is used on Linux only")


def _case(name: str, folder: Path) -> dict:
    r = subprocess.run([sys.executable, str(HELPER), name, str(folder)], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_forked_child_says_and_exits_what_its_command_line_does(tmp_path):
    seen = _case("exit", tmp_path)
    assert seen == {"forked": True, "code": 2}
    by_hand = subprocess.run(
        [sys.executable, "-m", "companion.cli", "--sysid", "0"], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert by_hand.returncode == 2
    assert (tmp_path / "forked.log").read_text() == by_hand.stderr
    assert "--sysid 0: must be 1..250" in by_hand.stderr


def test_a_forked_child_is_its_own_process_and_reports_the_signal_that_ended_it(tmp_path):
    seen = _case("signal", tmp_path)
    assert seen["forked"] and "not_ready" not in seen, seen
    assert seen["comm"] == "companion7"  # ps -o comm, pgrep companion7
    assert seen["session"] == seen["pid"]  # its own session, as start_new_session gives a Popen child
    assert seen["port_free"]  # it holds no copy of the parent's socket
    assert seen["wait_timed_out"]
    assert seen["code"] == seen["returncode"] == -signal.SIGKILL


def test_with_a_thread_running_the_child_is_started_by_popen(tmp_path):
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert not launch.can_fork()
        with (tmp_path / "popen.log").open("w") as log:
            child = launch.start("popen", [sys.executable, "-m", "companion.cli", "--sysid", "0"], log, {})
        assert isinstance(child, subprocess.Popen)
        assert child.wait(timeout=60) == 2
    finally:
        stop.set()
        t.join()
    assert "--sysid 0: must be 1..250" in (tmp_path / "popen.log").read_text()
