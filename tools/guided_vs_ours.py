#!/usr/bin/env python3
"""The same circle and figure-8 on the real ArduCopter SITL, flown by ArduPilot's own position
controller (GUIDED) and by each of our controllers in ``angles`` and ``rates``, in one run.

One SITL (tests/sitl_arducopter.py starts it, takes off to 5 m and hovers in ALT_HOLD with
the pilot's throttle at mid), then for each trajectory:

* GUIDED: SET_POSITION_TARGET_LOCAL_NED at 50 Hz with position, velocity and acceleration
  (type_mask 2048: only the yaw rate ignored; the heading held) from the same reference
  (``sitl_ctl.control.reference``), anchored where the vehicle is when it starts, as ``fly``
  anchors it; back to ALT_HOLD after.
* ours: ``sitl-ctl fly --engage-now`` per controller, ``--output angles`` (ALT_HOLD) and
  ``--output rates --altitude hold`` (GUIDED_NOGPS, GUID_OPTIONS 8; handed back in ALT_HOLD).

Score: horizontal RMSE (the altitude is the autopilot's in angles, ours in rates) of the
autopilot's estimate (LOCAL_POSITION_NED, what ``fly`` controls on) to the reference, after
the spin-up and the first lap (``metrics.tracking_summary`` with ``settle_s`` = the
reference's nominal duration); each flight is that plus ``--laps - 1`` more laps.

    SITL_CTL_ARDUCOPTER=DIR nice -n 10 .venv/bin/python tools/guided_vs_ours.py \\
        --out-md docs/guided-vs-ours.md --out-csv docs/guided-vs-ours.csv

The SITL is stopped by its PID however the script ends.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from sitl_ctl.control.reference import make_reference  # noqa: E402
from sitl_ctl.control.trajectory_spec import parse_trajectory  # noqa: E402
from sitl_ctl.metrics import tracking_summary  # noqa: E402

TRAJECTORIES = ("circle:radius=5,speed=2", "figure8:size=4,speed=1.5")
CONTROLLERS = ("two-step", "four-step", "cascade", "se3")
OUTPUTS = ("angles", "rates")
GUIDED_HZ = 50.0
TYPE_MASK_YAW_RATE_IGNORE = 2048  # POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE: p, v, a and yaw used


def _reference(spec: str):
    t = parse_trajectory(spec)
    ref = make_reference(t.name, **t.kwargs)
    return ref, float(ref.nominal_duration_s), 2.0 * math.pi / abs(float(t.kwargs["omega_rad_s"]))


def fly_guided(url: str, spec: str, laps: float, pilot, work: Path) -> dict:
    """GUIDED along the reference; returns the tracking summary of the autopilot's estimate."""
    from sitl_ctl.link.connection import mavlink, open_link
    from sitl_ctl.runtime.outputs import yaw_of

    ref, settle_s, lap_s = _reference(spec)
    duration = settle_s + (laps - 1.0) * lap_s
    link = open_link(url, source_system=255, source_component=190, connect_timeout_s=10.0)
    try:
        link.wait_heartbeat(10.0)
        for mid, hz in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0),
                        (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0)):
            link.set_message_interval(mid, hz)
        pos = link.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 3.0)
        att = link.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 3.0)
        if pos is None or att is None:
            raise RuntimeError("no LOCAL_POSITION_NED / ATTITUDE_QUATERNION from the vehicle")
        p0 = np.array([pos.x, pos.y, pos.z])
        yaw0 = yaw_of(np.array([att.q1, att.q2, att.q3, att.q4]))
        s0 = ref.sample(0.0)

        def target(t: float):
            s = ref.sample(t)
            p = p0 + (s.p - s0.p)
            return mavlink.MAVLink_set_position_target_local_ned_message(
                int(t * 1e3) & 0xFFFFFFFF, link.target_system, link.target_component or 1,
                mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_YAW_RATE_IGNORE, *p.tolist(), *s.v.tolist(), *s.a.tolist(),
                yaw0 + float(s.yaw_rad - s0.yaw_rad), 0.0), p

        link.send(target(0.0)[0])
        pilot.set_mode("GUIDED")
        t0 = time.monotonic()
        next_send = t0
        rows_t, rows_p, rows_d = [], [], []
        while True:
            now = time.monotonic()
            t = now - t0
            if t > duration:
                break
            if now >= next_send:
                link.send(target(t)[0])
                next_send += 1.0 / GUIDED_HZ
            for tr, m in link.recv_nonblocking():
                if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == link.target_system and tr >= t0:
                    rows_t.append(tr - t0)
                    rows_p.append((m.x, m.y, m.z))
                    rows_d.append(target(tr - t0)[1])
            time.sleep(0.002)
    finally:
        try:
            pilot.set_mode("ALT_HOLD")
        finally:
            link.close()
    arrays = {"t_s": np.array(rows_t), "p_ned_m": np.array(rows_p), "p_d": np.array(rows_d)}
    out = work / f"{spec.split(':')[0]}-guided"
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "guided.npz", **arrays)
    return tracking_summary(arrays, horizontal_only=True, settle_s=settle_s)


def fly_ours(url: str, spec: str, laps: float, controller: str, output: str, work: Path, pilot=None,
             alt0: float = math.nan) -> dict:
    """One ``fly``; flown once more when our own loop stalled (the machine's load, not the
    controller: ``fly`` then ends the session as ``stalled``), and then noted."""
    r = _fly_ours_once(url, spec, laps, controller, output, work / "1")
    if r.get("end_reason") == "stalled" and pilot is not None:
        after = _settle(pilot, alt0)
        if after:
            r["note"] += f"; {after}"
            return r
        first = r["note"]
        r = _fly_ours_once(url, spec, laps, controller, output, work / "2")
        r["note"] = (r.get("note") + "; " if r.get("note") else "") + f"flown again after '{first}'"
    return r


def _fly_ours_once(url: str, spec: str, laps: float, controller: str, output: str, work: Path) -> dict:
    from sitl_ctl.runlog import load

    _, settle_s, lap_s = _reference(spec)
    duration = settle_s + (laps - 1.0) * lap_s
    out = work / f"{spec.split(':')[0]}-{controller}-{output}"
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "sitl_ctl.cli", "fly", "--connect", url, "--engage-now", "--stale", "0.5",
           "--controller", controller, "--output", output, "--trajectory", spec, "--duration", f"{duration:.2f}",
           "--log-dir", str(out / "log"), "--json", str(out / "fly.json")]
    if output == "rates":
        cmd += ["--altitude", "hold", "--set-mode"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=duration + 300.0)
    (out / "stdout.txt").write_text(p.stdout + p.stderr)
    d = json.loads((out / "fly.json").read_text()) if (out / "fly.json").exists() else {}
    if d.get("end_reason") != "duration":
        return {"rmse_position_m": None, "max_position_error_m": None, "max_tilt_deg": None,
                "end_reason": d.get("end_reason"), "note": f"{d.get('end_reason')}: {d.get('end_detail')}"}
    arrays, _ = load(out / "log" / "controller.npz")
    r = tracking_summary(arrays, horizontal_only=True, settle_s=settle_s)
    r["overruns"] = d.get("loop", {}).get("overruns")
    return r


def warm_up(controllers, outputs) -> None:
    """Compile (or load from numba's cache) every kernel the flights will run, on the
    embedded vehicle, so that no flight spends its first seconds compiling."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with tempfile.TemporaryDirectory(prefix="guided-vs-ours-warm-") as tmp:
        for c in controllers:
            for o in outputs:
                t0 = time.monotonic()
                subprocess.run([sys.executable, "-m", "sitl_ctl.cli", "fly", "--controller", c, "--output", o,
                                "--duration", "0.5", "--log-dir", str(Path(tmp) / f"{c}-{o}")],
                               capture_output=True, text=True, env=env, timeout=900.0)
                print(f"warm-up {c} {o}: {time.monotonic() - t0:.0f} s", flush=True)


def _settle(pilot, alt0: float) -> str:
    """Until the vehicle hovers in ALT_HOLD, armed, within 1.5 m of the start altitude (20 s).
    If it does not (a flight brought it down), LAND, disarm, take off again as the start did,
    and say so (the row of the flight before gets the note)."""
    try:
        pilot.wait(lambda s: s["mode"] == 2 and s["armed"] and abs(s["alt_m"] - alt0) < 1.5, 20.0,
                   "hovering in ALT_HOLD")
        time.sleep(2.0)
        return ""
    except AssertionError as exc:
        what = str(exc)
    from sitl_ctl.link.ardupilot_flight import land, takeoff

    pilot.run(land, 60.0)
    pilot.throttle_us = None  # the radio's idle: ArduCopter 4.7 arms only there
    time.sleep(1.0)
    pilot.run(takeoff, alt0, ready_timeout_s=20.0)
    pilot.throttle_us = 1500
    time.sleep(0.3)
    pilot.set_mode("ALT_HOLD")
    pilot.wait(lambda s: s["mode"] == 2 and s["armed"] and abs(s["alt_m"] - alt0) < 1.5, 20.0,
               "hovering in ALT_HOLD after the new takeoff")
    time.sleep(2.0)
    return f"afterwards {what.split('(now')[0].strip()}: landed and took off again"


def _write(rows, md: str | None, csv_path: str | None) -> str:
    lines = ["| trajectory | flown by | output | RMSE after lap 1 (m) | max (m) | max tilt (deg) | loop overruns | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['trajectory']}` | {r['flown_by']} | {r['output']} | {_fmt(r['rmse_after_first_lap_m'])} "
                     f"| {_fmt(r['max_m'])} | {_fmt(r['max_tilt_deg'])} | "
                     f"{'-' if r['overruns'] is None else r['overruns']} | {r['note']} |")
    table = "\n".join(lines)
    if md:
        Path(md).write_text(table + "\n")
    if csv_path and rows:
        with open(csv_path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return table


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sitl", default=os.environ.get("SITL_CTL_ARDUCOPTER"),
                    help="DIR with bin/arducopter and params/ (default: $SITL_CTL_ARDUCOPTER)")
    ap.add_argument("--trajectory", action="append", default=None, help=f"repeatable (default: {TRAJECTORIES})")
    ap.add_argument("--controller", action="append", default=None, help=f"repeatable (default: {CONTROLLERS})")
    ap.add_argument("--output", action="append", default=None, choices=OUTPUTS, help="repeatable (default: both)")
    ap.add_argument("--laps", type=float, default=2.0, help="laps flown after the spin-up (>= 1.5; scored: all but the first)")
    ap.add_argument("--guided-only", action="store_true", help="fly ArduPilot GUIDED only")
    ap.add_argument("--no-warm-up", action="store_true", help="skip compiling the kernels first")
    ap.add_argument("--out-md", default=None)
    ap.add_argument("--out-csv", default=None)
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="keep every flight's logs here (GUIDED: guided.npz; ours: fly's log folder)")
    a = ap.parse_args(argv)
    if not a.sitl or not (Path(a.sitl) / "bin" / "arducopter").exists():
        ap.error("--sitl DIR (or SITL_CTL_ARDUCOPTER) must hold bin/arducopter")
    if not (math.isfinite(a.laps) and a.laps >= 1.5):
        ap.error("--laps must be >= 1.5")
    if a.keep and Path(a.keep).exists() and any(Path(a.keep).iterdir()):
        ap.error(f"--keep {a.keep}: not empty")
    for path in (a.out_md, a.out_csv):
        if path and not Path(path).parent.is_dir():
            ap.error(f"{path}: no such directory")
    from sitl_arducopter import _field

    trajs, ctls, outs = a.trajectory or TRAJECTORIES, a.controller or CONTROLLERS, a.output or OUTPUTS
    if a.guided_only:
        ctls = ()
    elif not a.no_warm_up:
        warm_up(ctls, outs)
    rows = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="guided-vs-ours-") as tmp, \
            _field(Path(a.sitl), Path(tmp) / "sitl", 5.0) as f:
        work = Path(a.keep) if a.keep else Path(tmp)
        f.pilot.set_param("GUID_OPTIONS", 8)  # rates: thrust as thrust (ALT_HOLD and GUIDED ignore it)
        alt0 = f.pilot.now()["alt_m"]
        for spec in trajs:
            runs = [("ArduPilot GUIDED (p+v+a targets)", None, None)] + [(c, c, o) for o in outs for c in ctls]
            for label, ctl, output in runs:
                after = _settle(f.pilot, alt0)
                if after and rows:
                    rows[-1]["note"] = (rows[-1]["note"] + "; " if rows[-1]["note"] else "") + after
                    _write(rows, a.out_md, a.out_csv)
                t0 = time.monotonic()
                try:
                    if ctl is None:
                        r = fly_guided(f.ctl_url, spec, a.laps, f.pilot, work)
                        output = "GUIDED"
                    else:
                        r = fly_ours(f.ctl_url, spec, a.laps, ctl, output, work, f.pilot, alt0)
                except Exception as exc:  # one flight failing is a row, not the end of the table
                    r = {"rmse_position_m": None, "note": f"{type(exc).__name__}: {exc}"}
                row = {"trajectory": spec, "flown_by": label, "output": output,
                       "rmse_after_first_lap_m": r.get("rmse_position_m"), "max_m": r.get("max_position_error_m"),
                       "max_tilt_deg": r.get("max_tilt_deg"), "overruns": r.get("overruns"),
                       "note": r.get("note", ""),
                       "wall_s": round(time.monotonic() - t0, 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
                _write(rows, a.out_md, a.out_csv)  # as it goes: a stopped run keeps its rows
        after = _settle(f.pilot, alt0)
        if after and rows:
            rows[-1]["note"] = (rows[-1]["note"] + "; " if rows[-1]["note"] else "") + after
    print(f"total {time.monotonic() - t_start:.0f} s", flush=True)
    print(_write(rows, a.out_md, a.out_csv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
