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


def jit(fn):
    """Compile ``fn`` with numba (cached on disk), or return it unchanged."""
    global _fixed, _numba, JIT_ENABLED
    _fixed = True
    if JIT_ENABLED and _numba is None:
        try:  # numba is a declared dependency; the fallback serves a broken install
            import numba as _numba
        except ImportError:  # pragma: no cover
            JIT_ENABLED = False
    if not JIT_ENABLED:
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)
