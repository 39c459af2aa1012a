"""One switch for the per-tick kernels.

Kernels are written in plain scalar arithmetic on float64 arrays, so the same source runs
under CPython (readable, debuggable) and under numba (fast); on this code the two give the
same bits (tests/test_control_fingerprint.py checks both against one recorded fingerprint).
``SITL_CTL_NO_JIT=1`` turns the compiler off, which also makes every kernel steppable in
pdb -- and numba is then never imported.

The compiler costs about a second of start-up (importing numba and loading the cached
machine code) and then runs a tick several times faster, so a short job is done sooner
interpreted: a command that knows its size may call ``choose`` before the first kernel
module is imported (``sitl-ctl replay --jit auto`` does, from the log's size).
"""
from __future__ import annotations

import os

_DISABLED = os.environ.get("SITL_CTL_NO_JIT", "") not in ("", "0")
_numba = None
_fixed = False  # a kernel has been defined: the choice can no longer change

JIT_ENABLED = not _DISABLED


def choose(compiled: bool) -> bool:
    """Compile the kernels (True) or run them interpreted (False), before any kernel module
    is imported; returns the choice in force. ``SITL_CTL_NO_JIT=1`` wins over True. Once a
    kernel is defined the process keeps what it has (the same bits either way: only the
    speed would differ), and that is what is returned."""
    global JIT_ENABLED
    if not _fixed:
        JIT_ENABLED = bool(compiled) and not _DISABLED
    return JIT_ENABLED


def source_cache_dir(base: str | None = None, root: str | None = None) -> str | None:
    """numba's cache folder for this exact package source: ``base`` (default
    ``$NUMBA_CACHE_DIR``, else ``$XDG_CACHE_HOME/sitl_ctl/numba``, else
    ``~/.cache/sitl_ctl/numba``) / a hash of every ``.py`` file of the package.

    numba invalidates a cached kernel only when the file that defines it changes, not when a
    kernel it calls in another module does (four-step and two-step call
    ``control/attitude.py``; the tlog scanner calls ``link/framing.py``): after an edit or an
    upgrade it would run the old machine code. Keyed by the whole source, a changed package
    compiles afresh into a new folder. None if the folder cannot be made (numba's own default,
    ``__pycache__`` beside the sources, is then used). ``root``: the package folder (tests)."""
    import hashlib

    root = root or os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for d, dirs, files in os.walk(root):
        dirs[:] = sorted(x for x in dirs if x != "__pycache__")
        for f in sorted(files):
            if f.endswith(".py"):
                path = os.path.join(d, f)
                h.update(os.path.relpath(path, root).replace(os.sep, "/").encode() + b"\0")
                with open(path, "rb") as fh:
                    h.update(fh.read())
    if base is None:
        base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
            os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "sitl_ctl", "numba")
    digest = h.hexdigest()[:16]
    # a child process inherits the folder its parent chose (os.environ): the same source, kept
    path = base if os.path.basename(os.path.normpath(base)) == digest else os.path.join(base, digest)
    try:
        os.makedirs(path, exist_ok=True)
        if not os.access(path, os.W_OK):
            return None
        os.utime(path)  # in use: the newest
    except OSError:
        return None
    _prune(os.path.dirname(path), keep=path)
    return path


_KEEP_SOURCES = 4  # cache folders of other sources kept (the most recently used)
_PRUNE_AFTER_S = 3600.0  # and none younger than this is removed (another process may be compiling into it)


def _prune(base: str, keep: str) -> None:
    """Remove the cache folders of older sources under ``base`` (each edit of the package
    makes a new one, a few MB to tens of MB): all but the ``_KEEP_SOURCES`` most recently
    used, and only those unused for ``_PRUNE_AFTER_S``."""
    import shutil
    import time

    try:
        entries = [e for e in os.scandir(base) if e.is_dir() and len(e.name) == 16 and e.path != keep
                   and all(c in "0123456789abcdef" for c in e.name)]
        entries.sort(key=lambda e: e.stat().st_mtime, reverse=True)
        now = time.time()
        for e in entries[_KEEP_SOURCES:]:
            if now - e.stat().st_mtime > _PRUNE_AFTER_S:
                shutil.rmtree(e.path, ignore_errors=True)
    except OSError:
        pass


def jit(fn):
    """Compile ``fn`` with numba (cached on disk, in ``source_cache_dir()``), or return it unchanged."""
    global _fixed, _numba, JIT_ENABLED
    _fixed = True
    if JIT_ENABLED and _numba is None:
        cache = source_cache_dir()
        if cache is not None:  # read by numba's config when it is imported
            os.environ["NUMBA_CACHE_DIR"] = cache
        try:  # numba is a declared dependency; the fallback serves a broken install
            import numba as _numba
        except ImportError:  # pragma: no cover
            JIT_ENABLED = False
        else:
            if cache is not None:  # numba imported earlier by someone else: its config, set now
                _numba.config.CACHE_DIR = cache
    if not JIT_ENABLED:
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)
