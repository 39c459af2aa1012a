"""Plug-in contracts of the pipeline: one method each (pure kernels behind thin stateful shells).

The estimator, the controllers and the mixer never know which world they run in (a MAVLink
link, a tlog replay or the offline simulator); these Protocols are the seam.
"""
from __future__ import annotations

from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from sitl_ctl.records import ControlOutput, ReferenceSample, VehicleState


@runtime_checkable
class Reference(Protocol):
    """A desired trajectory with analytic derivatives up to P_d'''' (Assumption 2)."""

    def sample(self, t_s: float) -> ReferenceSample: ...


@runtime_checkable
class Controller(Protocol):
    """A position controller: state + reference -> thrust, torque, desired attitude, rates.

    ``theta`` is the vector of adaptive estimates (empty for a non-adaptive law).
    ``law`` is the pure kernel: it returns the output and d(theta)/dt without changing
    anything, so the simulator can integrate theta with the plant (continuous mode).
    ``step`` is the sampled shell: it calls ``law``, advances theta by ``dt_s`` and keeps
    it inside its bounds (projection), then returns the output.
    ``thrust_n`` given (not None) is thrust from outside, the pilot's throttle in the
    semi-automatic mode; then only the horizontal part of mu_d shapes Q_d.
    """

    name: str
    theta: np.ndarray

    def reset(self, state: VehicleState, ref: ReferenceSample) -> None: ...

    def law(
        self,
        t_s: float,
        state: VehicleState,
        ref: ReferenceSample,
        theta: np.ndarray,
        thrust_n: float | None = None,
    ) -> tuple[ControlOutput, np.ndarray]: ...

    def project(self, theta: np.ndarray) -> np.ndarray: ...

    def step(
        self,
        t_s: float,
        state: VehicleState,
        ref: ReferenceSample,
        dt_s: float,
        thrust_n: float | None = None,
    ) -> ControlOutput: ...


@runtime_checkable
class Source(Protocol):
    """Yields measurement records (ImuSample, MagSample, GpsSample, ...) in time order."""

    def __iter__(self) -> Iterator[object]: ...
