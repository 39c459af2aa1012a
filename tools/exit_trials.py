"""Every way out of a flight, N times each, on the embedded vehicle: is control handed back?

    PYTHONPATH=. .venv/bin/python tools/exit_trials.py --trials 100

Each trial flies a lockstep session (two-step, hover, angles) on the embedded vehicle
(in-process thread), lets it run 100 ticks (1 s), then ends it by one path:

    switch      the pilot's engage switch low
    sigint, sigterm, sighup   the signal sent to this process
    link_loss   the vehicle's socket closed (the vehicle is gone)
    stale       the vehicle stops streaming LOCAL_POSITION_NED
    tracking    a 5 m step at 1 s with --max-error 0.5 m (the divergence/tracking-error failsafe)
    exception   an exception raised in the tick (``SessionOptions.tick_hook``)

A trial passes when (1) the session ends with that path's reason, (2) the first message we
sent after our last command is the release (RC_CHANNELS_OVERRIDE 0 on the channels we drove:
in lockstep every message we send is one vehicle tick, so the release reached the vehicle
within one tick), (3) on the vehicle the overrides are released at the end (roll, pitch, yaw
back to the pilot's radio) -- not checkable for link_loss, where the vehicle is gone: there
the release must have been sent -- and (4) both logs read back (controller.npz with one row
per tick, the tlog through pymavlink). Prints k/N per path.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

PATHS = ("switch", "sigint", "sigterm", "sighup", "link_loss", "stale", "tracking", "exception")
_REASON = {"switch": "switch", "sigint": "sigint", "sigterm": "sigterm", "sighup": "sighup", "link_loss": "link_lost",
           "stale": "stale_stream", "tracking": "tracking_error", "exception": "exception"}


def _vehicle():
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    return EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0,
                                         start_mode="ALT_HOLD"), mode="thread").start()


def _options(veh, log_dir: Path, path: str):
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import SessionOptions

    cfg = {"controller": "two-step", "trajectory": "hover", "time_base": "lockstep"}
    kw = {}
    if path == "tracking":
        # a 5 m step at 1 s: the error passes 0.5 m only then (the vehicle is reused, and may
        # still drift a little from the trial before)
        cfg.update(trajectory="step", trajectory_kw={"end_ned_m": [5.0, 0.0, -1.0], "duration_s": 0.5,
                                                     "t_start_s": 1.0})
        kw["max_error_m"] = 0.5
    if path == "exception":
        def hook(sess, res):
            if sess.ticks >= 100:
                raise RuntimeError("exit trial: exception in the tick")
        kw["tick_hook"] = hook
    if path == "link_loss":
        kw["lockstep_timeout_s"] = 0.5
    return SessionOptions(url=veh.url, pipeline=PipelineConfig(**cfg), log_dir=log_dir, engage_now=path != "switch",
                          engage_timeout_s=30.0, set_mode=True, stream_check_s=0.5, duration_s=60.0, **kw)


def _tlog_release_first(tlog: str) -> tuple[bool, int]:
    """(the first message we sent after our last command was the release, releases sent)."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(tlog)
    ours = []
    while (m := mlog.recv_match()) is not None:
        if m.get_type() != "BAD_DATA" and m.get_srcSystem() == 255 and m.get_type() in (
                "RC_CHANNELS_OVERRIDE", "TIMESYNC", "SET_ATTITUDE_TARGET"):
            ours.append(m)
    rel = [i for i, m in enumerate(ours) if m.get_type() == "RC_CHANNELS_OVERRIDE"
           and (m.chan1_raw, m.chan2_raw) == (0, 0)]
    if not rel:
        return False, 0
    first = rel[0]
    cmds_before = [i for i, m in enumerate(ours[:first]) if m.get_type() == "RC_CHANNELS_OVERRIDE"]
    return bool(cmds_before) and cmds_before[-1] == first - 1, len(rel)


def trial(path: str, log_dir: Path, veh=None) -> tuple[bool, str]:
    """One trial; (passed, what failed)."""
    from sitl_ctl import runlog
    from sitl_ctl.runtime.session import Session

    own = veh is None or path == "link_loss"
    if own:
        veh = _vehicle()
    sim = veh.server.sim
    lpn = None
    try:
        s = Session(_options(veh, log_dir, path))

        async def main():
            task = asyncio.ensure_future(s.run())
            if path == "switch":
                while s.phase.value != "wait" and not task.done():
                    await asyncio.sleep(0.005)
                sim.pilot.set_engage(True)
            while s.ticks < 100 and not task.done():
                await asyncio.sleep(0.002)
            if path == "switch":
                sim.pilot.set_engage(False)
            elif path in ("sigint", "sigterm", "sighup"):
                os.kill(os.getpid(), {"sigint": signal.SIGINT, "sigterm": signal.SIGTERM,
                                      "sighup": signal.SIGHUP}[path])
            elif path == "link_loss":
                veh.stop()
            elif path == "stale":
                nonlocal lpn
                from sitl_ctl.link.connection import mavlink

                lpn = list(sim.streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED])
                sim.streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED][0] = 0.0
            return await task

        res = asyncio.run(main())
        why = []
        if res.end_reason != _REASON[path]:
            why.append(f"ended {res.end_reason} ({res.detail})")
        first, n_rel = _tlog_release_first(res.tlog)
        if not first:
            why.append("the first message after our last command was not the release")
        if path == "link_loss":
            if res.releases_sent < 1:
                why.append("no release sent")
        elif not all(sim.rc_override[c - 1] == 0 for c in (1, 2, 4)):
            why.append(f"vehicle still overridden: {sim.rc_override[:4]}")
        arrays, meta = runlog.load(res.controller_log)
        if meta.get("end_reason") != res.end_reason or len(arrays["t_s"]) != res.ticks or res.ticks < 100:
            why.append(f"controller log: {len(arrays['t_s'])} rows for {res.ticks} ticks")
        return not why, "; ".join(why)
    finally:
        if lpn is not None:
            from sitl_ctl.link.connection import mavlink

            sim.streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED][:] = lpn
        sim.pilot.set_engage(False)
        if own:
            veh.stop()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100, help="trials per path")
    ap.add_argument("--paths", default=",".join(PATHS), help="comma-separated subset of " + ",".join(PATHS))
    a = ap.parse_args(argv)
    paths = [p for p in a.paths.split(",") if p]
    bad = sorted(set(paths) - set(PATHS))
    if bad:
        ap.error(f"unknown path(s): {', '.join(bad)}")
    rows = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        veh = _vehicle()
        try:
            for path in paths:
                ok, fails, tp = 0, [], time.monotonic()
                for k in range(a.trials):
                    passed, why = trial(path, Path(tmp) / f"{path}-{k}", veh)
                    ok += passed
                    if not passed and len(fails) < 3:
                        fails.append(why)
                rows.append((path, ok, a.trials, time.monotonic() - tp, fails))
                print(f"  {path:10s} {ok}/{a.trials}  ({time.monotonic() - tp:.0f} s)", file=sys.stderr, flush=True)
        finally:
            veh.stop()
    print(f"exit_trials: {a.trials} trials per path on the embedded vehicle (lockstep, two-step, hover, angles), "
          f"{time.monotonic() - t0:.0f} s")
    print(f"| {'path':10s} | released within one tick, logs readable |")
    print(f"|{'-' * 12}|{'-' * 41}|")
    for path, ok, n, _dt, _f in rows:
        print(f"| {path:10s} | {f'{ok}/{n}':39s} |")
    for path, ok, n, _dt, fails in rows:
        for f in fails:
            print(f"  {path} FAIL: {f}")
    return 0 if all(ok == n for _, ok, n, _, _ in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
