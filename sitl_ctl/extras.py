"""Optional packages: what needs them, and one clear error when they are missing.

The runtime (fly, replay, simulate with RK4, inertia from numbers or a record, bench) needs
numpy, numba, pymavlink and click only. Figures need matplotlib, scipy's integrators need
scipy: both come with the ``analysis`` extra (``pip install 'sitl-ctl[analysis]'``).
"""
from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

import click

ANALYSIS_HINT = "pip install 'sitl-ctl[analysis]' (in a checkout: .venv/bin/pip install -e '.[analysis]')"


class MissingExtra(click.ClickException):
    """An optional package that the asked-for work needs is not installed."""


def require(module: str, purpose: str) -> None:
    """Fail now, before any work, when ``module`` cannot be imported for ``purpose``."""
    top = module.split(".")[0]
    try:
        found = importlib.util.find_spec(top) is not None
    except ImportError:
        found = False
    if not found:
        raise MissingExtra(f"{purpose} needs {top}, which is not installed: {ANALYSIS_HINT}")


def load(module: str, purpose: str) -> ModuleType:
    """Import ``module`` (e.g. "scipy.integrate") for ``purpose`` or raise MissingExtra."""
    require(module, purpose)
    return importlib.import_module(module)
