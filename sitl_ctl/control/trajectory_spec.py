"""``NAME:key=value,...``: a trajectory as a user writes it on the command line.

    circle:radius=5,speed=2        step:north=2,east=1        figure8:size=4,speed=1.5
    circle:omega=0.4,altitude=3    waypoints:file=path.csv    sticks:speed=2

``parse_trajectory(text)`` returns a ``TrajectorySpec``: the name as given, its kind (from the
registry) and the keyword arguments of the reference it builds (``make_reference`` for the
analytic kinds, ``StickParams`` for the sticks), in SI units and JSON-able, so a session's
configuration carries the whole trajectory (a waypoint file's points included) and a replay
needs no file. A plain name gives no arguments: the reference's own defaults.

The keys are short and in the units a user thinks in (metres, m/s, seconds, degrees); the
table ``KEYS`` says, for each kind, which keys it takes, in what unit, and what they mean
(``--help`` prints it). Every value is checked here, once, and an error names the key:
``TrajectorySpecError`` (a ValueError), one line.

Speeds: a circle's ``speed`` is its ground speed (omega = speed / radius); a figure-8's is
its peak ground speed, at the crossing (omega = speed / sqrt(A^2 + 4 B^2), Figure8's
docstring); a waypoint path's is the mean speed of each leg. ``omega`` (rad/s) is the
alternative to ``speed``; giving both is an error.
"""
from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from sitl_ctl.control.registry import NEEDS_RC, TRAJECTORY_ALIASES, TrajectoryKind, trajectory_kind, trajectory_names

__all__ = ["TrajectorySpec", "TrajectorySpecError", "Key", "KEYS", "parse_trajectory", "read_waypoints",
           "keys_help"]


class TrajectorySpecError(ValueError):
    """A trajectory the user wrote that cannot be flown; the message names the key."""


@dataclass(frozen=True)
class Key:
    name: str
    unit: str  # "m", "m/s", "rad/s", "s", "deg", "deg/s"; "" for a word or a path
    help: str
    check: str = "finite"  # "finite" | "positive" | "nonneg" | "nonzero" | "path" | "word"
    choices: tuple[str, ...] = ()


@dataclass(frozen=True)
class TrajectorySpec:
    name: str  # as the user typed it ("pilot" stays "pilot"; logs show what was asked)
    kind: TrajectoryKind
    kwargs: dict[str, Any] = field(default_factory=dict)  # the reference's keyword arguments, SI
    text: str = ""  # the spec as written, for messages

    def __str__(self) -> str:
        return self.text or self.name


_ALT = Key("altitude", "m", "height of the path (up); fly and replay start it where the vehicle is at engage")
_YAW = Key("yaw", "deg", "heading, degrees from north")
_SPIN = Key("spin_up", "s", "time to reach full speed from rest", "nonneg")
_OMEGA = Key("omega", "rad/s", "angular speed instead of speed (sign = direction)", "nonzero")

KEYS: dict[TrajectoryKind, tuple[Key, ...]] = {
    TrajectoryKind.HOVER: (
        Key("north", "m", "point held"), Key("east", "m", "point held"), _ALT, _YAW),
    TrajectoryKind.STEP: (
        Key("north", "m", "the move (default 1 m north when none of north, east, up is given)"),
        Key("east", "m", "the move"), Key("up", "m", "the move"), _ALT,
        Key("start", "s", "when the move starts"), Key("duration", "s", "how long it takes", "positive")),
    TrajectoryKind.CIRCLE: (
        Key("radius", "m", "", "positive"),
        Key("speed", "m/s", "ground speed (sign = direction; default omega 0.5 rad/s)", "nonzero"),
        _OMEGA, _ALT, _SPIN,
        Key("heading", "", "fixed (hold yaw) or tangent (nose along the path)", "word", ("fixed", "tangent")),
        _YAW),
    TrajectoryKind.FIGURE8: (
        Key("size", "m", "length along north, end to end (default 2)", "positive"),
        Key("width", "m", "width along east (default size / 2)", "positive"),
        Key("speed", "m/s", "peak ground speed, at the crossing (default omega 0.5 rad/s)", "nonzero"),
        _OMEGA, _ALT, _SPIN, _YAW),
    TrajectoryKind.WAYPOINTS: (
        Key("file", "", "CSV or TOML of points (below); default: a 1 m square", "path"),
        Key("speed", "m/s", "mean speed of each leg (unless the file has times)", "positive"),
        Key("min_segment", "s", "shortest leg time", "positive"),
        Key("start", "s", "when the path starts")),
    TrajectoryKind.STICKS: (
        Key("speed", "m/s", "horizontal speed at full stick (default 2; or --stick-speed)", "positive"),
        Key("yaw_rate", "deg/s", "heading rate at full yaw stick (default 45)", "nonneg"),
        Key("bandwidth", "rad/s", "smoothing of the stick's velocity command (default 4)", "positive")),
}


def _number(kind: TrajectoryKind, key: Key, text: str) -> float:
    where = f"{kind.value}: {key.name}"
    try:
        x = float(text)
    except ValueError:
        raise TrajectorySpecError(f"{where} must be a number ({key.unit}), got {text!r}") from None
    if not math.isfinite(x):
        raise TrajectorySpecError(f"{where} must be finite, got {text!r}")
    bad = {"positive": x <= 0, "nonneg": x < 0, "nonzero": x == 0}.get(key.check, False)
    if bad:
        need = {"positive": "> 0", "nonneg": ">= 0", "nonzero": "nonzero"}[key.check]
        raise TrajectorySpecError(f"{where} must be {need} {key.unit}, got {text!r}")
    return x


def _value(kind: TrajectoryKind, key: Key, text: str) -> Any:
    if key.check == "path":
        return text
    if key.check == "word":
        if text not in key.choices:
            raise TrajectorySpecError(f"{kind.value}: {key.name} must be one of {', '.join(key.choices)}, got {text!r}")
        return text
    return _number(kind, key, text)


def _one_of(kind: TrajectoryKind, v: Mapping[str, Any], a: str, b: str) -> None:
    if a in v and b in v:
        raise TrajectorySpecError(f"{kind.value}: give {a} or {b}, not both")


def _rad(deg: float) -> float:
    return math.radians(deg)


# ---- per kind: the user's values (validated) -> the reference's keyword arguments ----------


def _hover(v: Mapping[str, Any]) -> dict:
    kw: dict[str, Any] = {}
    if {"north", "east", "altitude"} & set(v):
        kw["p_ned_m"] = [v.get("north", 0.0), v.get("east", 0.0), -v.get("altitude", 1.0)]
    if "yaw" in v:
        kw["yaw_rad"] = _rad(v["yaw"])
    return kw


def _step(v: Mapping[str, Any]) -> dict:
    kw: dict[str, Any] = {}
    if {"north", "east", "up", "altitude"} & set(v):
        moved = {"north", "east", "up"} & set(v)
        dn, de, du = (v.get("north", 0.0), v.get("east", 0.0), v.get("up", 0.0)) if moved else (1.0, 0.0, 0.0)
        down0 = -v.get("altitude", 1.0)
        kw["start_ned_m"] = [0.0, 0.0, down0]
        kw["end_ned_m"] = [dn, de, down0 - du]
    if "start" in v:
        kw["t_start_s"] = v["start"]
    if "duration" in v:
        kw["duration_s"] = v["duration"]
    return kw


def _circle(v: Mapping[str, Any]) -> dict:
    _one_of(TrajectoryKind.CIRCLE, v, "speed", "omega")
    kw: dict[str, Any] = {}
    radius = v.get("radius")
    if radius is not None:
        kw["radius_m"] = radius
    if "speed" in v:
        kw["omega_rad_s"] = v["speed"] / (radius if radius is not None else _default("Circle", "radius_m"))
    if "omega" in v:
        kw["omega_rad_s"] = v["omega"]
    for key, arg in (("altitude", "altitude_m"), ("spin_up", "spin_up_s"), ("heading", "heading")):
        if key in v:
            kw[arg] = v[key]
    if "yaw" in v:
        kw["yaw_rad"] = _rad(v["yaw"])
    return kw


def _figure8(v: Mapping[str, Any]) -> dict:
    _one_of(TrajectoryKind.FIGURE8, v, "speed", "omega")
    kw: dict[str, Any] = {}
    a = v["size"] / 2.0 if "size" in v else _default("Figure8", "amp_x_m")
    b = v["width"] / 2.0 if "width" in v else (a / 2.0 if "size" in v else _default("Figure8", "amp_y_m"))
    if "size" in v:
        kw["amp_x_m"] = a
    if "size" in v or "width" in v:
        kw["amp_y_m"] = b
    if "speed" in v:
        kw["omega_rad_s"] = v["speed"] / math.sqrt(a * a + 4.0 * b * b)  # peak speed at the crossing
    if "omega" in v:
        kw["omega_rad_s"] = v["omega"]
    for key, arg in (("altitude", "altitude_m"), ("spin_up", "spin_up_s")):
        if key in v:
            kw[arg] = v[key]
    if "yaw" in v:
        kw["yaw_rad"] = _rad(v["yaw"])
    return kw


def _waypoints(v: Mapping[str, Any]) -> dict:
    kw: dict[str, Any] = {}
    if "file" in v:
        kw.update(read_waypoints(v["file"]))
        if "durations_s" in kw and "speed" in v:
            raise TrajectorySpecError(f"waypoints: speed and the file's time column: give one of them ({v['file']})")
    for key, arg in (("speed", "speed_m_s"), ("min_segment", "min_segment_s"), ("start", "t_start_s")):
        if key in v:
            kw[arg] = v[key]
    return kw


def _sticks(v: Mapping[str, Any]) -> dict:
    names = {"speed": "max_speed_m_s", "yaw_rate": "max_yaw_rate_deg_s", "bandwidth": "bandwidth_rad_s"}
    kw = {names[k]: x for k, x in v.items()}
    if kw.get("bandwidth_rad_s", 0.0) > 50.0:  # StickParams' own bound, said with the user's key
        raise TrajectorySpecError("sticks: bandwidth must be <= 50 rad/s (above that it is no smoothing)")
    return kw


_BUILD: dict[TrajectoryKind, Callable[[Mapping[str, Any]], dict]] = {
    TrajectoryKind.HOVER: _hover,
    TrajectoryKind.STEP: _step,
    TrajectoryKind.CIRCLE: _circle,
    TrajectoryKind.FIGURE8: _figure8,
    TrajectoryKind.WAYPOINTS: _waypoints,
    TrajectoryKind.STICKS: _sticks,
}


def _default(cls_name: str, arg: str) -> float:
    """A reference constructor's default (so a spec that omits a key keeps the reference's)."""
    import inspect

    from sitl_ctl.control import reference

    return float(inspect.signature(getattr(reference, cls_name)).parameters[arg].default)


def parse_trajectory(text: str, *, rc: bool = True) -> TrajectorySpec:
    """``NAME`` or ``NAME:key=value,...`` -> TrajectorySpec; TrajectorySpecError naming the key.

    ``rc=False`` refuses the kinds that need the pilot's sticks (an offline simulation).
    """
    text = str(text).strip()
    name, sep, rest = text.partition(":")
    name = name.strip()
    try:
        kind = trajectory_kind(name)
    except ValueError as exc:
        raise TrajectorySpecError(str(exc)) from None
    if not rc and kind in NEEDS_RC:
        raise TrajectorySpecError(f"{name!r} needs the pilot's RC sticks; choose one of "
                                  f"{', '.join(trajectory_names(rc=False))}")
    if not sep:
        return TrajectorySpec(name, kind, {}, text)
    if not rest.strip():
        raise TrajectorySpecError(f"{name}: nothing after ':'; write {name}:key=value,... or just {name}")
    table = {k.name: k for k in KEYS[kind]}
    values: dict[str, Any] = {}
    for item in rest.split(","):
        key, eq, val = (s.strip() for s in item.partition("="))
        if not eq or not key:
            raise TrajectorySpecError(f"{name}: {item.strip()!r} is not key=value")
        if key not in table:
            raise TrajectorySpecError(f"{name}: unknown key {key!r} (known: {', '.join(table)})")
        if key in values:
            raise TrajectorySpecError(f"{name}: {key} given twice")
        if not val:
            raise TrajectorySpecError(f"{name}: {key} has no value")
        values[key] = _value(kind, table[key], val)
    return TrajectorySpec(name, kind, _BUILD[kind](values), text)


# ---- waypoint files ------------------------------------------------------------------------

_COLUMNS = ("north", "east", "altitude", "down", "yaw", "time")  # m, m, m (up), m (down), deg, s


def read_waypoints(path: str | Path) -> dict[str, Any]:
    """Waypoints from a CSV or TOML file -> Waypoints keyword arguments (NED metres, radians, s).

    CSV: a header row naming the columns (north, east, altitude or down, and optionally yaw in
    degrees and time: arrival in seconds from the path's start, the first 0), one waypoint per
    row; a file of bare three-number rows reads as north, east, altitude. ``#`` starts a comment.
    TOML: ``[[waypoint]]`` tables with the same keys. At least two waypoints.
    """
    p = Path(path)
    where = f"waypoints: file {str(path)!r}"
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise TrajectorySpecError(f"{where}: cannot read it ({exc.strerror or exc})") from None
    if p.suffix.lower() == ".toml":
        try:
            doc = tomllib.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise TrajectorySpecError(f"{where}: not valid TOML ({exc})") from None
        extra = sorted(set(doc) - {"waypoint"})
        if extra:
            raise TrajectorySpecError(f"{where}: unknown key(s) {', '.join(map(repr, extra))} (known: waypoint)")
        rows = doc.get("waypoint", [])
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise TrajectorySpecError(f"{where}: waypoints are [[waypoint]] tables")
        cols = list(rows[0]) if rows else ["north", "east", "altitude"]
        table = [[r.get(c) for c in cols] for r in rows]
        for i, r in enumerate(rows, 1):
            if set(r) != set(cols):
                raise TrajectorySpecError(f"{where}: waypoint {i} has keys {sorted(r)}, the first has {sorted(cols)}")
        label = "waypoint"
    else:
        try:
            lines = [ln.split("#", 1)[0].strip() for ln in raw.decode("utf-8").splitlines()]
        except UnicodeDecodeError:
            raise TrajectorySpecError(f"{where}: not a text file") from None
        rows = [r for r in csv.reader(ln for ln in lines if ln)]
        rows = [[c.strip() for c in r] for r in rows]
        if rows and all(_is_number(c) for c in rows[0]):
            cols = ["north", "east", "altitude"]
            if len(rows[0]) != 3:
                raise TrajectorySpecError(f"{where}: with no header row each row is north,east,altitude "
                                          f"(3 numbers), the first has {len(rows[0])}")
        else:
            cols, rows = (rows[0], rows[1:]) if rows else (["north", "east", "altitude"], [])
        table = rows
        label = "row"
    unknown = [c for c in cols if c not in _COLUMNS]
    if unknown:
        raise TrajectorySpecError(f"{where}: unknown column(s) {', '.join(map(repr, unknown))} "
                                  f"(known: {', '.join(_COLUMNS)})")
    if len(set(cols)) != len(cols):
        raise TrajectorySpecError(f"{where}: a column is named twice ({', '.join(cols)})")
    if "north" not in cols or "east" not in cols or ("altitude" in cols) == ("down" in cols):
        raise TrajectorySpecError(f"{where}: needs north, east and one of altitude or down (has {', '.join(cols)})")
    if len(table) < 2:
        raise TrajectorySpecError(f"{where}: needs at least 2 waypoints, has {len(table)}")
    values: dict[str, list[float]] = {c: [] for c in cols}
    for i, row in enumerate(table, 1):
        if len(row) != len(cols):
            raise TrajectorySpecError(f"{where}: {label} {i} has {len(row)} values, expected {len(cols)}")
        for c, cell in zip(cols, row):
            x = _cell_number(cell)
            if x is None:
                raise TrajectorySpecError(f"{where}: {label} {i}: {c} must be a finite number, got {cell!r}")
            values[c].append(x)
    down = values["down"] if "down" in values else [-a for a in values["altitude"]]
    kw: dict[str, Any] = {"points_ned_m": [[n, e, d] for n, e, d in zip(values["north"], values["east"], down)]}
    if "yaw" in values:
        kw["yaws_rad"] = [_rad(y) for y in values["yaw"]]
    if "time" in values:
        t = values["time"]
        if t[0] != 0.0:
            raise TrajectorySpecError(f"{where}: time is the arrival from the path's start: the first must be 0, got {t[0]:g}")
        durations = [b - a for a, b in zip(t, t[1:])]
        if any(d <= 0 for d in durations):
            raise TrajectorySpecError(f"{where}: time must increase from one waypoint to the next")
        kw["durations_s"] = durations
    return kw


def _is_number(text: str) -> bool:
    return _cell_number(text) is not None


def _cell_number(cell: Any) -> float | None:
    if isinstance(cell, bool):
        return None
    try:
        x = float(cell)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def keys_help(rc: bool = True) -> str:
    """The trajectories and their keys with units, for a command's --help epilog."""
    lines = ["\b", "Trajectories: --trajectory NAME or NAME:key=value,... with the keys (units):"]
    for kind, keys in KEYS.items():
        if not rc and kind in NEEDS_RC:
            continue
        names = " | ".join([kind.value] + [a for a, k in TRAJECTORY_ALIASES.items() if k is kind])
        parts = ", ".join(f"{k.name} ({k.unit})" if k.unit else k.name for k in keys)
        lines.append(f"  {names}: {parts}")
    notes = ("circle: speed is the ground speed, or give omega; a negative one turns the other way; "
             "heading=fixed|tangent. figure8: size is its length along north, end to end (default 2 m), "
             "width across (default size / 2), speed its peak speed at the crossing. step: north, east, "
             "up are the move (default 1 m north). yaw is in degrees from north. A waypoints file is a "
             "CSV with a header row of north, east, altitude (or down), optionally yaw (deg) and time "
             "(s, arrival from the start, the first 0), or TOML [[waypoint]] tables with those keys.")
    if rc:
        notes += " sticks: speed is the horizontal speed at full stick."
    return "\n".join(lines) + "\n\n" + notes
