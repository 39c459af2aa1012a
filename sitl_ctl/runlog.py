"""One log format for every world: offline simulation, live flight, tlog replay.

A run log is a set of named float64 arrays sharing the first axis (one row per controller
tick), plus a JSON metadata string. It saves to ``.npz`` and loads back; ``sitl-ctl plot``
reads it, the metrics read it, the replay compares against it.

Standard keys (all optional except ``t_s``; units and frames in the names):

    t_s                 tick time (s)
    p_ned_m v_ned_m_s   position / velocity used by the controller (estimate in flight)
    q omega_rad_s       attitude (scalar first) / body rates used by the controller
    a_ned_m_s2          translational acceleration (truth in sim; estimate if any)
    euler_rad           roll, pitch, yaw of q (2.29)
    true_p_ned_m ...    truth (``true_`` prefix) when the world knows it (simulation)
    p_d v_d a_d         reference P_d, V_d, V_d'
    q_d mu_d_m_s2       desired attitude (App. C), virtual acceleration
    thrust_n torque_nm  commanded thrust and torque
    omega_cmd_rad_s     commanded body rates (omega_alpha)
    pwm_us              motor commands (4, ArduCopter QUAD/X order: FR, BL, FL, BR)
    saturated           1.0 where the mixer saturated on that tick
    ctl.<name>          controller internals, thesis names: ctl.I_hat, ctl.delta_hat,
                        ctl.rho_hat (NN weights), ctl.V (Lyapunov), ctl.e1, ctl.q_e ...
    est.<name>          estimator internals: est.gyro_bias_rad_s, est.attitude_err_deg ...
    loop.<name>         runtime timing: loop.period_s, loop.jitter_s, loop.latency_s ...

Rows are appended as dicts; a key absent on some ticks is NaN there, so a crash mid-run
still leaves rectangular arrays (``save`` is safe to call at any time).

A long-running writer (a flight) also calls ``checkpoint`` every quarter second: the rows since
the last one are appended to ``<log>.partial`` as one raw float64 block behind a small JSON
header (no compression, no rewrite of what is already there, so its cost does not grow with
the flight). If the process dies before the final ``save`` (SIGKILL, power), ``load`` reads
the partial file instead: at most the last quarter second is lost.

The checkpointed rows then leave memory, so a flight's memory stays flat however long it
flies: the partial file is the store of every row but the last quarter second's. ``arrays`` and
``save`` read them back from it (``save`` a few columns at a time, so the final save does not
need the whole log in memory either), and ``save`` writes the same ``.npz`` as without
checkpoints. After such a save the log is read back from the saved file (``arrays(keys)``
loads only those keys); it takes no more rows.
"""
from __future__ import annotations

import itertools
import json
import os
import struct
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np


_F64 = np.dtype(np.float64)


class RunLog:
    def __init__(self, meta: Mapping[str, Any] | None = None) -> None:
        self.meta: dict[str, Any] = dict(meta or {})
        self._cols: dict[str, list] = {}
        self._shapes: dict[str, tuple[int, ...]] = {}
        self._n = 0
        self._checkpointed = 0  # rows already in the partial file (no longer in _cols)
        self._spill: Path | None = None  # the partial file, once a checkpoint wrote to it
        self._spill_offset = 0  # where this log's first block starts in it
        self._saved: Path | None = None  # the saved file, once a checkpointed log is saved

    def __len__(self) -> int:
        return self._n

    def append(self, row: Mapping[str, Any]) -> None:
        """Add one tick. Values are scalars or arrays of a fixed shape per key."""
        if self._saved is not None:
            raise RuntimeError(f"run log already saved to {self._saved} after checkpoints: it takes no more rows")
        cols, shapes = self._cols, self._shapes
        for key, value in row.items():
            col = cols.get(key)
            if col is not None:  # the common cases first: a float, a float64 array of the key's shape
                t = type(value)
                if t is float and shapes[key] == ():
                    col.append(value)
                    continue
                if t is np.ndarray and value.dtype == _F64 and value.shape == shapes[key] and value.ndim:
                    col.append(value.copy())
                    continue
            arr = np.asarray(value, dtype=float)
            if col is None:
                shapes[key] = arr.shape
                col = cols[key] = [np.full(arr.shape, np.nan)] * (self._n - self._checkpointed)
            elif arr.shape != shapes[key]:
                raise ValueError(f"run log key {key!r}: shape {arr.shape} != {shapes[key]}")
            col.append(arr.copy() if arr.ndim else float(arr))
        self._n += 1
        if len(row) < len(cols):  # a key this row lacks: NaN in its column
            held = self._n - self._checkpointed  # rows in memory
            for key, col in cols.items():
                if len(col) < held:
                    col.append(np.full(shapes[key], np.nan) if shapes[key] else np.nan)

    def arrays(self, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Every column (or only ``keys``, those the log has), one row per tick."""
        if self._saved is not None:
            with np.load(self._saved, allow_pickle=False) as data:
                names = [k for k in data.files if k != "meta"]
                return {k: data[k] for k in (names if keys is None else [k for k in keys if k in names])}
        want = list(self._cols) if keys is None else [k for k in keys if k in self._cols]
        if self._spill is not None:
            return self._assemble(want)
        out = {}
        for key in want:
            col, shape = self._cols[key], self._shapes[key]
            out[key] = np.array(col, dtype=float).reshape((len(col),) + shape) if col else np.zeros((0,) + shape)
        return out

    def _assemble(self, keys: list[str]) -> dict[str, np.ndarray]:
        """``keys`` over all rows: the checkpointed ones from the partial file, then the rest."""
        out = {k: np.full((self._n,) + self._shapes[k], np.nan) for k in keys}
        r = 0
        with open(self._spill, "rb") as fh:
            fh.seek(self._spill_offset)
            for _meta, bkeys, mat in _blocks(fh):
                rows, c = mat.shape[0], 0
                for k, sh in bkeys:
                    w = int(np.prod(sh)) if sh else 1
                    if k in out:
                        out[k][r:r + rows] = mat[:, c:c + w].reshape((rows,) + sh) if sh else mat[:, c]
                    c += w
                r += rows
        if r != self._checkpointed:
            raise OSError(f"{self._spill}: holds {r} of the {self._checkpointed} checkpointed rows (damaged?)")
        for k in keys:
            col = self._cols[k]
            if col:
                out[k][r:] = np.array(col, dtype=float).reshape((len(col),) + self._shapes[k])
        return out

    def checkpoint(self, path: str | Path) -> int:
        """Append the rows since the last checkpoint to ``partial_path(path)``; returns how
        many. Each block: 8-byte little-endian header length, the JSON header (meta, keys and
        shapes, rows), then rows x width float64 (C order, keys in header order)."""
        if self._saved is not None:
            raise RuntimeError(f"run log already saved to {self._saved} after checkpoints")
        part = partial_path(path)
        if self._spill is not None and part != self._spill:
            raise ValueError(f"run log checkpoints go to {self._spill}, not {part}")
        a, b = self._checkpointed, self._n
        if b <= a:
            return 0
        keys = list(self._cols)
        blocks = []
        for k in keys:
            shape = self._shapes[k]
            blocks.append(np.asarray(self._cols[k], dtype=float).reshape(b - a, -1 if shape else 1))
        header = json.dumps({"meta": self.meta, "keys": [[k, list(self._shapes[k])] for k in keys], "rows": b - a},
                            default=str).encode()
        with open(part, "ab") as fh:
            start = fh.tell()
            try:
                fh.write(struct.pack("<Q", len(header)) + header + np.hstack(blocks).tobytes())
                fh.flush()
            except BaseException:
                fh.truncate(start)  # no torn block in the middle: the next checkpoint writes these rows again
                raise
        if self._spill is None:
            self._spill, self._spill_offset = part, start
        for k in keys:
            self._cols[k] = []  # in the partial file now
        self._checkpointed = b
        return b - a

    def save(self, path: str | Path) -> Path:
        """Write atomically (temp file + rename): a reader never sees half a log. The partial
        file of ``checkpoint``, if any, is removed once the whole log is safely written."""
        path = Path(path)
        if self._saved is not None:
            raise RuntimeError(f"run log already saved to {self._saved} after checkpoints")
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp.npz")
        os.close(fd)
        try:
            if self._spill is None:
                np.savez_compressed(tmp, meta=np.array(json.dumps(self.meta, default=str)), **self.arrays())
            else:
                self._save_spilled(tmp)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        partial_path(path).unlink(missing_ok=True)
        if self._spill is not None:
            self._spill, self._saved = None, path
            self._cols = {k: [] for k in self._cols}
        return path

    def _save_spilled(self, tmp: str, group_bytes: int = 32 << 20) -> None:
        """What ``np.savez_compressed`` writes (same members, order, dtypes), assembled a
        group of columns of at most ``group_bytes`` at a time."""
        from numpy.lib import format as npy_format

        groups: list[list[str]] = [[]]
        size = 0
        for k in self._cols:
            kb = self._n * 8 * (int(np.prod(self._shapes[k])) if self._shapes[k] else 1)
            if groups[-1] and size + kb > group_bytes:
                groups.append([])
                size = 0
            groups[-1].append(k)
            size += kb
        with zipfile.ZipFile(tmp, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
            meta = {"meta": np.array(json.dumps(self.meta, default=str))}
            for arrays in itertools.chain([meta], (self._assemble(g) for g in groups if g)):
                for k, val in arrays.items():
                    with zf.open(k + ".npy", "w", force_zip64=True) as fid:
                        npy_format.write_array(fid, np.asanyarray(val), allow_pickle=False)
                del arrays


def partial_path(path: str | Path) -> Path:
    """Where ``checkpoint`` appends: ``controller.npz`` -> ``controller.npz.partial``."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def _blocks(fh) -> Iterator[tuple[dict[str, Any], list[tuple[str, tuple[int, ...]]], np.ndarray]]:
    """(meta, keys and shapes, rows x width matrix) of each whole block of a partial file
    from the current position; stops at a torn or damaged block."""
    while True:
        raw = fh.read(8)
        if len(raw) < 8:
            return
        (hlen,) = struct.unpack("<Q", raw)
        hbytes = fh.read(hlen)
        if len(hbytes) < hlen:
            return
        try:
            head = json.loads(hbytes)
            rows = int(head["rows"])
            keys = [(k, tuple(sh)) for k, sh in head["keys"]]
        except (ValueError, KeyError, TypeError):
            return
        width = sum(int(np.prod(sh)) if sh else 1 for _k, sh in keys)
        body = fh.read(rows * width * 8)
        if len(body) < rows * width * 8:
            return  # torn by the kill: everything before it stands
        yield head.get("meta", {}), keys, np.frombuffer(body, dtype="<f8").reshape(rows, width)


def _load_partial(part: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The rows of a partial file (a torn last block is dropped), keys that appear late
    filled with NaN before they appear, as ``RunLog`` does."""
    pieces: list[tuple[int, dict[str, np.ndarray]]] = []
    shapes: dict[str, tuple[int, ...]] = {}
    meta: dict[str, Any] = {}
    with open(part, "rb") as fh:
        for meta, keys, mat in _blocks(fh):
            rows = mat.shape[0]
            cols, c = {}, 0
            for k, sh in keys:
                w = int(np.prod(sh)) if sh else 1
                cols[k] = mat[:, c:c + w].reshape((rows,) + sh) if sh else mat[:, c].copy()
                shapes[k] = sh
                c += w
            pieces.append((rows, cols))
    arrays = {}
    for k, sh in shapes.items():
        arrays[k] = np.concatenate([cols[k] if k in cols else np.full((n,) + sh, np.nan) for n, cols in pieces]
                                   ) if pieces else np.zeros((0,) + sh)
    meta = dict(meta, partial=True)
    return arrays, meta


def load(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, meta) of a saved run log; of its checkpoints (``meta["partial"]`` True) when
    the writer died before saving it."""
    path = Path(path)
    if not path.exists() and partial_path(path).exists():
        return _load_partial(partial_path(path))
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "meta"}
        meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
    return arrays, meta
