"""Parameters are data: TOML files loaded into frozen, validated dataclasses.

``load(cls, path_or_mapping)`` fills a frozen dataclass from a TOML table. Unknown keys are
an error naming the key (like python-control's ``set_defaults``); missing keys take the
dataclass default; sequence fields become tuples; every field is checked by the class's
own ``__post_init__``. Nested dataclass fields load from sub-tables.
"""
from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


class ParamError(ValueError):
    """A parameter file or table is wrong; the message names the key and the source."""


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):  # X | None: None, or an X
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        if len(args) == 1:
            return _coerce(value, args[0], where)
        return value
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise ParamError(f"{where}: expected a table, got {type(value).__name__}")
        return from_mapping(hint, value, where)
    if origin is tuple or hint is tuple:
        if isinstance(value, (int, float)):
            raise ParamError(f"{where}: expected a list, got a number")
        return tuple(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v for v in value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ParamError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ParamError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: type[T], table: Mapping[str, Any], source: str = "<table>") -> T:
    """Build ``cls`` from ``table``; unknown keys raise ParamError naming them."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ParamError(
            f"{source}: unrecognized key{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(k) for k in unknown)} for {cls.__name__} "
            f"(known: {', '.join(sorted(fields))})"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {k: _coerce(v, hints.get(k, Any), f"{source}: {k}") for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ParamError:
        raise
    except (TypeError, ValueError) as exc:
        raise ParamError(f"{source}: {exc}") from exc


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ParamError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ParamError(f"{p}: is a folder, not a TOML file") from None
    except OSError as exc:
        raise ParamError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ParamError(f"{p}: not valid TOML: {exc}") from None


def packaged_data():
    """``sitl_ctl/data`` (vehicle files, gain presets): the folder beside this module when the
    package is on disk, else importlib.resources' view of it (a zipped install). The folder
    is tried first because importing importlib.resources costs a command ~15 ms."""
    folder = Path(__file__).resolve().parent / "data"
    if folder.is_dir():
        return folder
    from importlib import resources

    return resources.files("sitl_ctl") / "data"


def read_packaged_toml(relpath: str) -> dict[str, Any]:
    """A TOML file shipped in ``sitl_ctl/data`` (vehicle files, gain presets)."""
    ref = packaged_data() / relpath
    try:
        return tomllib.loads(ref.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParamError(f"no packaged parameter file {relpath!r}") from None


def load(cls: type[T], source: str | Path | Mapping[str, Any], table: str | None = None) -> T:
    """Load ``cls`` from a TOML path, or a mapping; ``table`` selects a sub-table."""
    if isinstance(source, Mapping):
        data, name = source, "<table>"
    else:
        data, name = read_toml(source), str(source)
    if table is not None:
        if table not in data:
            raise ParamError(f"{name}: no table [{table}]")
        data, name = data[table], f"{name} [{table}]"
    return from_mapping(cls, data, name)


def require(cond: bool, message: str) -> None:
    """Validation helper for ``__post_init__``: raise ParamError (never ``assert``)."""
    if not cond:
        raise ParamError(message)
