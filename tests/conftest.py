"""Suite-wide settings.

Hypothesis is derandomized (its examples come from a fixed seed per test), so a run is
reproducible on any machine, as every other random generator in these tests is seeded.
"""
from hypothesis import settings

pytest_plugins = ["sitl_arducopter", "sitl_px4"]  # real SITL fixtures (SITL_CTL_ARDUCOPTER, SITL_CTL_PX4)

settings.register_profile("sitl_ctl", derandomize=True, print_blob=True)
settings.load_profile("sitl_ctl")


import pytest


@pytest.fixture(scope="session")
def dask_scheduler():
    """A real Dask cluster for the tests that need one: a scheduler and two worker processes
    (one thread each) on loopback, started once and shared; its address ("tcp://127.0.0.1:PORT")
    is what ``--scheduler`` takes. A worker killed by a test is restarted by its nanny; a task
    whose worker dies is not retried (allowed-failures 0), so such a test stays short; a
    worker is sent only the task it runs (worker-saturation 1.0, one thread)."""
    import dask
    from dask.distributed import LocalCluster

    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None)
        try:
            yield cluster.scheduler_address
        finally:
            cluster.close()
