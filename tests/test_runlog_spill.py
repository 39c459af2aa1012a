"""RunLog with checkpoints: rows leave memory for the partial file, the saved log is the same
as without checkpoints, and a log killed between checkpoints loads from them."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import tracemalloc

import numpy as np
import pytest

from sitl_ctl import runlog
from sitl_ctl.runlog import RunLog, partial_path

WIDE = 200  # a row about as wide as a flight's (float64 values)


def _row(i: int, rng: np.random.Generator) -> dict:
    row = {"t_s": i * 0.01, "p_ned_m": rng.normal(size=3), "q": rng.normal(size=4), "ctl.w": rng.normal(size=WIDE)}
    if i % 7 == 0:
        row["sometimes"] = float(i)  # absent on most ticks: NaN there
    if i >= 150:
        row["late.m"] = rng.normal(size=(2, 2))  # appears after the first checkpoints
    return row


def _fill(log: RunLog, n: int, seed: int, ckpt_path=None, every: int = 100) -> None:
    rng = np.random.default_rng(seed)
    for i in range(n):
        log.append(_row(i, rng))
        if ckpt_path is not None and (i + 1) % every == 0:
            log.checkpoint(ckpt_path)


def _same(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        assert a[k].dtype == b[k].dtype == np.float64 and a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # NaN where NaN, bit for bit elsewhere


def test_checkpointed_log_saves_and_reads_the_same_as_a_plain_one(tmp_path):
    plain, spilled = RunLog({"name": "x"}), RunLog({"name": "x"})
    _fill(plain, 437, seed=3)
    _fill(spilled, 437, seed=3, ckpt_path=tmp_path / "b.npz")
    assert len(spilled) == len(plain) == 437
    assert sum(len(c) for c in spilled._cols.values()) < 40 * len(spilled._cols)  # only the last 37 rows in memory
    _same(plain.arrays(), spilled.arrays())  # read back from the partial file before the save
    assert list(spilled.arrays(["q", "nope", "t_s"])) == ["q", "t_s"]
    plain.save(tmp_path / "a.npz")
    spilled.save(tmp_path / "b.npz", )
    assert not partial_path(tmp_path / "b.npz").exists()
    a, meta_a = runlog.load(tmp_path / "a.npz")
    b, meta_b = runlog.load(tmp_path / "b.npz")
    _same(a, b)
    assert meta_a == meta_b == {"name": "x"}
    with np.load(tmp_path / "a.npz") as za, np.load(tmp_path / "b.npz") as zb:
        assert za.files == zb.files  # same members in the same order, meta first
    _same(spilled.arrays(), a)  # after the save: from the saved file
    np.testing.assert_array_equal(spilled.arrays(["p_ned_m"])["p_ned_m"], a["p_ned_m"])
    with pytest.raises(RuntimeError):
        spilled.append({"t_s": 9.0})


def test_save_assembles_a_few_columns_at_a_time(tmp_path):
    """A group limit below one column's size: each column is assembled alone, same file."""
    plain, spilled = RunLog(), RunLog()
    _fill(plain, 250, seed=5)
    _fill(spilled, 250, seed=5, ckpt_path=tmp_path / "b.npz")
    tmp = str(tmp_path / "b_small.npz")
    spilled._save_spilled(tmp, group_bytes=1)
    with np.load(tmp) as z:
        _same({k: z[k] for k in z.files if k != "meta"}, plain.arrays())


def test_memory_stays_flat_over_checkpoints(tmp_path):
    """tracemalloc peak while appending and checkpointing N x 100 rows does not grow with N."""
    rng = np.random.default_rng(1)
    rows = [_row(i, rng) for i in range(100)]

    def peak(n_checkpoints: int, path) -> int:
        log = RunLog({"name": "soak"})
        tracemalloc.start()
        try:
            for _ in range(n_checkpoints):
                for r in rows:
                    log.append(r)
                log.checkpoint(path)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    short, long = peak(5, tmp_path / "s.npz"), peak(100, tmp_path / "l.npz")
    row_bytes = 8 * (1 + 3 + 4 + WIDE)
    assert long < short + 10 * 100 * row_bytes  # 95 more checkpoints' rows (95 x 166 kB) stayed out of memory
    assert os.path.getsize(partial_path(tmp_path / "l.npz")) > 100 * 100 * row_bytes  # they are on disk


def test_killed_writer_loads_from_the_checkpoints(tmp_path):
    """A real process SIGKILLed after 5 checkpoints and 40 more rows: the 500 checkpointed rows load."""
    path = tmp_path / "controller.npz"
    code = textwrap.dedent(f"""
        import sys, numpy as np
        from sitl_ctl.runlog import RunLog
        log = RunLog({{"kind": "fly"}})
        for i in range(540):
            log.append({{"t_s": i * 0.01, "p_ned_m": [i, 2.0 * i, -1.0]}})
            if (i + 1) % 100 == 0:
                log.checkpoint({str(path)!r})
        print("ready", flush=True)
        sys.stdin.read()
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    try:
        assert proc.stdout.readline().strip() == b"ready"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not path.exists()
    arrays, meta = runlog.load(path)
    assert meta == {"kind": "fly", "partial": True}
    np.testing.assert_array_equal(arrays["t_s"], np.arange(500) * 0.01)
    np.testing.assert_array_equal(arrays["p_ned_m"][:, 1], 2.0 * np.arange(500))


def test_a_failed_checkpoint_keeps_its_rows(tmp_path):
    """The partial file cannot be written: the rows stay in memory and nothing is lost."""
    log = RunLog()
    _fill(log, 120, seed=2)
    partial_path(tmp_path / "c.npz").mkdir()  # a directory where the partial file goes
    with pytest.raises(OSError):
        log.checkpoint(tmp_path / "c.npz")
    assert len(log) == 120 and len(log._cols["t_s"]) == 120
    assert log.checkpoint(tmp_path / "d.npz") == 120
    plain = RunLog()
    _fill(plain, 120, seed=2)
    _same(log.arrays(), plain.arrays())


def test_append_takes_every_kind_of_value_and_fills_the_missing_with_nan():
    """Floats, float64 arrays (copied: a later write into the row's array changes nothing),
    ints, bools, numpy scalars and lists; a key missing from a row is NaN there, a key that
    first appears late is NaN before; a shape change is refused."""
    log = RunLog({})
    a = np.array([1.0, 2.0])
    log.append({"x": 1.5, "v": a, "i": 3, "b": True, "s": np.float64(2.5), "l": [1, 2]})
    a[0] = 99.0
    log.append({"x": 2.5, "v": np.array([3.0, 4.0]), "i": 4, "b": False, "s": np.float64(3.5), "l": [3, 4]})
    log.append({"v": np.array([5.0, 6.0]), "late": np.array([[1.0, 2.0], [3.0, 4.0]])})
    d = log.arrays()
    assert np.array_equal(d["x"], [1.5, 2.5, np.nan], equal_nan=True)
    assert np.array_equal(d["v"], [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    assert np.array_equal(d["i"], [3.0, 4.0, np.nan], equal_nan=True)
    assert np.array_equal(d["b"], [1.0, 0.0, np.nan], equal_nan=True)
    assert np.array_equal(d["s"], [2.5, 3.5, np.nan], equal_nan=True)
    assert np.array_equal(d["l"], [[1, 2], [3, 4], [np.nan, np.nan]], equal_nan=True)
    assert d["late"].shape == (3, 2, 2) and np.isnan(d["late"][:2]).all() and d["late"][2, 1, 0] == 3.0
    with pytest.raises(ValueError, match="shape"):
        log.append({"v": np.array([1.0, 2.0, 3.0])})
    with pytest.raises(ValueError, match="shape"):
        log.append({"x": np.array([1.0, 2.0])})
