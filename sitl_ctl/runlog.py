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

A long-running writer (a flight) also calls ``checkpoint`` about once a second: the rows since
the last one are appended to ``<log>.partial`` as one raw float64 block behind a small JSON
header (no compression, no rewrite of what is already there, so its cost does not grow with
the flight). If the process dies before the final ``save`` (SIGKILL, power), ``load`` reads
the partial file instead: at most the last second is lost.
"""
from __future__ import annotations

import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np


class RunLog:
    def __init__(self, meta: Mapping[str, Any] | None = None) -> None:
        self.meta: dict[str, Any] = dict(meta or {})
        self._cols: dict[str, list] = {}
        self._shapes: dict[str, tuple[int, ...]] = {}
        self._n = 0
        self._checkpointed = 0  # rows already in the partial file

    def __len__(self) -> int:
        return self._n

    def append(self, row: Mapping[str, Any]) -> None:
        """Add one tick. Values are scalars or arrays of a fixed shape per key."""
        for key, value in row.items():
            arr = np.asarray(value, dtype=float)
            col = self._cols.get(key)
            if col is None:
                self._shapes[key] = arr.shape
                col = self._cols[key] = [np.full(arr.shape, np.nan)] * self._n
            elif arr.shape != self._shapes[key]:
                raise ValueError(f"run log key {key!r}: shape {arr.shape} != {self._shapes[key]}")
            col.append(arr.copy() if arr.ndim else float(arr))
        self._n += 1
        for key, col in self._cols.items():
            if len(col) < self._n:
                col.append(np.full(self._shapes[key], np.nan) if self._shapes[key] else np.nan)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for key, col in self._cols.items():
            shape = self._shapes[key]
            out[key] = np.array(col, dtype=float).reshape((len(col),) + shape) if col else np.zeros((0,) + shape)
        return out

    def checkpoint(self, path: str | Path) -> int:
        """Append the rows since the last checkpoint to ``partial_path(path)``; returns how
        many. Each block: 8-byte little-endian header length, the JSON header (meta, keys and
        shapes, rows), then rows x width float64 (C order, keys in header order)."""
        a, b = self._checkpointed, self._n
        if b <= a:
            return 0
        keys = list(self._cols)
        blocks = []
        for k in keys:
            shape = self._shapes[k]
            blocks.append(np.asarray(self._cols[k][a:b], dtype=float).reshape(b - a, -1 if shape else 1))
        header = json.dumps({"meta": self.meta, "keys": [[k, list(self._shapes[k])] for k in keys], "rows": b - a},
                            default=str).encode()
        with open(partial_path(path), "ab") as fh:
            fh.write(struct.pack("<Q", len(header)) + header + np.hstack(blocks).tobytes())
        self._checkpointed = b
        return b - a

    def save(self, path: str | Path) -> Path:
        """Write atomically (temp file + rename): a reader never sees half a log. The partial
        file of ``checkpoint``, if any, is removed once the whole log is safely written."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = self.arrays()
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp.npz")
        os.close(fd)
        try:
            np.savez_compressed(tmp, meta=np.array(json.dumps(self.meta, default=str)), **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        partial_path(path).unlink(missing_ok=True)
        return path


def partial_path(path: str | Path) -> Path:
    """Where ``checkpoint`` appends: ``controller.npz`` -> ``controller.npz.partial``."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def _load_partial(part: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The rows of a partial file (a torn last block is dropped), keys that appear late
    filled with NaN before they appear, as ``RunLog`` does."""
    buf = part.read_bytes()
    pieces: list[tuple[int, dict[str, np.ndarray]]] = []
    shapes: dict[str, tuple[int, ...]] = {}
    meta: dict[str, Any] = {}
    i = 0
    while i + 8 <= len(buf):
        (hlen,) = struct.unpack_from("<Q", buf, i)
        if i + 8 + hlen > len(buf):
            break
        try:
            head = json.loads(buf[i + 8:i + 8 + hlen])
            rows = int(head["rows"])
            keys = [(k, tuple(sh)) for k, sh in head["keys"]]
        except (ValueError, KeyError, TypeError):
            break
        width = sum(int(np.prod(sh)) if sh else 1 for _k, sh in keys)
        start, end = i + 8 + hlen, i + 8 + hlen + rows * width * 8
        if end > len(buf):
            break  # torn by the kill: everything before it stands
        mat = np.frombuffer(buf[start:end], dtype="<f8").reshape(rows, width)
        cols, c = {}, 0
        for k, sh in keys:
            w = int(np.prod(sh)) if sh else 1
            cols[k] = mat[:, c:c + w].reshape((rows,) + sh) if sh else mat[:, c].copy()
            shapes[k] = sh
            c += w
        pieces.append((rows, cols))
        meta = head.get("meta", {})
        i = end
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
