"""Where numba's cache goes: a writable per-user folder, never the sources."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from companion.core.jit import HAVE_NUMBA

ROOT = Path(__file__).resolve().parents[2]


def cache_dir_in(env: dict[str, str]) -> Path:
    code = "from companion.core import jit; print(jit.cache_dir())"
    base = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    r = subprocess.run(
        [sys.executable, "-c", code], env={**base, **env}, cwd=ROOT, capture_output=True, text=True, check=True
    )
    return Path(r.stdout.strip())


def test_numba_cache_dir_overrides(tmp_path):
    d = cache_dir_in({"NUMBA_CACHE_DIR": str(tmp_path)})
    assert d.parent == tmp_path and d.name.startswith("heliform-")


def test_the_per_user_cache_folder_is_the_default(tmp_path):
    d = cache_dir_in({"XDG_CACHE_HOME": str(tmp_path)})
    assert d.parent == tmp_path / "heliform"


def test_an_unwritable_home_falls_back_to_the_temporary_folder(tmp_path):
    # /proc refuses new folders to everyone, root included: a service user's home.
    d = cache_dir_in({"HOME": "/proc/heliform-no-home", "TMPDIR": str(tmp_path)})
    assert d.parent.parent == tmp_path and d.parent.name.startswith("heliform-")


def test_the_folder_follows_the_core_sources(tmp_path):
    """A changed core never meets an old cache: the folder is named by a
    hash of the core's sources (here: of a copy, before and after one more
    comment in one of its files)."""
    copy = tmp_path / "core"
    shutil.copytree(ROOT / "companion" / "core", copy, ignore=shutil.ignore_patterns("__pycache__"))

    def digest() -> str:
        spec = importlib.util.spec_from_file_location("jit_copy", copy / "jit.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.sources_digest()

    a = digest()
    assert digest() == a  # the same sources, the same folder
    with (copy / "dynamics.py").open("a") as f:
        f.write("# changed\n")
    assert digest() != a


WARM_UP_APART = """
import sys
from companion.core import jit
from companion.core.dynamics import rotation

watch = jit.CompileWatch()
if sys.argv[1] == "apart":
    jit.warm_up_apart(lambda: rotation(0.1, 0.2, 0.3))
else:
    rotation(0.1, 0.2, 0.3)
watch.mark()
rotation(0.3, 0.2, 0.1)  # the same signature: nothing to compile
print(watch.summary()["compiles_in_warmup"], watch.compiles, jit.cache_is_warm())
"""


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba's compiles")
def test_a_warm_up_apart_compiles_in_a_child_and_loads_here(tmp_path):
    """On an empty cache: a warm-up run here compiles here (numba's compile
    events, counted); run apart, the child compiles and fills the cache, and
    this process only loads (none counted), so it runs the cache's code."""

    def run(how: str) -> list[str]:
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / how)}
        r = subprocess.run(
            [sys.executable, "-c", WARM_UP_APART, how], env=env, cwd=ROOT, capture_output=True, text=True, check=True
        )
        return r.stdout.split()

    here_in, here_after, here_warm = run("here")
    assert int(here_in) > 0 and here_after == "0" and here_warm == "True"
    assert run("apart") == ["0", "0", "True"]
