"""Functions the tests send to Dask workers (importable there: pytest puts tests/ on sys.path,
and the workers are spawned with the same path)."""
import os


def square(x):
    return x * x


def square_or_raise(x):
    if x == 3:
        raise RuntimeError("three is bad")
    return x * x


def square_or_die(x):
    """The worker process running item 2 dies (as one killed by the OOM killer would)."""
    if x == 2:
        os._exit(13)
    return x * x


def failed(item, exc):
    return ("failed", item, type(exc).__name__, str(exc))
