"""Many independent runs, on Dask or in this process.

``run_all(fn, items)`` calls ``fn(item)`` for every item and returns the results in the order
of ``items``. Where it runs:

- ``scheduler="tcp://HOST:PORT"``: an existing Dask cluster (its workers must be able to
  import ``sitl_ctl``, the same version as here);
- otherwise, with ``inline=False`` (what ``compare`` and ``sweep`` do by default): a Dask
  local cluster started for the call, ``workers`` processes of one thread each, scheduler and
  workers on loopback (127.0.0.1), no dashboard (only the scheduler's health and metrics
  HTTP endpoint, on loopback too), closed again at the end;
- ``inline=True``: a plain loop in this process, no Dask (debugging, and the baseline of the
  per-run overhead, ``tools/bench_cluster.py``).

Every run is independent and carries its own seed, so where it ran never changes a number.
A run whose ``fn`` raised, or whose worker died (Dask retries a task whose worker was lost,
then gives up), becomes ``on_error(item, exc)``, a result like the others: one bad run never
takes the rest with it. Dask is the ``sweep`` extra (``pip install 'sitl-ctl[sweep]'``);
the runtime does not need it.
"""
from __future__ import annotations

import logging
import os
import warnings
from typing import Any, Callable, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")

SWEEP_HINT = "pip install 'sitl-ctl[sweep]' (in a checkout: .venv/bin/pip install -e '.[sweep]')"
LOOPBACK = "127.0.0.1"


class ClusterUnreachable(RuntimeError):
    """No Dask scheduler answered at the address given."""


def default_workers() -> int:
    return min(2, os.cpu_count() or 1)


def require_dask() -> None:
    """Fail now, before any work, when Dask's distributed scheduler is not installed."""
    from sitl_ctl.extras import require

    require("distributed", "running on Dask (--jobs, --scheduler)", hint=SWEEP_HINT)


def where(scheduler: str | None, workers: int, inline: bool) -> str:
    """One phrase for the progress line: where the runs go."""
    if inline:
        return "this process (no Dask)"
    if scheduler:
        return f"the Dask cluster at {scheduler}"
    return f"a local Dask cluster of {workers} worker(s)"


def local_cluster(workers: int):
    """A Dask local cluster on loopback: ``workers`` processes, one thread each (the runs are
    CPU-bound Python; threads would share one interpreter lock), no dashboard."""
    from dask.distributed import LocalCluster

    with warnings.catch_warnings():
        # The scheduler's small HTTP server (health, metrics) tries port 8787 and takes a free
        # one when another cluster on this machine has it: nothing to tell the user.
        warnings.filterwarnings("ignore", message=r"Port \d+ is already in use", category=UserWarning)
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host=LOOPBACK,
                            dashboard_address=None, silence_logs=logging.ERROR)


def run_all(fn: Callable[[T], R], items: Sequence[T], *, scheduler: str | None = None, workers: int = 2,
            inline: bool = False, progress: Callable[[int, int, T, R], None] | None = None,
            on_error: Callable[[T, BaseException], R] | None = None, connect_timeout_s: float = 10.0) -> list[R]:
    """``[fn(item) for item in items]``, on Dask unless ``inline``; see the module docstring.

    ``progress(done, total, item, result)`` is called in this process as each run finishes
    (in the order they finish). Without ``on_error`` a failed run raises.
    """
    items = list(items)
    results: list[Any] = [None] * len(items)
    if inline:
        for i, item in enumerate(items):
            try:
                results[i] = fn(item)
            except Exception as exc:
                if on_error is None:
                    raise
                results[i] = on_error(item, exc)
            if progress:
                progress(i + 1, len(items), item, results[i])
        return results
    if workers < 1 and not scheduler:
        raise ValueError(f"workers must be >= 1, got {workers}")
    require_dask()
    from dask.distributed import Client, as_completed

    cluster = None if scheduler else local_cluster(workers)
    try:
        try:
            client = Client(scheduler or cluster, set_as_default=False, timeout=f"{connect_timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise ClusterUnreachable(f"no Dask scheduler answered at {scheduler} within {connect_timeout_s:g} s "
                                     f"({type(exc).__name__}: {exc})") from None
        with client:
            # pure=False: two equal items are still two runs (and a rerun is a rerun)
            futures = client.map(fn, items, pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            done = 0
            for fut in as_completed(futures, loop=client.loop):
                i = index[fut.key]
                if fut.status == "error":
                    exc = fut.exception()
                    if on_error is None:
                        raise exc
                    results[i] = on_error(items[i], exc)
                else:
                    results[i] = fut.result()
                fut.release()
                done += 1
                if progress:
                    progress(done, len(items), items[i], results[i])
    finally:
        if cluster is not None:
            cluster.close()
    return results
