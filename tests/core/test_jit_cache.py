"""Where numba's cache goes: a writable per-user folder, never the sources."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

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
