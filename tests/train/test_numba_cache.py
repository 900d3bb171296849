"""The compiled code's cache folder follows the code: an edit to any module compiled code
can depend on gives a new folder, so no caller keeps a stale helper's machine code."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numba
import pytest

from garbi_hil.rig.loopback import environment
from garbi_hil.train import numba_cache


def tree(root, files: dict[str, str]):
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_the_digest_changes_with_any_compiled_dependency_and_nothing_else(tmp_path):
    root = tree(tmp_path, {"core/params.py": "LIMIT = 1\n", "train/kernel.py": "x = 1\n",
                           "gym/compiled.py": "y = 1\n", "agent/runner.py": "z = 1\n"})
    before = numba_cache.code_digest(root)
    assert numba_cache.code_digest(root) == before
    (root / "agent/runner.py").write_text("z = 2\n")  # not compiled, not read by compiled code
    assert numba_cache.code_digest(root) == before
    for name in ("core/params.py", "train/kernel.py", "gym/compiled.py"):
        text = (root / name).read_text()
        (root / name).write_text(text + "# edited\n")
        assert numba_cache.code_digest(root) != before, name
        (root / name).write_text(text)
        assert numba_cache.code_digest(root) == before
    (root / "train/learners").mkdir()
    (root / "train/learners/loops.py").write_text("w = 1\n")  # a new module counts too
    assert numba_cache.code_digest(root) != before


@pytest.fixture
def restore_numba_cache_dir():
    saved = numba.config.CACHE_DIR
    yield
    numba.config.CACHE_DIR = saved


def test_numba_is_pointed_at_this_codes_folder(tmp_path, monkeypatch, restore_numba_cache_dir):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    folder = numba_cache.use_versioned_cache()
    assert folder == tmp_path / "garbi-hil" / "numba" / numba_cache.code_digest()
    assert folder.is_dir() and numba.config.CACHE_DIR == str(folder)


def test_a_users_numba_cache_dir_is_left_alone(tmp_path, monkeypatch,
                                               restore_numba_cache_dir):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    numba.config.CACHE_DIR = "unchanged"
    assert numba_cache.use_versioned_cache() is None
    assert numba.config.CACHE_DIR == "unchanged"
    assert not (tmp_path / "garbi-hil").exists()


def test_an_unwritable_cache_home_falls_back_to_numbas_own_places(
        tmp_path, monkeypatch, restore_numba_cache_dir):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    numba.config.CACHE_DIR = "unchanged"
    assert numba_cache.use_versioned_cache() is None
    assert numba.config.CACHE_DIR == "unchanged"


def test_only_the_newest_folders_are_kept(tmp_path):
    now = time.time()
    for i in range(numba_cache.KEEP + 3):
        folder = tmp_path / f"v{i}"
        (folder / "sub").mkdir(parents=True)
        os.utime(folder, (now - 100 * i, now - 100 * i))
    numba_cache._prune(tmp_path, keep=numba_cache.KEEP)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f"v{i}" for i in range(numba_cache.KEEP)]


def test_a_fresh_process_compiles_into_the_versioned_folder(tmp_path):
    env = environment()
    env.pop("NUMBA_CACHE_DIR", None)
    env["XDG_CACHE_HOME"] = str(tmp_path)
    code = ("import numba, garbi_hil.gym.compiled; from garbi_hil.train import fastmodel; "
            "assert fastmodel._clip_unit(3.0) == 1.0; print(numba.config.CACHE_DIR)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()
    folder = tmp_path / "garbi-hil" / "numba" / numba_cache.code_digest()
    assert out[0] == str(folder)
    assert [p.name for p in folder.rglob("fastmodel._clip_unit-*.nbi")]  # compiled there
