"""``--trajectory NAME:key=value,...``: the parser, waypoint files, and the same option in
``fly``, ``simulate`` and ``replay`` (with the registry's choice lists)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl.cli import main
from sitl_ctl.control.reference import make_reference
from sitl_ctl.control.registry import (ControllerKind, TrajectoryKind, controller_names, trajectory_kind,
                                       trajectory_names)
from sitl_ctl.control.trajectory_spec import KEYS, TrajectorySpecError, parse_trajectory, read_waypoints


def ref_of(text):
    spec = parse_trajectory(text)
    return make_reference(spec.kind.value, **spec.kwargs)


def speeds(ref, t0, t1, n=4001):
    return np.array([np.hypot(*ref.sample(t).v[:2]) for t in np.linspace(t0, t1, n)])


# ---------------------------------------------------------------------------------------
# The registry: one list of names
# ---------------------------------------------------------------------------------------


def test_registry_names_cover_every_kind_and_alias():
    assert controller_names() == tuple(k.value for k in ControllerKind)
    assert set(trajectory_names()) == {k.value for k in TrajectoryKind} | {"pilot"}
    assert "sticks" not in trajectory_names(rc=False) and "pilot" not in trajectory_names(rc=False)
    assert trajectory_kind("pilot") is TrajectoryKind.STICKS is trajectory_kind("sticks")
    assert set(KEYS) == set(TrajectoryKind)  # every kind documents its keys
    for name in trajectory_names(rc=False):  # every offline name builds a reference
        assert make_reference(name).kind == name
    with pytest.raises(ValueError, match="choose one of hover, step"):
        trajectory_kind("spiral")


# ---------------------------------------------------------------------------------------
# Good input: each key does what its help says
# ---------------------------------------------------------------------------------------


def test_plain_name_gives_the_references_own_defaults():
    for name in trajectory_names():
        spec = parse_trajectory(name)
        assert spec.name == name and spec.kwargs == {}
    a, b = ref_of("circle"), make_reference("circle")
    for t in (0.0, 1.3, 7.9):
        assert np.array_equal(a.sample(t).p, b.sample(t).p) and np.array_equal(a.sample(t).s, b.sample(t).s)


def test_circle_radius_speed_altitude():
    c = ref_of("circle:radius=5,speed=2,altitude=3")
    assert c.radius_m == 5.0 and c.omega_rad_s == pytest.approx(0.4) and c.center_ned_m[2] == -3.0
    v = speeds(c, c.spin_up_s + 0.1, c.spin_up_s + 10.0)
    assert np.allclose(v, 2.0, atol=1e-9)  # ground speed after the spin-up
    d = np.array([np.hypot(*(c.sample(t).p[:2] - c.center_ned_m[:2])) for t in (3.0, 6.0, 9.0)])
    assert np.allclose(d, 5.0)
    assert ref_of("circle:speed=-1").omega_rad_s == pytest.approx(-1.0)  # default radius 1 m, reversed
    assert ref_of("circle:omega=0.3,radius=2").omega_rad_s == 0.3
    assert ref_of("circle:altitude=3").radius_m == make_reference("circle").radius_m
    t = ref_of("circle:heading=tangent,spin_up=0,yaw=90")
    assert t.heading == "tangent" and t.spin_up_s == 0.0 and t.yaw_rad == pytest.approx(math.pi / 2)


def test_figure8_size_and_peak_speed():
    f = ref_of("figure8:size=4,speed=1.5")
    assert f.amp_x_m == 2.0 and f.amp_y_m == 1.0  # width defaults to size / 2
    lap = 2 * math.pi / f.omega_rad_s
    v = speeds(f, f.spin_up_s, f.spin_up_s + lap)
    assert v.max() == pytest.approx(1.5, abs=1e-6)  # the peak, at the crossing
    ne = np.array([f.sample(t).p[:2] for t in np.linspace(f.spin_up_s, f.spin_up_s + lap, 2001)])
    assert np.ptp(ne[:, 0]) == pytest.approx(4.0, abs=1e-3) and np.ptp(ne[:, 1]) == pytest.approx(2.0, abs=1e-3)
    w = ref_of("figure8:size=4,width=3,omega=0.2,altitude=2")
    assert (w.amp_x_m, w.amp_y_m, w.omega_rad_s, w.center_ned_m[2]) == (2.0, 1.5, 0.2, -2.0)


def test_step_move_and_timing():
    s = ref_of("step:north=2,east=1")
    assert np.allclose(s.end_ned_m - s.start_ned_m, [2.0, 1.0, 0.0])
    assert np.allclose(s.sample(s.t_start_s + s.duration_s + 1).p - s.sample(0.0).p, [2.0, 1.0, 0.0])
    u = ref_of("step:up=0.5,altitude=2,start=0.5,duration=3")
    assert np.allclose(u.start_ned_m, [0, 0, -2]) and np.allclose(u.end_ned_m, [0, 0, -2.5])
    assert (u.t_start_s, u.duration_s) == (0.5, 3.0)
    d = ref_of("step:altitude=2")  # no move given: the default 1 m north, at the new altitude
    assert np.allclose(d.end_ned_m - d.start_ned_m, [1.0, 0.0, 0.0]) and d.start_ned_m[2] == -2.0
    h = ref_of("hover:north=1,altitude=4,yaw=-45")
    assert np.allclose(h.p_ned_m, [1, 0, -4]) and h.yaw_rad == pytest.approx(-math.pi / 4)


def test_sticks_keys_build_stick_params():
    from sitl_ctl.control.stick_reference import StickParams

    spec = parse_trajectory("pilot:speed=3,yaw_rate=30,bandwidth=2")
    assert spec.name == "pilot" and spec.kind is TrajectoryKind.STICKS
    p = StickParams.from_mapping(spec.kwargs)
    assert (p.max_speed_m_s, p.max_yaw_rate_deg_s, p.bandwidth_rad_s) == (3.0, 30.0, 2.0)


def test_waypoints_from_csv_and_toml_are_the_same_path(tmp_path):
    csv = tmp_path / "w.csv"
    csv.write_text("# a square\nnorth, east, altitude, yaw\n0,0,2,0\n3,0,2,90\n3,3,2.5,180  # top\n\n")
    toml = tmp_path / "w.toml"
    toml.write_text("".join(f"[[waypoint]]\nnorth = {n}\neast = {e}\naltitude = {a}\nyaw = {y}\n"
                            for n, e, a, y in ((0, 0, 2, 0), (3, 0, 2, 90), (3, 3, 2.5, 180))))
    a, b = read_waypoints(csv), read_waypoints(toml)
    assert a == b
    assert a["points_ned_m"] == [[0, 0, -2], [3, 0, -2], [3, 3, -2.5]]
    assert a["yaws_rad"] == pytest.approx([0, math.pi / 2, math.pi])
    w = ref_of(f"waypoints:file={csv},speed=1.5,start=1")
    assert w.speed_m_s == 1.5 and w.t_start_s == 1.0
    assert np.allclose(w.durations_s, [3.0 / 1.5, math.hypot(3.0, 0.5) / 1.5])  # leg length / speed
    assert np.allclose(w.sample(100.0).p, [3, 3, -2.5])
    bare = tmp_path / "bare.csv"
    bare.write_text("0,0,1\n1,0,1\n")  # no header: north, east, altitude
    assert read_waypoints(bare)["points_ned_m"] == [[0, 0, -1], [1, 0, -1]]
    timed = tmp_path / "t.csv"
    timed.write_text("north,east,down,time\n0,0,-1,0\n2,0,-1,4\n2,1,-1,5\n")
    w = ref_of(f"waypoints:file={timed}")
    assert np.allclose(w.durations_s, [4.0, 1.0]) and np.allclose(w.points_ned_m[:, 2], -1.0)


# ---------------------------------------------------------------------------------------
# Bad input: one line, naming the key
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("text, says", [
    ("spiral", "unknown trajectory 'spiral'; choose one of hover"),
    ("spiral:radius=1", "unknown trajectory 'spiral'"),
    ("circle:diameter=3", "circle: unknown key 'diameter' (known: radius, speed, omega"),
    ("circle:radius=five", "circle: radius must be a number (m), got 'five'"),
    ("circle:radius=-2", "circle: radius must be > 0 m, got '-2'"),
    ("circle:radius=0", "circle: radius must be > 0 m"),
    ("circle:radius=nan", "circle: radius must be finite"),
    ("circle:radius=inf", "circle: radius must be finite"),
    ("circle:speed=0", "circle: speed must be nonzero m/s"),
    ("circle:speed=2,omega=1", "circle: give speed or omega, not both"),
    ("circle:radius=2,radius=3", "circle: radius given twice"),
    ("circle:radius", "circle: 'radius' is not key=value"),
    ("circle:radius=", "circle: radius has no value"),
    ("circle:=2", "circle: '=2' is not key=value"),
    ("circle:", "circle: nothing after ':'"),
    ("circle:heading=sideways", "circle: heading must be one of fixed, tangent, got 'sideways'"),
    ("circle:spin_up=-1", "circle: spin_up must be >= 0 s"),
    ("figure8:size=-4", "figure8: size must be > 0 m"),
    ("figure8:width=0", "figure8: width must be > 0 m"),
    ("figure8:speed=1,omega=1", "figure8: give speed or omega"),
    ("figure8:radius=1", "figure8: unknown key 'radius'"),
    ("step:duration=0", "step: duration must be > 0 s"),
    ("step:north=x", "step: north must be a number (m)"),
    ("hover:speed=1", "hover: unknown key 'speed' (known: north, east, altitude, yaw)"),
    ("waypoints:speed=-1", "waypoints: speed must be > 0 m/s"),
    ("waypoints:file=/no/such/file.csv", "waypoints: file '/no/such/file.csv': cannot read it"),
    ("sticks:speed=0", "sticks: speed must be > 0 m/s"),
    ("sticks:yaw_rate=-5", "sticks: yaw_rate must be >= 0 deg/s"),
    ("sticks:bandwidth=60", "sticks: bandwidth must be <= 50 rad/s"),
    ("pilot:max_speed_m_s=2", "pilot: unknown key 'max_speed_m_s' (known: speed, yaw_rate, bandwidth)"),
])
def test_bad_spec_names_the_key(text, says):
    with pytest.raises(TrajectorySpecError) as e:
        parse_trajectory(text)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_sticks_refused_where_there_is_no_pilot():
    for name in ("sticks", "pilot:speed=2"):
        with pytest.raises(TrajectorySpecError, match="needs the pilot's RC sticks"):
            parse_trajectory(name, rc=False)
    assert parse_trajectory("circle", rc=False).kind is TrajectoryKind.CIRCLE


@pytest.mark.parametrize("name, text, says", [
    ("h.csv", "north,east,height\n0,0,1\n1,0,1\n", "unknown column(s) 'height' (known: north, east, altitude"),
    ("h.csv", "north,east\n0,0\n1,0\n", "needs north, east and one of altitude or down"),
    ("h.csv", "north,east,altitude,down\n0,0,1,-1\n1,0,1,-1\n", "one of altitude or down"),
    ("h.csv", "north,north,altitude\n0,0,1\n1,0,1\n", "a column is named twice"),
    ("h.csv", "north,east,altitude\n0,0,1\n", "needs at least 2 waypoints, has 1"),
    ("h.csv", "north,east,altitude\n0,0,1\n1,0\n", "row 2 has 2 values, expected 3"),
    ("h.csv", "north,east,altitude\n0,0,1\n1,x,1\n", "row 2: east must be a finite number, got 'x'"),
    ("h.csv", "north,east,altitude\n0,0,1\n1,nan,1\n", "row 2: east must be a finite number"),
    ("h.csv", "0,0\n1,0\n", "with no header row each row is north,east,altitude"),
    ("h.csv", "north,east,altitude,time\n0,0,1,1\n1,0,1,2\n", "the first must be 0, got 1"),
    ("h.csv", "north,east,altitude,time\n0,0,1,0\n1,0,1,0\n", "time must increase"),
    ("h.csv", "", "needs at least 2 waypoints, has 0"),
    ("h.csv", b"\xff\xfe\x00", "not a text file"),
    ("h.toml", "[[waypoint]]\nnorth = 0\neast = 0\naltitude = 1\n[[waypoint]]\nnorth = 1\neast = 0\n",
     "waypoint 2 has keys ['east', 'north'], the first has ['altitude', 'east', 'north']"),
    ("h.toml", "speed = 2\n[[waypoint]]\nnorth = 0\n", "unknown key(s) 'speed' (known: waypoint)"),
    ("h.toml", "[[waypoint]]\nnorth = 0\neast = 0\naltitude = true\n[[waypoint]]\nnorth = 1\neast = 0\naltitude = 1\n",
     "waypoint 1: altitude must be a finite number, got True"),
    ("h.toml", "[[waypoint]\n", "not valid TOML"),
    ("h.toml", "waypoint = 3\n", "waypoints are [[waypoint]] tables"),
])
def test_bad_waypoint_file_says_what_and_where(tmp_path, name, text, says):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(TrajectorySpecError) as e:
        parse_trajectory(f"waypoints:file={p}")
    assert says in str(e.value) and str(p) in str(e.value)


def test_speed_and_a_time_column_conflict(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("north,east,altitude,time\n0,0,1,0\n1,0,1,2\n")
    with pytest.raises(TrajectorySpecError, match="speed and the file's time column"):
        parse_trajectory(f"waypoints:file={p},speed=1")


# ---------------------------------------------------------------------------------------
# The commands: the same option, the same lists
# ---------------------------------------------------------------------------------------


def _help(cmd):
    r = CliRunner().invoke(main, [cmd, "--help"], terminal_width=200)
    assert r.exit_code == 0, r.output
    return r.output


def test_help_lists_the_same_choices_and_every_key():
    outs = {c: _help(c) for c in ("fly", "simulate", "replay", "compare")}
    choice = "[" + "|".join(controller_names()) + "]"
    for c, out in outs.items():
        assert choice in out, c
    for c in ("simulate", "compare"):
        assert "--mode [sampled|continuous]" in outs[c], c
    for c in ("fly", "replay"):
        assert "--output [angles|rates|motors]" in outs[c], c
    for c in ("fly", "simulate", "replay"):
        assert "NAME[:KEY=VALUE,...]" in outs[c]
        assert "circle: radius (m), speed (m/s), omega (rad/s), altitude (m)" in outs[c]
        assert "waypoints: file, speed (m/s)" in outs[c]
    assert "sticks | pilot: speed (m/s)" in outs["fly"] and "sticks | pilot" in outs["replay"]
    assert "sticks" not in outs["simulate"].split("Trajectories:")[1]


@pytest.mark.parametrize("cmd", ["fly", "simulate", "replay"])
@pytest.mark.parametrize("spec, says", [
    ("circle:diameter=3", "circle: unknown key 'diameter'"),
    ("figure8:size=-1", "figure8: size must be > 0 m"),
    ("spiral", "unknown trajectory 'spiral'"),
])
def test_bad_spec_is_a_one_line_click_error_in_each_command(tmp_path, cmd, spec, says):
    tlog = tmp_path / "x.tlog"
    tlog.write_bytes(b"")
    args = [cmd] + ([str(tlog)] if cmd == "replay" else []) + ["--trajectory", spec]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2, r.output
    line = [ln for ln in r.output.splitlines() if ln.startswith("Error:")]
    assert len(line) == 1 and "'--trajectory'" in line[0] and says in line[0], r.output
    assert "Traceback" not in r.output


def test_simulate_reports_the_spec(tmp_path):
    j = tmp_path / "s.json"
    r = CliRunner().invoke(main, ["simulate", "--controller", "cascade", "--trajectory", "circle:radius=2,speed=1",
                                  "--duration", "0.5", "--no-noise", "--json", str(j)])
    assert r.exit_code == 0, r.output
    assert "on circle:radius=2,speed=1, sampled" in r.output
    d = json.loads(j.read_text())
    assert d["trajectory"] == "circle" and d["reference_kwargs"] == {"radius_m": 2.0, "omega_rad_s": 0.5}


def test_simulate_flies_the_spec(monkeypatch):
    import sitl_ctl.sim.closed_loop as cl

    seen = {}

    def fake(config, progress=None):
        seen["config"] = config
        raise cl.SimError("stop here")

    monkeypatch.setattr(cl, "simulate", fake)
    r = CliRunner().invoke(main, ["simulate", "--trajectory", "circle:radius=5,speed=2", "--ref", "spin_up_s=1"])
    assert "stop here" in r.output
    c = seen["config"]
    assert c.reference == "circle" and dict(c.reference_kwargs) == {"radius_m": 5.0, "omega_rad_s": 0.4,
                                                                    "spin_up_s": 1.0}


def test_fly_passes_the_spec_and_stick_speed(monkeypatch):
    import sitl_ctl.runtime.cli as rc  # the command calls the engine through its own name

    calls = []

    def fake(**kw):
        calls.append(kw)
        raise ValueError("stop here")

    monkeypatch.setattr(rc, "run_fly", fake)

    def fly(*args):
        return CliRunner().invoke(main, ["fly", *args])

    assert "stop here" in fly("--trajectory", "step:north=2,east=1").output
    assert calls[-1]["trajectory"] == "step"
    assert calls[-1]["trajectory_kw"] == {"start_ned_m": [0.0, 0.0, -1.0], "end_ned_m": [2.0, 1.0, -1.0]}
    assert "stop here" in fly().output and (calls[-1]["trajectory"], calls[-1]["trajectory_kw"]) == ("circle", {})
    assert "stop here" in fly("--connect", "tcp:127.0.0.1:1").output and calls[-1]["trajectory"] == "hover"
    fly("--trajectory", "pilot", "--stick-speed", "3")
    assert (calls[-1]["trajectory"], calls[-1]["trajectory_kw"]) == ("pilot", {"max_speed_m_s": 3.0})
    fly("--trajectory", "sticks:speed=3", "--stick-speed", "3")  # the same twice is fine
    assert calls[-1]["trajectory_kw"] == {"max_speed_m_s": 3.0}
    n = len(calls)
    for args, says in ((("--trajectory", "sticks:speed=2", "--stick-speed", "3"), "give one"),
                       (("--trajectory", "sticks", "--stick-speed", "-1"), "must be > 0 m/s"),
                       (("--trajectory", "sticks", "--stick-speed", "nan"), "must be > 0 m/s"),
                       (("--trajectory", "circle:radius=2", "--stick-speed", "1"), "only with --trajectory sticks")):
        r = fly(*args)
        assert r.exit_code == 2 and says in r.output and "--stick-speed" in r.output, r.output
    assert len(calls) == n  # refused before anything ran


@pytest.mark.integration
def test_fly_a_spec_then_replay_it_and_override_it(tmp_path):
    """A flown spec is in the session's configuration: the replay reproduces every command
    without the spec; --trajectory replaces it (name and keys) and the commands change."""
    js = tmp_path / "fly.json"
    r = CliRunner().invoke(main, ["fly", "--trajectory", "circle:radius=2,speed=1", "--duration", "1.5",
                                  "--log-dir", str(tmp_path / "log"), "--json", str(js)])
    assert r.exit_code == 0, r.output + str(r.exception)
    d = json.loads(js.read_text())
    assert d["trajectory"] == "circle" and d["end_reason"] == "duration"
    from sitl_ctl.replay.engine import replay_file

    tlog = d["tlog"]
    same = replay_file(tlog)
    assert same["config"]["trajectory_kw"] == {"radius_m": 2.0, "omega_rad_s": 0.5}
    assert same["recorded_commands"] > 50 and same["commands_equal"] == same["recorded_commands"]
    out = tmp_path / "replay.json"
    r = CliRunner().invoke(main, ["replay", tlog, "--trajectory", "circle", "--json", str(out)])
    assert r.exit_code == 0, r.output
    other = json.loads(out.read_text())
    assert other["config"]["trajectory_kw"] == {} and other["commands_equal"] < other["recorded_commands"]
