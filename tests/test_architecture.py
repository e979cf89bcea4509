"""The allowed imports of docs/architecture.md, held against the code.

Every module's imports are read from its syntax tree, also those inside
functions (a late import is still a dependency), and each is checked
against the table of the architecture document.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STDLIB = set(sys.stdlib_module_names) | {"__future__"}

# Rooms, most specific first: (room, path prefix relative to the root).
ROOMS = (
    ("core", "companion/core/"),
    ("config", "companion/config/"),
    ("mav", "companion/mav/"),
    ("node", "companion/node/"),
    ("node", "companion/cli.py"),
    ("node", "companion/__init__.py"),
    ("sim", "sim_backend/"),
    ("gcs", "groundstation/"),
)
MODULE_ROOMS = (
    ("core", "companion.core"),
    ("config", "companion.config"),
    ("mav", "companion.mav"),
    ("node", "companion.node"),
    ("node", "companion.cli"),
    ("sim", "sim_backend"),
    ("gcs", "groundstation"),
    ("benchmarks", "benchmarks"),
)
ALLOWED = {
    "core": {"core"},
    "config": {"core", "config"},
    "mav": {"core", "mav"},
    "node": {"core", "config", "mav", "node"},
    "sim": {"core", "config", "mav", "sim"},
    "gcs": {"core", "config", "mav", "gcs"},
}
# The ground station may import the simulator only to launch a SITL flight,
# and the programs' entry points only to start a flight's processes from
# itself (forked, with the programs already imported).
EXCEPTIONS = {
    ("groundstation/flight.py", "sim"),
    ("groundstation/launch.py", "sim"),
    ("groundstation/launch.py", "node"),
}
THIRD_PARTY = {
    "core": {"numpy", "numba"},
    "config": {"numpy", "yaml"},
    "mav": {"numpy", "pymavlink", "fastcrc", "serial"},
    "node": {"numpy", "pymavlink"},
    "sim": {"numpy", "pymavlink"},
    "gcs": {"numpy", "pymavlink", "matplotlib", "scipy", "distributed"},
}
# The numerics run the same in a test, a companion and the simulator.
CORE_FORBIDDEN_STDLIB = {"socket", "selectors", "threading", "subprocess", "asyncio", "multiprocessing"}


def room_of_file(rel: str) -> str | None:
    for room, prefix in ROOMS:
        if rel == prefix or rel.startswith(prefix):
            return room
    return None


def room_of_module(name: str) -> str | None:
    for room, prefix in MODULE_ROOMS:
        if name == prefix or name.startswith(prefix + "."):
            return room
    if name == "companion":
        return "node"
    return None


def imports_of(source: str, module: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's package
                base = module.split(".")[: -node.level]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            out.append((node.lineno, name))
    return out


def violations(rel: str, source: str) -> list[str]:
    room = room_of_file(rel)
    if room is None:
        return []
    module = rel.removesuffix(".py").replace("/", ".").removesuffix(".__init__")
    found = []
    for line, name in imports_of(source, module):
        top = name.split(".")[0]
        target = room_of_module(name)
        if target is not None:
            if target not in ALLOWED[room] and (rel, target) not in EXCEPTIONS:
                found.append(f"{rel}:{line}: {room} imports {name} ({target})")
        elif top in STDLIB:
            if room == "core" and top in CORE_FORBIDDEN_STDLIB:
                found.append(f"{rel}:{line}: the core imports {name}")
        elif top not in THIRD_PARTY[room]:
            found.append(f"{rel}:{line}: {room} imports the third-party {name}")
    return found


def sources() -> list[Path]:
    return sorted(p for d in ("companion", "sim_backend", "groundstation") for p in (ROOT / d).rglob("*.py"))


def test_every_package_imports_only_what_the_architecture_allows():
    found = []
    for path in sources():
        rel = path.relative_to(ROOT).as_posix()
        found += violations(rel, path.read_text())
    assert not found, "imports the architecture does not allow:\n" + "\n".join(found)


def test_every_source_file_belongs_to_a_room():
    homeless = [
        p.relative_to(ROOT).as_posix() for p in sources() if room_of_file(p.relative_to(ROOT).as_posix()) is None
    ]
    assert not homeless, homeless


@pytest.mark.parametrize(
    ("rel", "source", "expected"),
    [
        ("companion/core/x.py", "import socket\n", "the core imports socket"),
        (
            "companion/core/x.py",
            "def f():\n    from companion.mav.codec import mav\n",
            "core imports companion.mav.codec",
        ),
        ("companion/mav/x.py", "from ..node import process\n", "mav imports companion.node"),
        ("sim_backend/x.py", "from companion.node.process import Companion\n", "sim imports companion.node"),
        ("groundstation/analysis.py", "import sim_backend.simulator\n", "gcs imports sim_backend"),
        ("companion/config/x.py", "import pymavlink\n", "third-party pymavlink"),
    ],
)
def test_the_check_catches_each_kind_of_violation(rel, source, expected):
    """The checker itself: each forbidden kind of import is reported."""
    assert any(expected in v for v in violations(rel, source)), violations(rel, source)


def test_the_allowed_exception_is_allowed():
    assert violations("groundstation/flight.py", "import sim_backend.plant\n") == []
