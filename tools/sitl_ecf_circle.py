#!/usr/bin/env python3
"""The same circle flown on the real ArduCopter SITL twice: on the autopilot's estimate and on
our complementary filter (``--estimator ecf``), and the ratio of the two tracking RMSEs.

Boots one SITL (tests/sitl_arducopter.py: the pilot takes off to 5 m and holds the throttle
at mid in ALT_HOLD), then runs ``sitl-ctl fly --output angles --engage-now --trajectory
circle:radius=5,speed=2`` as a user would, once per estimator (and ``--repeat`` times), and
prints one line per flight and the ratio of the mean RMSEs. The goal is ecf / autopilot <= 2.
Two RMSEs per flight: the one ``fly`` prints (the reference against the session's own
estimate), and the one against the autopilot's EKF position in the session's tlog
(``replay.accuracy.tracking_against_autopilot``), which for ``ecf`` includes our estimate's
own error.

    PYTHONPATH=. nice -n 10 .venv/bin/python tools/sitl_ecf_circle.py --sitl DIR/arducopter-sitl

The SITL is stopped (by its own PID) however the script ends.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]
from sitl_arducopter import _field, fly_cmd, fly_env  # noqa: E402

from sitl_ctl.replay.accuracy import tracking_against_autopilot  # noqa: E402

CIRCLE = "circle:radius=5,speed=2"


def fly(field, out: Path, estimator: str, duration_s: float, trajectory: str = CIRCLE) -> dict:
    """One ``sitl-ctl fly`` on ``field``; the summary JSON (``exit_code`` added)."""
    out.mkdir(parents=True, exist_ok=True)
    js = out / "fly.json"
    cmd = fly_cmd(field.ctl_url, "--log-dir", str(out / "log"), "--json", str(js), "--stale", "0.5",
                  "--engage-now", "--estimator", estimator, "--trajectory", trajectory,
                  "--duration", f"{duration_s:g}")
    p = subprocess.run(cmd, capture_output=True, text=True, env=fly_env(), timeout=duration_s + 90.0)
    (out / "stdout.txt").write_text(p.stdout + p.stderr)
    d = json.loads(js.read_text()) if js.exists() else {}
    d["exit_code"] = p.returncode
    d["log_dir"] = str(out / "log")
    if p.returncode == 0:
        d["against_autopilot"] = tracking_against_autopilot(out / "log")
    else:
        d.setdefault("end_reason", "?")
        d["output"] = (p.stdout + p.stderr)[-2000:]
    return d


def hovering(field) -> None:
    field.pilot.wait(lambda s: s["mode"] == 2 and s["armed"] and s["alt_m"] > 2.0 and s["rc"] is not None
                     and s["rc"][0] == s["rc"][1] == s["rc"][3] == 1500, 10.0, "hovering in ALT_HOLD, released")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sitl", type=Path, required=True, help="DIR with bin/arducopter and params/")
    ap.add_argument("--duration", type=float, default=18.0, help="seconds under control per flight")
    ap.add_argument("--repeat", type=int, default=1, help="flights per estimator (alternating)")
    ap.add_argument("--json", type=Path, default=None, help="write every flight's summary here")
    ap.add_argument("--keep", type=Path, default=None, help="keep the flights' logs in this folder (default: deleted)")
    args = ap.parse_args(argv)
    flights = {"autopilot": [], "ecf": []}
    with tempfile.TemporaryDirectory(prefix="sitl-ecf-circle-") as tmp:
        if args.keep is not None:
            tmp = args.keep
        with _field(args.sitl, Path(tmp) / "sitl", 5.0) as f:
            for k in range(args.repeat):
                for est in ("autopilot", "ecf"):
                    hovering(f)
                    d = fly(f, Path(tmp) / f"{est}-{k}", est, args.duration)
                    flights[est].append(d)
                    num = {k: d.get(k) if isinstance(d.get(k), (int, float)) else float("nan")
                           for k in ("rmse_position_m", "max_position_error_m", "max_tilt_deg")}
                    print(f"{est:9s} exit {d['exit_code']} ({d.get('end_reason')}): rmse "
                          f"{num['rmse_position_m']:.3f} m, max {num['max_position_error_m']:.3f} m, "
                          f"max tilt {num['max_tilt_deg']:.1f} deg" + (
                              "; against the autopilot's position: rmse {rmse_m:.3f} m, max {max_m:.3f} m, "
                              "our estimate {estimate_rms_m:.3f} m rms".format(**d["against_autopilot"])
                              if "against_autopilot" in d else ""), flush=True)
                    if d["exit_code"] != 0:
                        print(d.get("output", ""), file=sys.stderr)
    good = {e: [d for d in v if d["exit_code"] == 0] for e, v in flights.items()}
    if not good["autopilot"] or not good["ecf"]:
        print("a flight failed: no ratio")
        return 1
    mean = {e: sum(d["rmse_position_m"] for d in v) / len(v) for e, v in good.items()}
    mean_ap = {e: sum(d["against_autopilot"]["rmse_m"] for d in v) / len(v) for e, v in good.items()}
    ratio = mean["ecf"] / mean["autopilot"]
    ratio_ap = mean_ap["ecf"] / mean_ap["autopilot"]
    print(f"circle {CIRCLE}, {args.duration:g} s, mean of {args.repeat}: rmse (as fly prints it) autopilot "
          f"{mean['autopilot']:.3f} m, ecf {mean['ecf']:.3f} m, ecf / autopilot = {ratio:.2f}; against the "
          f"autopilot's position: {mean_ap['autopilot']:.3f} m, {mean_ap['ecf']:.3f} m, ratio {ratio_ap:.2f} (goal <= 2)")
    if args.json is not None:
        args.json.write_text(json.dumps({"flights": flights, "mean_rmse_m": mean, "ratio": ratio,
                                         "mean_rmse_against_autopilot_m": mean_ap, "ratio_against_autopilot": ratio_ap},
                                        indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
