"""numba's cache folder is keyed by the whole package source (``_jit.source_cache_dir``):
numba alone would keep a kernel's machine code when only a module it calls changed."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from sitl_ctl import _jit

PKG = Path(_jit.__file__).resolve().parent


def test_the_folder_follows_the_source_and_a_child_keeps_its_parent_s(tmp_path):
    tree = tmp_path / "pkg"
    shutil.copytree(PKG / "control", tree / "control", ignore=shutil.ignore_patterns("__pycache__"))
    base = tmp_path / "cache"
    a = _jit.source_cache_dir(str(base), str(tree))
    assert a is not None and Path(a).parent == base and Path(a).is_dir()
    assert _jit.source_cache_dir(str(base), str(tree)) == a
    assert _jit.source_cache_dir(a, str(tree)) == a  # inherited through NUMBA_CACHE_DIR: not nested
    (tree / "control" / "__pycache__").mkdir(exist_ok=True)
    (tree / "control" / "__pycache__" / "x.nbi").write_bytes(b"cache files do not count")
    assert _jit.source_cache_dir(str(base), str(tree)) == a
    f = tree / "control" / "attitude.py"  # a module the controllers' kernels call
    f.write_text(f.read_text() + "\n# edited\n")
    b = _jit.source_cache_dir(str(base), str(tree))
    assert b is not None and b != a


def test_an_unusable_folder_leaves_numba_its_default(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert _jit.source_cache_dir(str(blocker / "cache"), str(PKG)) is None


def test_the_kernels_are_cached_in_the_source_s_folder(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    env.pop("SITL_CTL_NO_JIT", None)
    code = ("import numba.core.config as c, sitl_ctl.frames as f, numpy as np; f.qmul(np.ones(4), np.ones(4));"
            "print(c.CACHE_DIR)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    want = _jit.source_cache_dir(str(tmp_path))
    assert out.stdout.strip() == want
    assert any(Path(want).rglob("*.nbi"))


def test_old_sources_folders_are_pruned_the_recent_ones_kept(tmp_path):
    import time

    old = time.time() - 2 * _jit._PRUNE_AFTER_S
    names = [f"{k:016x}" for k in range(8)]
    for k, n in enumerate(names):
        d = tmp_path / n
        d.mkdir()
        (d / "k.nbi").write_bytes(b"")
        t = old - 60 * k if k < 6 else time.time()  # the last two: in use a moment ago
        os.utime(d, (t, t))
    (tmp_path / "not-a-cache").mkdir()
    keep = _jit.source_cache_dir(str(tmp_path), str(PKG))
    left = sorted(p.name for p in tmp_path.iterdir())
    # ours, the two recent ones, the most recent old ones up to _KEEP_SOURCES, the stranger
    assert Path(keep).name in left and "not-a-cache" in left
    assert set(names[6:]) <= set(left)
    assert [n for n in names[:6] if n in left] == names[:_jit._KEEP_SOURCES - 2]
