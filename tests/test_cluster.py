"""sitl_ctl.cluster: many runs on a real Dask cluster on loopback, or in this process."""
import pytest

from cluster_helpers import failed, square, square_or_die, square_or_raise
from sitl_ctl import cluster


def test_inline_keeps_order_reports_progress_and_turns_errors_into_results():
    seen = []
    out = cluster.run_all(square_or_raise, range(5), inline=True, on_error=failed,
                          progress=lambda d, n, item, r: seen.append((d, n, item)))
    assert out == [0, 1, 4, ("failed", 3, "RuntimeError", "three is bad"), 16]
    assert seen == [(i + 1, 5, i) for i in range(5)]
    with pytest.raises(RuntimeError, match="three is bad"):
        cluster.run_all(square_or_raise, range(5), inline=True)


def test_on_the_loopback_cluster_results_are_in_order_and_errors_are_results(dask_scheduler):
    assert dask_scheduler.startswith("tcp://127.0.0.1:")
    seen = []
    out = cluster.run_all(square_or_raise, list(range(8)), scheduler=dask_scheduler, on_error=failed,
                          progress=lambda d, n, item, r: seen.append(d))
    assert out == [0, 1, 4, ("failed", 3, "RuntimeError", "three is bad"), 16, 25, 36, 49]
    assert sorted(seen) == list(range(1, 9))
    # equal items are still separate runs (pure=False)
    assert cluster.run_all(square, [2, 2, 2], scheduler=dask_scheduler) == [4, 4, 4]


def test_a_worker_that_dies_is_a_result_not_a_crash(dask_scheduler):
    out = cluster.run_all(square_or_die, [0, 1, 2, 3], scheduler=dask_scheduler, on_error=failed)
    assert out[2][:3] == ("failed", 2, "KilledWorker")
    # a finished result still held by the dying worker may be lost with it (and, with no
    # retries allowed here, reported so): every other item is its value or such a row
    for i in (0, 1, 3):
        assert out[i] == i * i or out[i][:3] == ("failed", i, "KilledWorker"), out[i]
    # and the cluster goes on (the nanny restarted the worker)
    assert cluster.run_all(square, [0, 1, 2, 3], scheduler=dask_scheduler) == [0, 1, 4, 9]


def test_bad_worker_count():
    with pytest.raises(ValueError, match="workers"):
        cluster.run_all(square, [1], workers=0)


def test_no_scheduler_at_the_address_is_one_clear_error():
    # port 9 (discard) on loopback: nothing listens there
    with pytest.raises(cluster.ClusterUnreachable, match="no Dask scheduler answered at tcp://127.0.0.1:9"):
        cluster.run_all(square, [1], scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0)


def test_the_default_starts_a_local_cluster():
    assert cluster.run_all(square, [1, 2, 3], workers=1) == [1, 4, 9]
    assert cluster.where(None, 1, False) == "a local Dask cluster of 1 worker(s)"


def test_missing_dask_is_one_clear_error(monkeypatch):
    import importlib.util

    from sitl_ctl.extras import MissingExtra

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "distributed" else real(name, *a))
    with pytest.raises(MissingExtra, match=r"sitl-ctl\[sweep\]"):
        cluster.run_all(square, [1], workers=1)
    assert cluster.run_all(square, [3], inline=True) == [9]  # --inline needs no Dask
