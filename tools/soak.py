"""A long lockstep flight on the embedded vehicle: memory growth, overruns, every log readable.

    PYTHONPATH=. .venv/bin/python tools/soak.py --minutes 60

One session (two-step, circle, angles, 100 Hz, lockstep: the vehicle in its own process
steps only when we answer, so the flight runs as fast as the two cores allow and a loaded
machine changes only the wall time) for ``--minutes`` of simulated time. Every
``--sample-s`` simulated seconds a tick hook (``SessionOptions.tick_hook``) records this
process's resident set size (/proc/self/status VmRSS) and, with ``--tracemalloc``, the
Python heap (tracemalloc's current size; it slows the flight down). Growth is reported from
the first sample after the warm-up minute to the last, and per simulated hour; the peak RSS
(VmHWM) once the session has returned includes the final save of the logs.

At the end every log is read back: controller.npz (``runlog.load``: one row per tick),
the tlog (``replay.tlog.TlogReader``: frames, damage counters) and session.json.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path


def rss_mb(field: str = "VmRSS") -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def soak(minutes: float, sample_s: float, log_dir: Path, use_tracemalloc: bool, say=None) -> dict:
    from sitl_ctl import runlog
    from sitl_ctl.replay.tlog import TlogReader
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import Session, SessionOptions
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    samples: list[tuple[float, float, float]] = []  # (simulated s since engage, RSS MB, heap MB)
    next_sample = [0.0]
    t_wall0 = [None]

    def hook(sess, res):
        el = res.row["t_s"] - sess.pipeline.t_engage_s
        if el >= next_sample[0]:
            next_sample[0] += sample_s
            heap = tracemalloc.get_traced_memory()[0] / 2**20 if use_tracemalloc else float("nan")
            samples.append((el, rss_mb(), heap))
            if t_wall0[0] is None:
                t_wall0[0] = time.monotonic()
            if say is not None:
                say(f"  t {el / 60:6.1f} min  RSS {samples[-1][1]:.1f} MB  overruns {sess.ticker.stats.overruns}  "
                    f"wall {time.monotonic() - t_wall0[0]:.0f} s")

    if use_tracemalloc:
        tracemalloc.start()
    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0,
                                        start_mode="ALT_HOLD")).start()
    t0 = time.monotonic()
    try:
        cfg = PipelineConfig(controller="two-step", trajectory="circle", time_base="lockstep")
        opts = SessionOptions(url=veh.url, pipeline=cfg, log_dir=log_dir, engage_now=True, set_mode=True,
                              duration_s=minutes * 60.0, stream_check_s=0.5, tick_hook=hook)
        res = asyncio.run(Session(opts).run())
        peak = rss_mb("VmHWM")  # before the reads below: the flight and its final save
    finally:
        veh.stop()
    wall = time.monotonic() - t0
    arrays, meta = runlog.load(res.controller_log)
    rd = TlogReader(res.tlog)
    n_tlog = sum(1 for _ in rd)
    summary = json.loads((Path(res.log_dir) / "session.json").read_text())
    after = [s for s in samples if s[0] >= 60.0] or samples
    span_h = max((after[-1][0] - after[0][0]) / 3600.0, 1e-9)
    growth = after[-1][1] - after[0][1]
    heap_growth = after[-1][2] - after[0][2]
    return {"minutes": minutes, "end_reason": res.end_reason, "detail": res.detail, "ticks": res.ticks,
            "wall_s": round(wall, 1), "speed_x": round(res.ticks / 100.0 / wall, 2),
            "overruns": res.loop.get("overruns"), "rmse_m": res.tracking.get("rmse_position_m"),
            "rss_first_mb": round(after[0][1], 1), "rss_last_mb": round(after[-1][1], 1),
            "rss_growth_mb": round(growth, 1), "rss_growth_mb_per_h": round(growth / span_h, 1),
            "rss_peak_mb": round(peak, 1),
            "heap_growth_mb": round(heap_growth, 2) if use_tracemalloc else None,
            "controller_rows": int(len(arrays["t_s"])), "controller_meta_end": meta.get("end_reason"),
            "tlog_messages": n_tlog, "tlog_bad_frames": rd.stats.bad_frames,
            "session_json_end": summary.get("end_reason"),
            "logs_readable": (len(arrays["t_s"]) == res.ticks and meta.get("end_reason") == res.end_reason
                              and n_tlog > 0 and rd.stats.bad_frames == 0
                              and summary.get("end_reason") == res.end_reason)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes of flight")
    ap.add_argument("--sample-s", type=float, default=60.0, help="memory sample period, simulated s")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace the Python heap (slower)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        r = soak(a.minutes, a.sample_s, Path(tmp) / "soak", a.tracemalloc,
                 say=lambda s: print(s, file=sys.stderr, flush=True))
    print(f"soak: {r['minutes']:g} simulated min, lockstep, two-step circle: ended {r['end_reason']} "
          f"({r['detail']}), {r['ticks']} ticks in {r['wall_s']} s wall ({r['speed_x']}x real time)")
    print(f"  RSS {r['rss_first_mb']} -> {r['rss_last_mb']} MB after the first minute: {r['rss_growth_mb']:+} MB "
          f"({r['rss_growth_mb_per_h']:+} MB per simulated hour), peak {r['rss_peak_mb']} MB "
          f"with the final save"
          + ("" if r["heap_growth_mb"] is None else f"; Python heap {r['heap_growth_mb']:+} MB"))
    print(f"  overruns {r['overruns']}, RMSE {r['rmse_m']:.3f} m")
    print(f"  logs: controller.npz {r['controller_rows']} rows (end {r['controller_meta_end']}), tlog "
          f"{r['tlog_messages']} messages, {r['tlog_bad_frames']} bad frames, session.json end "
          f"{r['session_json_end']}: {'all readable' if r['logs_readable'] else 'NOT all readable'}")
    return 0 if r["logs_readable"] and r["end_reason"] == "duration" else 1


if __name__ == "__main__":
    sys.exit(main())
