"""Start-up, whole-tick and replay speed of one or more source trees, measured in one run.

    python tools/speed_compare.py [--rounds 5] TREE [TREE ...]

Each TREE is a checkout of this project (the directory holding ``sitl_ctl/``). For every
round and every tree, in turn (so that a change in the machine's load falls on all of them
alike), it measures in fresh subprocesses:

* ``help_s``        wall time of ``sitl-ctl --help``;
* ``replay_fly_s``  wall time of a whole ``sitl-ctl replay`` of a 2 s ``fly`` log (lockstep,
  the embedded vehicle; flown once per tree before the rounds), and its CPU time (a second
  run), which a loaded machine disturbs less;
* ``replay_sitl``   ``replay_file`` of tests/data/arducopter_sitl_flight.tlog with 100 Hz ticks
  (``--ticks rate``): wall and CPU time and times real time, the process warmed by a first
  replay;
* ``tick_us``       ``sitl_ctl.bench.bench_tick``: one whole tick bytes -> bytes (median).

and prints the median of each over the rounds. Bytecode is cached under a private
``PYTHONPYCACHEPREFIX`` (as an installed package has it), warmed before the first round.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_INNER = r'''
import json, sys, time
from sitl_ctl.bench import bench_tick
from sitl_ctl.replay.engine import replay_file
log = sys.argv[1]
replay_file(log, ticks="rate", rate_hz=100.0)  # warm: the compiled kernels loaded once
t0, c0 = time.perf_counter(), time.process_time()
res = replay_file(log, ticks="rate", rate_hz=100.0)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
tick = bench_tick(2000)
print(json.dumps({"replay_sitl_wall_s": wall, "replay_sitl_cpu_s": cpu, "replay_sitl_rt": res["log_duration_s"] / wall,
                  "replay_sitl_ticks": res["ticks"], "tick_us": tick["median_us"],
                  "tick_parts_us": tick["parts_median_us"]}))
'''


def _env(tree: Path, cache: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env["PYTHONPYCACHEPREFIX"] = str(cache)
    return env


def _timed(cmd, env, cwd) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))}: rc {r.returncode}: {r.stderr[-2000:]}")
    return time.perf_counter() - t0


def _cpu(cmd, env, cwd) -> float:
    """CPU seconds (user + system) of a child process: less at the mercy of the load than wall time."""
    before = os.times()
    subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, check=True)
    after = os.times()
    return (after.children_user - before.children_user) + (after.children_system - before.children_system)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trees", nargs="+", type=Path)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    py = sys.executable
    work = Path(tempfile.mkdtemp(prefix="speed_compare_"))
    sitl_log = Path(__file__).resolve().parents[1] / "tests" / "data" / "arducopter_sitl_flight.tlog"
    trees = [t.resolve() for t in a.trees]
    envs, fly_logs = {}, {}
    for k, tree in enumerate(trees):
        envs[tree] = _env(tree, work / f"pyc{k}")
        d = work / f"fly{k}"
        _timed([py, "-m", "sitl_ctl.cli", "fly", "--duration", "2", "--log-dir", str(d)], envs[tree], work)
        fly_logs[tree] = next(d.glob("*.tlog"))
        _timed([py, "-m", "sitl_ctl.cli", "replay", str(fly_logs[tree])], envs[tree], work)  # warm caches
    rows: dict[Path, list[dict]] = {t: [] for t in trees}
    for rnd in range(a.rounds):
        for tree in trees:
            env = envs[tree]
            r = {"help_s": _timed([py, "-m", "sitl_ctl.cli", "--help"], env, work),
                 "replay_fly_s": _timed([py, "-m", "sitl_ctl.cli", "replay", str(fly_logs[tree])], env, work),
                 "replay_fly_cpu_s": _cpu([py, "-m", "sitl_ctl.cli", "replay", str(fly_logs[tree])], env, work)}
            out = subprocess.run([py, "-c", _INNER, str(sitl_log)], env=env, cwd=work, capture_output=True,
                                 text=True, check=True).stdout
            r.update(json.loads(out.strip().splitlines()[-1]))
            rows[tree].append(r)
            print(f"round {rnd + 1} {tree}: " + ", ".join(f"{k} {v:.4g}" for k, v in r.items()
                                                          if isinstance(v, (int, float))), flush=True)
    summary = {}
    print(f"\nmedians over {a.rounds} rounds (load {os.getloadavg()[0]:.2f} at the end):")
    for tree in trees:
        keys = [k for k, v in rows[tree][0].items() if isinstance(v, (int, float))]
        med = {k: statistics.median(r[k] for r in rows[tree]) for k in keys}
        parts = {k: statistics.median(r["tick_parts_us"][k] for r in rows[tree]) for k in rows[tree][0]["tick_parts_us"]}
        summary[str(tree)] = {**med, "tick_parts_us": parts}
        print(f"  {tree}:")
        print(f"    sitl-ctl --help {med['help_s']:.3f} s; replay of a 2 s fly log {med['replay_fly_s']:.3f} s "
              f"({med['replay_fly_cpu_s']:.3f} s of CPU)")
        print(f"    whole tick bytes->bytes {med['tick_us']:.1f} us (parse / on_message / tick / pack: "
              + " / ".join(f"{v:.1f}" for v in parts.values()) + " us)")
        print(f"    replay of the ArduCopter SITL tlog at 100 Hz ticks: {med['replay_sitl_wall_s']:.3f} s, "
              f"{med['replay_sitl_rt']:.0f}x real time ({med['replay_sitl_ticks']:.0f} ticks; "
              f"{med['replay_sitl_cpu_s']:.3f} s of CPU)")
    if a.json:
        a.json.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
