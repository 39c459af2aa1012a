"""Speed-up of compare's runs from 1 to 2 Dask workers, and Dask's per-run overhead against
the local loop (``sitl_ctl.cluster.run_all(..., inline=True)``), on this machine.

    PYTHONPATH=. .venv/bin/python tools/bench_cluster.py --duration 10

The runs are ``sitl-ctl compare``'s grid (4 controllers x 3 tasks x 3 conditions = 36 runs of
``--duration`` simulated seconds). Each configuration first warms up (one run per worker, so
every process has loaded the compiled kernels: a cost paid once per worker, reported apart),
then times the whole grid, ``--repeat`` times, the three configurations interleaved (the
fastest of each is kept: work of others on the cores only ever slows a timing down):

- local loop: the grid in this process, one run after another;
- Dask, 1 worker and 2 workers: a local cluster on loopback (start-up timed apart).

per-run overhead = (Dask 1 worker's wall - local loop's wall) / runs: what sending a run to a
worker and its result back costs, on top of the run. The numbers of every run must be the same
in the three configurations (checked, and printed). The machine's load average is printed
too: with other work on the cores, the speed-up is what it was then, not a constant.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from sitl_ctl import cluster
from sitl_ctl import compare as C


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def main(argv=None) -> int:
    from dask.distributed import Client

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run (10)")
    ap.add_argument("--repeat", type=int, default=3, help="timings of each configuration, interleaved; the "
                                                          "fastest is kept (other work on the cores only slows)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    cases = C.cases_for(C.CONTROLLERS, list(C.Task), list(C.Condition), a.duration, a.seed)
    # one short run per controller kind (its kernels), per worker
    warm = [C.Case(c, C.Task.CIRCLE, C.Condition.NOMINAL, 0.5, 0) for c in C.CONTROLLERS]
    n = len(cases)
    print(f"bench_cluster: {n} runs of {a.duration:g} s (compare's grid), {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f} at the start; best of {a.repeat}", flush=True)
    for w in warm:
        C.run_case(w)
    clusters, clients = {}, {}
    try:
        for workers in (1, 2):
            clusters[workers], t_start = timed(cluster.local_cluster, workers)
            clients[workers] = Client(clusters[workers], set_as_default=False)
            clients[workers].wait_for_workers(workers)
            addr = clusters[workers].scheduler_address
            _, t_warm = timed(cluster.run_all, C.run_case, [w for w in warm for _ in range(workers)], scheduler=addr)
            _, t_empty = timed(cluster.run_all, abs, list(range(n)), scheduler=addr)
            print(f"Dask {workers} worker(s): cluster start {t_start:.1f} s, warm-up (kernels loaded in each worker) "
                  f"{t_warm:.1f} s, an empty task's round trip {t_empty / n * 1e3:.1f} ms", flush=True)
        walls: dict[str, list[float]] = {"local": [], "1": [], "2": []}
        results = {}
        for _ in range(a.repeat):
            results["local"], t = timed(cluster.run_all, C.run_case, cases, inline=True)
            walls["local"].append(t)
            for workers in (1, 2):
                results[str(workers)], t = timed(cluster.run_all, C.run_case, cases,
                                                 scheduler=clusters[workers].scheduler_address, on_error=C.failed_case)
                walls[str(workers)].append(t)
    finally:
        for c in clients.values():
            c.close()
        for c in clusters.values():
            c.close()
    best = {k: min(v) for k, v in walls.items()}
    for k, label in (("local", "local loop:     "), ("1", "Dask 1 worker: "), ("2", "Dask 2 workers:")):
        print(f"{label} {best[k]:7.2f} s wall, {best[k] / n * 1e3:7.1f} ms per run "
              f"(all: {', '.join(f'{t:.2f}' for t in walls[k])} s)")
    same = all((x.rmse_position_m, x.max_tilt_deg, x.error) == (y.rmse_position_m, y.max_tilt_deg, y.error)
               for k in ("1", "2") for x, y in zip(results["local"], results[k]))
    speedup = best["1"] / best["2"]
    overhead_ms = (best["1"] - best["local"]) / n * 1e3
    print(f"speed-up 1 -> 2 workers: {speedup:.2f}x; per-run overhead of Dask against the local loop: "
          f"{overhead_ms:.1f} ms ({100.0 * overhead_ms / (best['local'] / n * 1e3):.1f} % of a run); "
          f"same numbers in all three: {same}; load average {os.getloadavg()[0]:.2f} at the end")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
