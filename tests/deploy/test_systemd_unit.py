"""The shipped systemd unit, deploy/heliform-companion@.service.

Read as systemd reads it (sections, repeatable keys, ``%i`` and ``${VAR}``
in commands), its keys are checked against what a board needs, its command
lines against the companion's own argument parser, and the whole file with
``systemd-analyze verify`` where that tool is installed (it needs no running
systemd: it loads the unit into an offline manager rooted in a temporary
folder holding the unit, the system's own targets and a stand-in for the
installed program).
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from companion.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "heliform-companion@.service"
INSTALLED = "/opt/heliform/bin/heliform-companion"


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """{section: {key: [values in order]}}, as systemd.syntax(7) reads a unit:
    comments start with # or ;, a trailing backslash continues a line, and
    a key may repeat (configparser would refuse that)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for line in text.replace("\\\n", " ").splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        m = re.fullmatch(r"\[([A-Za-z]+)\]", line)
        if m:
            current = sections.setdefault(m.group(1), {})
            continue
        assert current is not None, f"{line!r} before any section"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


UNIT_KEYS = parse_unit(UNIT.read_text())
SERVICE = UNIT_KEYS["Service"]


def one(key: str) -> str:
    values = SERVICE.get(key, [])
    assert len(values) == 1, f"[Service] {key}= appears {len(values)} times"
    return values[0]


def seconds(value: str) -> float:
    """A systemd time span (``3s``, ``500ms``, ``20min``, ``1min 30s``, bare seconds)."""
    units = {"ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, "m": 60.0, "h": 3600.0}
    total = 0.0
    for number, unit in re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]*)", value):
        total += float(number) * units[unit or "s"]
    return total


def command_argv(line: str, sysid: str = "2", env: dict[str, str] | None = None) -> list[str]:
    """A command line as systemd.service(5) expands it for instance ``sysid``:
    ``%i`` is the instance, ``${VAR}`` one word, ``$VAR`` split at white space."""
    env = env or {}
    line = line.lstrip("-@:+!")  # exit-status and privilege prefixes
    words = []
    for word in shlex.split(line.replace("%i", sysid)):
        m = re.fullmatch(r"\$\{(\w+)\}|\$(\w+)", word)
        if m and m.group(1):
            words.append(env.get(m.group(1), ""))
        elif m:
            words += env.get(m.group(2), "").split()
        else:
            words.append(word)
    return words


# The example environment file of docs/deploy.md, for a board whose
# flight controller is on the Raspberry Pi's UART.
EXAMPLE_ENV = {
    "HELIFORM_VEHICLE": "/dev/ttyAMA0,921600",
    "HELIFORM_LISTEN": "udpin:0.0.0.0:14702",
    "HELIFORM_ARGS": "--config /etc/heliform/scenario.yaml --network udpout:192.168.1.11:14701 "
    "--network udpout:192.168.1.100:14550 --signing-key /etc/heliform/fleet.key",
}


def test_one_instance_per_system_id_with_its_own_environment_file():
    assert UNIT.name.endswith("@.service"), "a template unit: heliform-companion@SYSID"
    assert one("EnvironmentFile") == "/etc/heliform/companion-%i.env"
    argv = command_argv(one("ExecStart"), "7", EXAMPLE_ENV)
    assert argv[argv.index("--sysid") + 1] == "7"


def test_restart_policy():
    assert one("Restart") == "on-failure"
    # Soon enough that a helicopter is not long without its companion, slow
    # enough that a failing start does not spin the board's CPU.
    assert 1.0 <= seconds(one("RestartSec")) <= 30.0
    # Retried for as long as the board runs (a USB flight controller appears
    # only when powered): systemd gives up after 5 starts in 10 s by default.
    assert UNIT_KEYS["Unit"].get("StartLimitIntervalSec") == ["0"]


def test_a_dedicated_user_with_the_serial_group():
    assert one("User") not in ("", "root", "0")
    assert one("User") == "heliform"
    assert "dialout" in one("SupplementaryGroups").split()


def test_the_cache_is_writable_under_a_read_only_install():
    """ProtectSystem=strict makes every file system read-only to the service;
    CacheDirectory= is the one writable place, and numba is pointed there."""
    assert one("ProtectSystem") == "strict"
    assert one("CacheDirectory") == "heliform"
    env = dict(v.split("=", 1) for v in SERVICE["Environment"])
    assert env["NUMBA_CACHE_DIR"] == "/var/cache/heliform"
    assert "MemoryDenyWriteExecute" not in SERVICE, "numba's JIT writes the code it runs"


def test_the_prepare_step_runs_before_the_companion():
    pre = command_argv(one("ExecStartPre"))
    assert pre == [INSTALLED, "prepare"]
    # Compiling on a cold cache takes minutes on a board: the start time-out
    # must cover it (about 3 minutes emulated here; a Raspberry Pi 4 is faster).
    assert seconds(one("TimeoutStartSec")) >= 600


def test_the_prepare_subcommand_exists():
    """ExecStartPre's ``heliform-companion prepare`` is a subcommand the
    companion has (its own --help names it)."""
    r = subprocess.run(
        [sys.executable, "-m", "companion.cli", "prepare", "--help"], cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0 and "heliform-companion prepare" in r.stdout, r.stdout + r.stderr


def test_exec_start_is_a_command_line_the_companion_accepts():
    """The expanded ExecStart, with the documented environment file, parses
    with the companion's own parser into the intended settings."""
    argv = command_argv(one("ExecStart"), "2", EXAMPLE_ENV)
    assert argv[0] == INSTALLED
    args = build_parser().parse_args(argv[1:])
    assert args.sysid == 2
    assert args.vehicle == "/dev/ttyAMA0,921600"
    assert args.listen == "udpin:0.0.0.0:14702"
    assert args.network == ["udpout:192.168.1.11:14701", "udpout:192.168.1.100:14550"]
    assert args.signing_key == "/etc/heliform/fleet.key"
    assert args.config == "/etc/heliform/scenario.yaml"
    assert "--group" not in argv, "--group means companions on 127.0.0.1: not a board's"


def test_the_documented_environment_file_is_the_one_tested():
    """docs/deploy.md shows the environment file these tests expand."""
    doc = (ROOT / "docs" / "deploy.md").read_text()
    for key, value in EXAMPLE_ENV.items():
        assert f"{key}={value}" in doc, f"docs/deploy.md lacks {key}={value}"


def test_systemd_analyze_verify(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (Debian's systemd package has it)")
    root = tmp_path / "root"
    (root / "etc/systemd/system").mkdir(parents=True)
    shutil.copy(UNIT, root / "etc/systemd/system" / UNIT.name)
    # The targets the unit orders itself after and is wanted by.
    for d in ("/usr/lib/systemd/system", "/lib/systemd/system"):
        if Path(d).is_dir() and not (root / d.lstrip("/")).exists():
            shutil.copytree(d, root / d.lstrip("/"), symlinks=True)
    program = root / INSTALLED.lstrip("/")
    program.parent.mkdir(parents=True)
    program.write_text("#!/bin/sh\n")
    program.chmod(0o755)
    instance = UNIT.name.replace("@.", "@2.")
    r = subprocess.run(
        [tool, "verify", "--man=no", f"--root={root}", instance], capture_output=True, text=True, timeout=120
    )
    # verify exits 0 on lines it ignores ("Failed to parse ..., ignoring"):
    # any output at all is a finding.
    assert r.returncode == 0 and not (r.stdout + r.stderr).strip(), r.stdout + r.stderr


def test_systemd_analyze_verify_finds_a_broken_unit(tmp_path):
    """The check above can fail: the same procedure on a unit with a bad
    restart policy and a missing program reports both."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (Debian's systemd package has it)")
    root = tmp_path / "root"
    (root / "etc/systemd/system").mkdir(parents=True)
    broken = UNIT.read_text().replace("Restart=on-failure", "Restart=sometimes")
    (root / "etc/systemd/system" / UNIT.name).write_text(broken)
    for d in ("/usr/lib/systemd/system", "/lib/systemd/system"):
        if Path(d).is_dir() and not (root / d.lstrip("/")).exists():
            shutil.copytree(d, root / d.lstrip("/"), symlinks=True)
    r = subprocess.run(
        [tool, "verify", "--man=no", f"--root={root}", UNIT.name.replace("@.", "@2.")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = r.stdout + r.stderr
    assert "sometimes" in out and "not executable" in out, out
