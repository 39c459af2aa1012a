"""``sitl-ctl bench``: how fast is this program on this machine, against its speed goals.

One run measures, in order:

* ``controllers``  each registered controller's sampled ``step`` (median, p99 in µs), on a
  cycle of 64 perturbed hover states against a circle reference (so nothing is cached);
* ``estimator``    the estimator's update (``sitl_ctl.estimation.estimator.bench_estimator``)
  and, when ``ahrs`` is installed, ``ahrs.filters.Mahony.updateMARG`` beside it;
* ``tick``         one whole control tick through the runtime's ``Pipeline``: decode the
  period's MAVLink messages -> estimate -> control -> encode the command;
* ``sim``          the offline simulator's real-time factor at 100 Hz control / 1 kHz
  physics, sampled mode (the goal) and continuous mode (for the record);
* ``replay``       ``sitl-ctl replay``'s throughput on a synthetic 10-minute tlog (written to
  a temp dir) in messages/s and × real time, beside pymavlink's own raw parse rate of the
  same file, and their ratio;
* ``replay_sitl``  ``sitl-ctl replay`` of the recorded ArduCopter SITL flight of a source
  checkout (tests/data) with 100 Hz ticks (``--ticks rate``), × real time;
* ``startup``      what a user of the command line feels: the wall time of ``sitl-ctl
  --help`` and of a whole ``sitl-ctl replay`` of a 2 s ``fly`` log, fresh processes, median
  of three;
* ``attitude``     accuracy, not speed: the ECF's roll/pitch/yaw RMS against SIMSTATE on the
  recorded ArduCopter SITL flight of a source checkout (``replay.accuracy``), EKF3 beside;
* ``loop``         the runtime loop's achieved rate and jitter at 200 and 400 Hz against
  the embedded vehicle (``sitl_ctl.runtime.fly.bench_loop``), 60 s each (``--quick``: 3 s).

A piece that is not importable (not written yet, or a dependency missing) is reported as
"not available" with the reason; nothing here fails because something else is slow.
"""
from __future__ import annotations

import json
import math
import os
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import click
import numpy as np

# Goals: (section, key, comparison, value, unit/label).
GOALS = {
    "two-step": ("<=", 20.0, "µs median"),  # every controller step
    "four-step": ("<=", 20.0, "µs median"),
    "cascade": ("<=", 20.0, "µs median"),
    "se3": ("<=", 20.0, "µs median"),
    "estimator": ("<", 20.0, "µs median"),
    "sim": (">=", 50.0, "× real time"),
    "replay_rt": (">=", 100.0, "× real time"),
    "replay_ratio": (">=", 0.5, "of pymavlink raw parse"),
    "tick": ("<=", 50.0, "µs median, bytes to bytes"),
    "replay_sitl": (">=", 200.0, "× real time, 100 Hz ticks"),
    "help_s": ("<=", 0.3, "s"),
    "replay_fly_s": ("<=", 0.5, "s, whole command"),
    "loop_rate": (">=", 399.0, "Hz at 400 Hz"),
    "loop_jitter": ("<", 0.5, "ms p99 jitter"),
    "loop_overruns": ("==", 0, "overruns"),
    "attitude_tilt": ("<=", 0.5, "° RMS, worse of roll/pitch"),
    "attitude_yaw": ("<=", 3.0, "° RMS"),
}
SITL_LOG = Path(__file__).resolve().parents[1] / "tests" / "data" / "arducopter_sitl_flight.tlog"


def bench_attitude() -> dict[str, Any]:
    from sitl_ctl.replay.accuracy import estimator_accuracy

    if not SITL_LOG.exists():
        raise FileNotFoundError(f"{SITL_LOG} (test data of a source checkout)")
    r = estimator_accuracy(SITL_LOG)
    return {"ours": r["ours"], "ekf3": r["ekf3"], "duration_s": r["duration_s"]}


def _stats_us(samples_ns: np.ndarray) -> dict[str, float]:
    us = np.asarray(samples_ns, dtype=float) / 1e3
    return {"median_us": round(float(np.median(us)), 3), "p99_us": round(float(np.percentile(us, 99)), 3),
            "mean_us": round(float(np.mean(us)), 3), "n": int(len(us))}


def _unavailable(exc: BaseException) -> dict[str, Any]:
    last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
    return {"available": False, "reason": f"{type(exc).__name__}: {exc}{where}"}


def _guard(fn: Callable[[], dict]) -> dict:
    try:
        out = fn()
        out.setdefault("available", True)
        return out
    except Exception as exc:  # a missing piece is a report line, not a crash
        return _unavailable(exc)


# ---------------------------------------------------------------------------------------
# machine
# ---------------------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    out: dict[str, Any] = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
                           "platform": platform.platform(), "numpy": np.__version__}
    for mod in ("numba", "pymavlink", "ahrs"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:
            try:
                from importlib.metadata import version

                out[mod] = version(mod)
            except Exception:
                out[mod] = None
    try:
        out["loadavg"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    out["jit"] = os.environ.get("SITL_CTL_NO_JIT", "") in ("", "0")
    return out


# ---------------------------------------------------------------------------------------
# controllers
# ---------------------------------------------------------------------------------------


def _hover_states(n: int, rng: np.random.Generator):
    from sitl_ctl.frames import euler_to_q
    from sitl_ctl.records import VehicleState

    out = []
    for _ in range(n):
        e = rng.normal(0.0, 0.05, 3)
        out.append(VehicleState(0.0, np.array([1.0, 0.0, -1.0]) + rng.normal(0, 0.05, 3), rng.normal(0, 0.1, 3),
                                euler_to_q(float(e[0]), float(e[1]), float(e[2])), rng.normal(0, 0.1, 3)))
    return out


def bench_controllers(n_steps: int, rate_hz: float = 100.0) -> dict[str, Any]:
    from sitl_ctl.control.reference import make_reference
    from sitl_ctl.control.registry import ControllerKind, build_controller
    from sitl_ctl.model.params import load_vehicle
    from sitl_ctl.records import VehicleState

    vehicle = load_vehicle()
    ref = make_reference("circle")
    rng = np.random.default_rng(6)
    states = _hover_states(64, rng)
    dt = 1.0 / rate_hz
    out: dict[str, Any] = {}
    for kind in ControllerKind:
        def one(kind=kind) -> dict:
            ctl = build_controller(kind, vehicle)
            r0 = ref.sample(0.0)
            ctl.reset(states[0], r0)
            for k in range(50):  # warm-up: JIT compilation and caches
                s = states[k % 64]
                ctl.step(k * dt, s, ref.sample(k * dt), dt)
            samples = np.empty(n_steps, dtype=np.int64)
            refs = [ref.sample((50 + k) * dt) for k in range(min(n_steps, 512))]
            perf = time.perf_counter_ns
            for k in range(n_steps):
                s = states[k % 64]
                t = (50 + k) * dt
                st = VehicleState(t, s.p_ned_m, s.v_ned_m_s, s.q, s.omega_rad_s)
                r = refs[k % len(refs)]
                t0 = perf()
                ctl.step(t, st, r, dt)
                samples[k] = perf() - t0
            return _stats_us(samples)

        out[kind.value] = _guard(one)
    return out


# ---------------------------------------------------------------------------------------
# estimator
# ---------------------------------------------------------------------------------------


def bench_estimators(n: int) -> dict[str, Any]:
    """``bench_estimator`` (estimator helper): the ECF shell, its kernel, StateEstimator, and
    ahrs's Mahony on the same samples; the goal is read on the estimator's on_imu + on_mag."""
    from sitl_ctl.estimation.estimator import bench_estimator

    r = dict(bench_estimator(n))
    if "estimator_on_imu_plus_on_mag_median_us" in r:
        r["median_us"] = r["estimator_on_imu_plus_on_mag_median_us"]
    elif "estimator_on_imu_median_us" in r:  # one IMU and one magnetometer sample: both updates
        r["median_us"] = r["estimator_on_imu_median_us"] + r.get("estimator_on_mag_median_us", 0.0)
    else:
        r["median_us"] = r.get("ecf_update_imu_median_us")
    return r


def _period_frames(seconds: float, rate_hz: float) -> list[bytes]:
    """MAVLink bytes arriving in each control period of an autopilot stream (synthetic)."""
    from sitl_ctl.replay.engine import synthetic_tlog
    from sitl_ctl.replay.tlog import TlogReader

    with tempfile.TemporaryDirectory(prefix="sitl_ctl_tick_") as tmp:
        path = Path(tmp) / "tick.tlog"
        synthetic_tlog(path, seconds, imu_hz=rate_hz, att_hz=rate_hz, pos_hz=min(rate_hz, 50.0))
        msgs = list(TlogReader(path))
    out: list[bytearray] = []
    t0 = msgs[0][0]
    for t, m in msgs:
        k = int((t - t0) * rate_hz + 1e-9)
        while len(out) <= k:
            out.append(bytearray())
        out[k] += m.get_msgbuf()
    return [bytes(b) for b in out]


def bench_tick(n: int, rate_hz: float = 100.0) -> dict[str, Any]:
    """One whole tick as the live loop runs it, bytes to bytes: parse the period's MAVLink
    (the link's parser, ``link.framing.StreamParser``) -> Pipeline.on_message (records,
    estimator) -> Pipeline.tick (controller, output mode) -> pack the command. Default
    pipeline config (two-step, angles output, autopilot estimator). The log row is built
    after the send, as the live loop builds it, and timed apart ("row")."""
    from sitl_ctl.link.connection import mavlink
    from sitl_ctl.link.framing import FrameDecoder, FramePacker, StreamParser
    from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig

    periods = _period_frames((n + 60) / rate_hz, rate_hz)
    pipe = Pipeline(PipelineConfig(rate_hz=rate_hz))
    rx = StreamParser(FrameDecoder(mavlink))
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    pack = FramePacker().pack  # as the link packs
    perf = time.perf_counter_ns
    samples = []
    parts: dict[str, list] = {"parse": [], "on_message": [], "tick": [], "encode": [], "row": []}
    n_msgs = []
    for k, data in enumerate(periods):
        t = k / rate_hz
        a = perf()
        msgs = rx.feed(data)
        b = perf()
        for m in msgs:
            pipe.on_message(t, m)
        c = perf()
        if not pipe.ready:
            continue
        res = pipe.tick(1_700_000_000.0 + t)
        d = perf()
        for m in res.messages:
            pack(m, tx)
        e = perf()
        res.row  # the log row: built after the send, as the live loop does
        f = perf()
        if k >= 50:  # after the JIT warm-up
            samples.append(e - a)
            n_msgs.append(len(msgs))
            for key, x in zip(parts, (b - a, c - b, d - c, e - d, f - e)):
                parts[key].append(x)
        if len(samples) >= n:
            break
    out = {"what": "parse -> on_message -> tick -> pack, per control period", "rate_hz": rate_hz,
           "messages_per_tick": round(float(np.mean(n_msgs)), 2), **_stats_us(np.array(samples))}
    out["parts_median_us"] = {k: round(float(np.median(v)) / 1e3, 2) for k, v in parts.items()}
    # the parser the link had before, on the same periods' bytes back to back (no pipeline
    # in between, so with warmer caches than the tick's parse), for comparison
    ref = mavlink.MAVLink(None)
    ref.robust_parsing = True
    ref_ns = []
    for data in periods[50:50 + len(samples)]:
        a = perf()
        ref.parse_buffer(data)
        ref_ns.append(perf() - a)
    out["pymavlink_parse_median_us"] = round(float(np.median(ref_ns)) / 1e3, 2) if ref_ns else None
    # the whole tick in units of that parse: a figure that moves with the code, not with the
    # host (the same code's microseconds differ between machines and between hours of one)
    if ref_ns and out.get("median_us"):
        out["per_pymavlink_parse"] = round(out["median_us"] / out["pymavlink_parse_median_us"], 2)
    return out


def bench_sim(seconds: float, continuous_seconds: float) -> dict[str, Any]:
    """``simulate`` (model helper) at 100 Hz control / 1 kHz physics, default controller;
    continuous mode integrates at its default 2e-5 s, so it runs a shorter flight, and the
    four-step law (the slowest there: its whole law at every stage) a fifth of that."""
    from sitl_ctl.control.registry import DEFAULT_CONTROLLER
    from sitl_ctl.sim.closed_loop import SimConfig, simulate

    out: dict[str, Any] = {}
    default = DEFAULT_CONTROLLER.value
    runs = (("sampled", default, seconds), ("continuous", default, continuous_seconds),
            ("continuous_four_step", "four-step", continuous_seconds / 5.0))
    for key, controller, secs in runs:
        def one(mode=key.split("_")[0], controller=controller, secs=secs) -> dict:
            cfg = dict(control_hz=100.0, physics_hz=1000.0, mode=mode, controller=controller)
            simulate(SimConfig(duration_s=0.02, **cfg))  # JIT load
            res = simulate(SimConfig(duration_s=secs, **cfg))
            sm = res.summary
            return {"controller": res.meta.get("controller"), "simulated_s": sm.get("simulated_s"),
                    "wall_s": sm.get("wall_s"), "realtime_factor": sm.get("realtime_factor"),
                    "loop_realtime_factor": sm.get("loop_realtime_factor"), "setup_s": sm.get("setup_s"),
                    "wall_per_simulated_s": (sm["wall_s"] / sm["simulated_s"]) if sm.get("simulated_s") else None,
                    "diverged": sm.get("diverged")}

        out[key] = _guard(one)
    return out


def bench_replay(minutes: float, workdir: Path) -> dict[str, Any]:
    """``replay_file`` on a synthetic autopilot tlog (``synthetic_tlog``: SCALED_IMU 200 Hz,
    attitude 2 x 100 Hz, position 50 Hz, RC, GPS, heartbeat), ticking the default pipeline
    (two-step, angles) at 100 Hz; beside it pymavlink's raw parse of the same file, and our
    reader alone (the part of the replay that is parsing)."""
    from sitl_ctl.replay.engine import consumed_types, replay_file, synthetic_tlog
    from sitl_ctl.replay.tlog import TlogReader, pymavlink_parse_rate

    path = workdir / "bench_synthetic.tlog"
    info = synthetic_tlog(path, minutes * 60.0)
    warm = workdir / "warm.tlog"
    synthetic_tlog(warm, 1.0)
    replay_file(warm)  # load the compiled kernels once, as any long-running replay has
    res = replay_file(path)
    raw = pymavlink_parse_rate(path)
    t0 = time.perf_counter()
    rd = TlogReader(path, types=sorted(consumed_types()))
    for _ in rd:
        pass
    reader_wall = time.perf_counter() - t0
    ours = res["messages"] / res["wall_s"] if res["wall_s"] > 0 else None
    return {"log": info, "messages": res["messages"], "log_duration_s": res["log_duration_s"],
            "wall_s": res["wall_s"], "realtime_factor": res["realtime_factor"], "msgs_per_s": ours,
            "pymavlink_msgs_per_s": raw["msgs_per_s"], "pymavlink_wall_s": raw["wall_s"],
            "ratio_to_pymavlink": (ours / raw["msgs_per_s"]) if ours and raw["msgs_per_s"] else None,
            "ticks": res.get("ticks"), "reader_only_wall_s": reader_wall,
            "reader_only_msgs_per_s": rd.stats.frames / reader_wall if reader_wall > 0 else None,
            "pipeline_share_of_wall": (1.0 - reader_wall / res["wall_s"]) if res["wall_s"] > 0 else None}


def bench_replay_sitl(repeats: int = 5) -> dict[str, Any]:
    """``replay_file`` of the ArduCopter SITL flight (a real autopilot's tlog) at 100 Hz
    ticks, after a first replay that loads the compiled kernels: the median of ``repeats``."""
    from sitl_ctl.replay.engine import replay_file

    if not SITL_LOG.exists():
        raise FileNotFoundError(f"{SITL_LOG} (test data of a source checkout)")
    replay_file(SITL_LOG, ticks="rate", rate_hz=100.0)
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = replay_file(SITL_LOG, ticks="rate", rate_hz=100.0)
        walls.append(time.perf_counter() - t0)
    wall = float(np.median(walls))
    return {"log": SITL_LOG.name, "log_duration_s": res["log_duration_s"], "messages": res["messages"],
            "ticks": res["ticks"], "wall_s": wall, "wall_all_s": sorted(walls), "repeats": repeats,
            "realtime_factor": res["log_duration_s"] / wall, "per_tick_us": 1e6 * wall / max(res["ticks"], 1)}


def bench_startup(workdir: Path, repeats: int = 3) -> dict[str, Any]:
    """Wall time of whole commands in fresh processes: ``sitl-ctl --help``, and ``sitl-ctl
    replay`` of a 2 s ``fly`` log (flown first, lockstep on the embedded vehicle)."""
    import subprocess

    cmd = [sys.executable, "-m", "sitl_ctl.cli"]
    # Bytecode cached, as an installed package has it, even where the environment turns
    # its writing off (PYTHONDONTWRITEBYTECODE): in a private folder, not in the tree.
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env.setdefault("PYTHONPYCACHEPREFIX", str(workdir / "pycache"))

    def timed(args) -> float:
        t0 = time.perf_counter()
        subprocess.run(cmd + args, check=True, capture_output=True, timeout=600, env=env)
        return time.perf_counter() - t0

    log_dir = workdir / "startup_fly"
    subprocess.run(cmd + ["fly", "--duration", "2", "--log-dir", str(log_dir)], check=True, capture_output=True,
                   timeout=600, env=env)
    tlog = str(next(log_dir.glob("*.tlog")))
    timed(["replay", tlog])  # bytecode and kernel caches warm, as after any first run
    helps = sorted(timed(["--help"]) for _ in range(repeats))
    replays = sorted(timed(["replay", tlog]) for _ in range(repeats))
    return {"help_s": helps[repeats // 2], "replay_fly_s": replays[repeats // 2], "repeats": repeats,
            "help_all_s": helps, "replay_fly_all_s": replays}


def bench_loops(seconds: float) -> dict[str, Any]:
    """``sitl_ctl.runtime.fly.bench_loop`` (runtime helper): a wall-clock fly session against
    the embedded vehicle at each rate, its loop summary."""
    from sitl_ctl.runtime.fly import bench_loop

    out = {}
    for rate in (200.0, 400.0):
        out[f"{rate:g}"] = _guard(lambda rate=rate: {"seconds": seconds, **dict(bench_loop(rate, seconds))})
    return out


# ---------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------


SECTIONS = ("controllers", "estimator", "tick", "sim", "replay", "replay_sitl", "startup", "attitude", "loop")


def run_bench(quick: bool = False, loop_seconds: float | None = None, echo: Callable[[str], None] = lambda s: None,
              only: tuple[str, ...] | None = None) -> dict:
    n_ctl = 300 if quick else 5000
    n_est = 2000 if quick else 20000
    sim_s = 2.0 if quick else 20.0
    replay_min = 1.0 if quick else 10.0
    loop_s = loop_seconds if loop_seconds is not None else (3.0 if quick else 60.0)
    result: dict[str, Any] = {"machine": machine(), "quick": quick,
                              "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sitl_ctl_bench_") as tmp:
        steps = [
            ("controllers", lambda: bench_controllers(n_ctl)),
            ("estimator", lambda: bench_estimators(n_est)),
            ("tick", lambda: bench_tick(n_ctl)),
            ("sim", lambda: bench_sim(sim_s, 0.1 if quick else 1.0)),
            ("replay", lambda: bench_replay(replay_min, Path(tmp))),
            ("replay_sitl", bench_replay_sitl),
            ("startup", lambda: bench_startup(Path(tmp))),
            ("attitude", bench_attitude),
            ("loop", lambda: bench_loops(loop_s)),
        ]
        for name, fn in steps:
            if only is not None and name not in only:
                continue
            echo(f"  measuring {name} ...")
            t0 = time.perf_counter()
            result[name] = _guard(fn)
            result[name]["bench_wall_s"] = round(time.perf_counter() - t0, 2)
    result["total_wall_s"] = round(time.perf_counter() - t_all, 2)
    result["goals"] = check_goals(result)
    return result


def _get(d: dict, *path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def check_goals(r: dict) -> dict[str, dict]:
    """Each goal: measured value, target, met (None when not measured), shortfall."""
    measured = {
        "two-step": _get(r, "controllers", "two-step", "median_us"),
        "four-step": _get(r, "controllers", "four-step", "median_us"),
        "cascade": _get(r, "controllers", "cascade", "median_us"),
        "se3": _get(r, "controllers", "se3", "median_us"),
        "estimator": _get(r, "estimator", "median_us"),
        "sim": _get(r, "sim", "sampled", "realtime_factor"),
        "replay_rt": _get(r, "replay", "realtime_factor"),
        "replay_ratio": _get(r, "replay", "ratio_to_pymavlink"),
        "tick": _get(r, "tick", "median_us"),
        "replay_sitl": _get(r, "replay_sitl", "realtime_factor"),
        "help_s": _get(r, "startup", "help_s"),
        "replay_fly_s": _get(r, "startup", "replay_fly_s"),
        "loop_rate": _get(r, "loop", "400", "rate_hz_achieved"),
        "loop_jitter": _get(r, "loop", "400", "jitter_p99_ms"),
        "loop_overruns": _get(r, "loop", "400", "overruns"),
        "attitude_tilt": max(_get(r, "attitude", "ours", "roll_rms_deg") or math.nan,
                             _get(r, "attitude", "ours", "pitch_rms_deg") or math.nan),
        "attitude_yaw": _get(r, "attitude", "ours", "yaw_rms_deg"),
    }
    out = {}
    for key, (op, target, label) in GOALS.items():
        v = measured[key]
        met = None
        if isinstance(v, (int, float)) and math.isfinite(v):
            met = {"<": v < target, "<=": v <= target, ">=": v >= target, "==": v == target}[op]
        out[key] = {"value": v, "goal": f"{op} {target:g} {label}", "met": met}
    return out


def _fmt(v, nd=1) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:,.{nd}f}" if abs(v) >= 1 or v == 0 else f"{v:.3g}"
    return str(v)


def format_table(r: dict) -> str:
    """The human-readable report: machine, then one line per measurement with its goal."""
    g = r.get("goals", {})
    lines = []
    m = r["machine"]
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, "
                 f"numba {m.get('numba')}, pymavlink {m.get('pymavlink')}, load {m.get('loadavg')}"
                 + ("" if m.get("jit") else "  [SITL_CTL_NO_JIT set]"))
    lines.append(f"{'measurement':44s} {'value':>26s}   goal")
    lines.append("-" * 100)

    def row(name: str, value: str, goal_key: str | None = None, note: str = "") -> None:
        goal = ""
        if goal_key and goal_key in g:
            met = g[goal_key]["met"]
            goal = g[goal_key]["goal"] + ("  OK" if met else "  MISSED" if met is False else "  not measured")
        lines.append(f"{name:44s} {value:>26s}   {goal}{note}")

    def na(sec) -> str | None:
        if isinstance(sec, dict) and sec.get("available") is False:
            return "not available: " + sec.get("reason", "")[:120]
        return None

    ctl = r.get("controllers", {})
    if na(ctl):
        row("controller step", "", note=na(ctl))
    else:
        for kind, v in ctl.items():
            if not isinstance(v, dict) or kind in ("available", "bench_wall_s"):
                continue
            if na(v):
                row(f"controller step: {kind}", "—", kind if kind in GOALS else None, "  " + na(v))
            else:
                row(f"controller step: {kind} (median / p99)", f"{_fmt(v['median_us'])} / {_fmt(v['p99_us'])} µs",
                    kind if kind in GOALS else None)
    est = r.get("estimator", {})
    if na(est):
        row("estimator update", "—", "estimator", "  " + na(est))
    else:
        row("estimator on_imu + on_mag (sum of medians)", f"{_fmt(est.get('median_us'))} µs", "estimator")
        row("  ECF update_imu shell / bare kernel", f"{_fmt(est.get('ecf_update_imu_median_us'))} / "
            f"{_fmt(est.get('ecf_kernel_median_us'))} µs")
        row("  ahrs Mahony.updateMARG, same samples", f"{_fmt(est.get('ahrs_mahony_updateMARG_median_us'))} µs")
    t = r.get("tick", {})
    if na(t):
        row("whole tick (decode→estimate→control→encode)", "—", note="  " + na(t))
    else:
        row("whole tick, bytes to bytes (median / p99)", f"{_fmt(t.get('median_us'))} / {_fmt(t.get('p99_us'))} µs",
            "tick")
        pm = t.get("parts_median_us", {})
        row("  parse / on_message / tick / pack", " / ".join(_fmt(pm.get(k)) for k in ("parse", "on_message", "tick", "encode")) + " µs")
        row("  the log row, built after the send", f"{_fmt(pm.get('row'))} µs")
        row("  pymavlink parse, same bytes, back to back", f"{_fmt(t.get('pymavlink_parse_median_us'))} µs")
        row("  whole tick / that parse (the host's speed out)", f"{_fmt(t.get('per_pymavlink_parse'), 2)}")
    s = r.get("sim", {})
    for mode in ("sampled", "continuous"):
        v = s.get(mode, {}) if not na(s) else s
        if na(v):
            row(f"simulator {mode}, 100 Hz / 1 kHz", "—", "sim" if mode == "sampled" else None, "  " + na(v))
        else:
            row(f"simulator {mode}, 100 Hz / 1 kHz", f"{_fmt(v.get('realtime_factor'))} × real time",
                "sim" if mode == "sampled" else None)
    v = s.get("continuous_four_step", {}) if not na(s) else s
    if v and not na(v):
        row("  continuous, four-step: wall per simulated second", f"{_fmt(v.get('wall_per_simulated_s'))} s")
    rp = r.get("replay", {})
    if na(rp):
        row("replay", "—", "replay_rt", "  " + na(rp))
    else:
        dur = rp.get("log_duration_s") or 0
        row(f"replay of a {dur / 60:.0f}-min tlog", f"{_fmt(rp.get('realtime_factor'))} × real time", "replay_rt")
        row("replay throughput", f"{_fmt(rp.get('msgs_per_s'), 0)} msg/s")
        row("pymavlink raw parse, same file", f"{_fmt(rp.get('pymavlink_msgs_per_s'), 0)} msg/s")
        row("  our tlog reader alone, same file", f"{_fmt(rp.get('reader_only_msgs_per_s'), 0)} msg/s")
        row("  share of replay time in the pipeline", f"{100 * (rp.get('pipeline_share_of_wall') or 0):.0f} %")
        row("replay / pymavlink", f"{_fmt(rp.get('ratio_to_pymavlink'), 2)}", "replay_ratio")
    rs = r.get("replay_sitl", {})
    if na(rs) or not rs:
        row("replay of the ArduCopter SITL tlog, 100 Hz", "—", "replay_sitl", "  " + (na(rs) or "not run"))
    else:
        row(f"replay of the ArduCopter SITL tlog ({rs['log_duration_s']:.0f} s), 100 Hz",
            f"{_fmt(rs.get('realtime_factor'))} × real time", "replay_sitl")
        row(f"  per tick, messages included (median of {rs.get('repeats', 1)} replays)",
            f"{_fmt(rs.get('per_tick_us'))} µs")
    su = r.get("startup", {})
    if na(su) or not su:
        row("sitl-ctl --help", "—", "help_s", "  " + (na(su) or "not run"))
    else:
        row("sitl-ctl --help, whole command (median)", f"{su['help_s']:.2f} s", "help_s")
        row("sitl-ctl replay of a 2 s fly log (median)", f"{su['replay_fly_s']:.2f} s", "replay_fly_s")
    at = r.get("attitude", {})
    if na(at) or not at:
        row("ECF attitude vs SIMSTATE, ArduCopter SITL log", "—", "attitude_tilt", "  " + (na(at) or "not run"))
    else:
        o, e = at["ours"], at["ekf3"]
        row("ECF vs SIMSTATE, SITL log: roll / pitch RMS", f"{o['roll_rms_deg']:.2f} / {o['pitch_rms_deg']:.2f} °",
            "attitude_tilt")
        row("ECF vs SIMSTATE, SITL log: yaw RMS", f"{o['yaw_rms_deg']:.2f} °", "attitude_yaw")
        row("  EKF3 on the same log: roll / pitch / yaw", f"{e['roll_rms_deg']:.2f} / {e['pitch_rms_deg']:.2f} / "
            f"{e['yaw_rms_deg']:.2f} °")
        row("ECF vs SIMSTATE, SITL log: horizontal RMS", f"{o['horizontal_rms_m']:.3f} m",
            note=f"  (EKF3's GLOBAL_POSITION_INT {_fmt(e.get('horizontal_rms_m'), 3)} m; the flown circle's "
                 "ratio to the autopilot estimate: tools/sitl_ecf_circle.py)")
    lp = r.get("loop", {})
    for rate in ("200", "400"):
        v = lp.get(rate, {}) if not na(lp) else lp
        if na(v):
            row(f"loop {rate} Hz vs embedded vehicle", "—", "loop_rate" if rate == "400" else None, "  " + na(v))
            continue
        row(f"loop {rate} Hz: achieved", f"{_fmt(v.get('rate_hz_achieved'), 2)} Hz",
            "loop_rate" if rate == "400" else None)
        row(f"loop {rate} Hz: jitter p50 / p99", f"{_fmt(v.get('jitter_p50_ms'), 3)} / {_fmt(v.get('jitter_p99_ms'), 3)} ms",
            "loop_jitter" if rate == "400" else None)
        row(f"loop {rate} Hz: overruns (in {v.get('seconds', '?')} s)", _fmt(v.get("overruns")),
            "loop_overruns" if rate == "400" else None)
        if "realtime" in v or "end_reason" in v:
            rt = v.get("realtime")
            row(f"loop {rate} Hz: SCHED_FIFO / session end", f"{'yes' if rt is True else 'no'} / {v.get('end_reason')}",
                note="" if rt is True or rt is None else f"  ({rt})")
    lines.append("-" * 100)
    lines.append(f"total bench wall time {r.get('total_wall_s')} s" + ("  (--quick: short runs, rough figures)" if r.get("quick") else ""))
    return "\n".join(lines)


@click.command("bench")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write every figure measured as JSON to this file ('-': stdout, the table then to stderr).")
@click.option("--quick", is_flag=True, help="Short runs (seconds, not minutes): rough figures, for a smoke check.")
@click.option("--only", default=None, metavar="SECTIONS",
              help="Comma-separated sections to run (default all): " + ", ".join(SECTIONS) + ".")
@click.option("--loop-seconds", type=click.FloatRange(min=0.5), default=None,
              help="Seconds per loop-rate test (default 60, or 3 with --quick).")
def bench_cmd(json_path: Path | None, quick: bool, only: str | None, loop_seconds: float | None) -> None:
    """Measure this machine against the speed goals and print a table.

    Controller step (each controller), estimator update (and ahrs's, if installed), the
    whole tick, the offline simulator (100 Hz control / 1 kHz physics), replay throughput
    beside pymavlink's raw parse rate on a synthetic 10-minute tlog, and the runtime loop at
    200 and 400 Hz against the embedded vehicle (60 s each). Takes about 3 minutes; --quick
    about half a minute. Pieces that cannot be imported are listed as "not available".

    Examples:

    \b
      sitl-ctl bench --quick
      sitl-ctl bench --json bench.json
      sitl-ctl bench --only tick,replay_sitl,startup
    """
    from sitl_ctl.outpaths import Report, check_file, jsonable

    check_file(json_path, "--json")
    sections = None
    if only is not None:
        sections = tuple(x.strip() for x in only.split(",") if x.strip())
        unknown = sorted(set(sections) - set(SECTIONS))
        if unknown or not sections:
            raise click.BadParameter(f"unknown section(s) {', '.join(unknown) or '(none given)'}; "
                                     f"choose from {', '.join(SECTIONS)}", param_hint="--only")
    out = Report(json_path)
    out.echo("sitl-ctl bench" + (" --quick" if quick else "") + ": measuring (the machine should be otherwise idle) ...")
    result = run_bench(quick=quick, loop_seconds=loop_seconds, echo=out.echo, only=sections)
    out.echo(format_table(result))
    out.write_json(json.dumps(jsonable(result), indent=2))
