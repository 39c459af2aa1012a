"""Where a command's output goes: paths checked before any work (a flight or a long
simulation must not end in a traceback because its --json, --plot or --save target cannot be
written), JSON made of plain values, and ``--json -`` meaning stdout in every command."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click
import numpy as np


class BadInput(click.ClickException):
    """Input found wrong before any work started (exit status 2, as click's usage errors)."""

    exit_code = 2


def check_file(path: str | Path | None, option: str) -> None:
    """A file we will write at the end (``-`` is stdout) can be written: tried now, by
    making its folder and opening it for appending (a file this creates is removed again)."""
    if path is None or str(path) == "-":
        return
    p = Path(path)
    if p.is_dir():
        raise BadInput(f"{option}: {p} is a folder, not a file")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        existed = p.exists()
        with open(p, "a"):
            pass
        if not existed:
            p.unlink()
    except (OSError, ValueError) as exc:
        raise BadInput(f"{option}: cannot write {p}: {getattr(exc, 'strerror', None) or exc}") from None


def check_dir(path: str | Path | None, option: str) -> None:
    """A folder we will write into can be: made now if it is not there, and a file written in it."""
    if path is None:
        return
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise BadInput(f"{option}: {p} exists and is not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".sitl-ctl-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except (OSError, ValueError) as exc:
        raise BadInput(f"{option}: cannot write into {p}: {getattr(exc, 'strerror', None) or exc}") from None


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON values: numpy scalars and arrays to numbers and lists, non-finite
    numbers to null (JSON has no NaN), keys to strings; keys starting with "_" are private
    (in-memory results such as a run log) and left out; anything else as its str()."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (str, int, bool)) or x is None:
        return x
    return str(x)


class Report:
    """Where a command's words and its JSON go. ``--json -`` means stdout in every command:
    the JSON is then stdout's alone and the human-readable lines go to stderr."""

    def __init__(self, json_path: str | Path | None):
        self.json_path = None if json_path is None else str(json_path)
        self.json_to_stdout = self.json_path == "-"

    def echo(self, text: str = "") -> None:
        click.echo(text, err=self.json_to_stdout)

    def write_json(self, text: str) -> None:
        """``text`` (a JSON document) to stdout or the file; says where it went."""
        if self.json_path is None:
            return
        if self.json_to_stdout:
            click.echo(text)
            return
        p = Path(self.json_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text + "\n")
        click.echo(f"wrote {p}", err=True)
