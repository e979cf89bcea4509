"""Every command that README.md and docs/ show is one the code accepts.

Each shell line in a fenced block of the documents is split as the shell
would split it. A heliform command must name a subcommand it has, with
flags its ``--help`` lists; a script under benchmarks/ or tests/ must
exist and list its flags; a test path given to pytest must exist. So a
document cannot drift from the code without a test failing.
"""

from __future__ import annotations

import functools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
HELIFORM = ("heliform-gcs", "heliform-sitl", "heliform-companion")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)


def shell_lines(text: str) -> list[str]:
    """The command lines of the ``sh``/``bash``/unlabelled fenced blocks, with
    continuation lines joined and comments dropped."""
    out = []
    for lang, body in FENCE.findall(text):
        if lang not in ("", "sh", "bash", "console", "shell"):
            continue
        body = body.replace("\\\n", " ")
        for line in body.splitlines():
            line = line.strip().removeprefix("$ ")
            if line and not line.startswith("#"):
                out.append(line)
    return out


def commands() -> list[tuple[str, list[str]]]:
    """(where, argv) of every documented invocation of heliform's own commands."""
    found = []
    for doc in DOCS:
        for line in shell_lines(doc.read_text()):
            try:
                words = shlex.split(line, comments=True)
            except ValueError:
                continue
            # One line may chain commands: a && b, a; b, a & b, a | b.
            argv: list[str] = []
            for w in [*words, "&&"]:
                if w in ("&&", "||", ";", "&", "|"):
                    if argv:
                        found.append((f"{doc.name}: {line}", argv))
                    argv = []
                else:
                    argv.append(w)
    keep = []
    for where, argv in found:
        while argv and re.fullmatch(r"[A-Z_]+=\S*", argv[0]):  # VAR=value command ...
            argv = argv[1:]
        if not argv:
            continue
        if argv[0] in ("sudo", "ip", "nice", "time", "/usr/bin/time", "flock") and len(argv) > 1:
            continue  # privileged network set-up and wrappers are shown, not checked here
        if argv[0] in HELIFORM or (argv[0] in ("python", "python3") and len(argv) > 1):
            keep.append((where, argv))
    return keep


@functools.cache
def help_text(*prefix: str) -> str:
    if prefix[0] in HELIFORM:
        argv = [
            sys.executable,
            "-m",
            {
                "heliform-gcs": "groundstation.cli",
                "heliform-sitl": "sim_backend.cli",
                "heliform-companion": "companion.cli",
            }[prefix[0]],
            *prefix[1:],
            "--help",
        ]
    else:
        argv = [sys.executable, *prefix[1:], "--help"]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"{' '.join(prefix)} --help failed:\n{r.stdout}{r.stderr}"
    return r.stdout


def subcommands(cmd: str) -> set[str]:
    """The subcommands a heliform command's --help lists: argparse's listing
    under a ``COMMAND`` metavar (one name per line), or those its epilog
    names as ``'CMD NAME'`` (a subcommand parsed before the main parser).
    Choices of an option (``{a,b}``) are not subcommands."""
    text = help_text(cmd)
    m = re.search(r"^  COMMAND\n(.*?)^\S", text, re.M | re.S)
    if m:
        return set(re.findall(r"^    (\w[\w-]*)", m.group(1), re.M))
    return set(re.findall(rf"'{re.escape(cmd)} (\w[\w-]*)", " ".join(text.split())))


def flags_of(argv: list[str]) -> list[str]:
    return [w.split("=", 1)[0] for w in argv if w.startswith("--")]


DOCUMENTED = commands()


def test_the_documents_show_commands():
    """The extraction itself found the README's two commands and more."""
    shown = [" ".join(a) for _, a in DOCUMENTED]
    assert "heliform-gcs fly" in shown
    assert any(a[:3] == ["python", "-m", "pytest"] for _, a in DOCUMENTED)
    assert len(DOCUMENTED) >= 20


@pytest.mark.parametrize(("where", "argv"), DOCUMENTED, ids=[w for w, _ in DOCUMENTED])
def test_documented_command_matches_the_code(where, argv):
    if argv[0] in HELIFORM:
        subs = subcommands(argv[0])
        prefix = (argv[0],)
        if len(argv) > 1 and argv[1] in subs:
            prefix = (argv[0], argv[1])
        elif len(argv) > 1 and not argv[1].startswith("-") and subs and argv[0] != "heliform-sitl":
            # heliform-gcs and heliform-companion take no positional before a subcommand.
            pytest.fail(f"{argv[1]!r} is not a subcommand of {argv[0]} ({sorted(subs)})")
        text = help_text(*prefix)
        missing = [f for f in flags_of(argv) if f not in text]
        assert not missing, f"{' '.join(prefix)} has no {missing}"
        return
    # python -m MODULE ... or python SCRIPT ...
    if argv[1] == "-m":
        if argv[2] == "pytest":
            paths = [w.split("::")[0] for w in argv[3:] if not w.startswith("-") and ("/" in w or w.endswith(".py"))]
            assert all((ROOT / p).exists() for p in paths), f"no such test path in {argv}"
        return
    if argv[1] == "-c":
        return
    script = ROOT / argv[1]
    assert script.is_file(), f"{argv[1]} does not exist"
    text = help_text("python", argv[1])
    missing = [f for f in flags_of(argv) if f not in text]
    assert not missing, f"{argv[1]} has no {missing}"


PATH_REF = re.compile(
    r"`((?:companion|sim_backend|groundstation|benchmarks|tests|configs|docs|scripts)/[\w./-]+)(?:::(\w+))?"
)


def path_references() -> list[tuple[str, str, str | None]]:
    refs = []
    for doc in DOCS:
        for m in PATH_REF.finditer(doc.read_text()):
            refs.append((doc.name, m.group(1).rstrip(".:"), m.group(2)))
    return refs


@pytest.mark.parametrize(("doc", "path", "name"), path_references(), ids=lambda v: str(v))
def test_documented_paths_and_tests_exist(doc, path, name):
    """A file, folder or test that a document names is there."""
    target = ROOT / path.split(":")[0]
    assert target.exists(), f"{doc} names {path}, which does not exist"
    if name is not None:
        assert re.search(rf"^(def|class) {name}\b", target.read_text(), re.M), f"{doc}: no {name} in {path}"
