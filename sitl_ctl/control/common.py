"""What the four controllers share: the option Enums (from the registry) as values, the kernels' input record, the thrust
argument and reading a kernel's output record.

How a controller is laid out (two_step.py, four_step.py, cascade.py, se3.py):

- ``<Name>Params``: a numpy structured dtype of the gains and fixed settings, filled once at
  construction; ``<Name>Memory``: the shell's state (adaptive estimates theta, filters, PID
  integrators), updated in place by the kernel in the sampled step. Numba reads both by field
  name (``P.k2[i]``, ``M.theta[i]``).
- ``<name>_kernel(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n,
  theta, P, M, dt)``: the arguments are the fields of VehicleState and ReferenceSample in
  their order, the given thrust, theta and the two records. It checks the input
  (domain.check_inputs), evaluates the law, and with dt > 0 advances M (the sampled step);
  with dt = 0 it changes nothing (the pure ``law``). It returns a fresh one-element array of
  the ``<Name>Output`` dtype, fields named after the thesis.
  The records' arrays are passed one by one, not in a NamedTuple, because numba types flat
  arrays in its C dispatcher and a NamedTuple of arrays in Python (microseconds per call);
  inside the kernel they become an ``Inputs`` NamedTuple at once.
- The shell turns the output record into a ControlOutput: ``r = out.reshape(())`` and
  ``r[name]`` is a view of the record's storage, which is fresh for every call, so no copy
  is needed.
- Inside compiled code a record ``a[0]`` points into its array and does not keep it alive
  (numba frees an array after its last use): keep using the array, ``a[0].field``, for as
  long as the record is read.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Callable, NamedTuple

import numpy as np

from sitl_ctl import _jit
from sitl_ctl._jit import JIT_ENABLED, jit
from sitl_ctl.control.registry import Derivatives, YawMode
from sitl_ctl.params import ParamError

__all__ = ["LazyInternals", "YawMode", "Derivatives", "yaw_mode_of", "derivatives_of", "Inputs", "thrust_arg", "LEVEL_Q",
           "record_dtype", "record_of"]

LEVEL_Q = (1.0, 0.0, 0.0, 0.0)


def yaw_mode_of(options) -> YawMode:
    """ControllerOptions.yaw_mode as a YawMode (the registry's Enum); unknown: a ParamError."""
    try:
        return YawMode(options.yaw_mode)
    except ValueError:
        raise ParamError(f"yaw_mode must be one of {[m.value for m in YawMode]}, got {options.yaw_mode!r}") from None


def derivatives_of(options) -> Derivatives:
    """ControllerOptions.derivatives as a Derivatives (the registry's Enum); unknown: a ParamError."""
    try:
        return Derivatives(options.derivatives)
    except ValueError:
        raise ParamError(f"derivatives must be one of {[d.value for d in Derivatives]}, "
                         f"got {options.derivatives!r}") from None


class Inputs(NamedTuple):
    """One evaluation's input inside a kernel (the fields of VehicleState and ReferenceSample)."""

    t_s: float
    p: np.ndarray  # P (3,) NED
    v: np.ndarray  # V (3,)
    q: np.ndarray  # Q (4,), unit (normalised by the kernel)
    omega: np.ndarray  # body rates (3,)
    p_d: np.ndarray  # P_d and its derivatives V_d, V_d', V_d'', V_d'''
    v_d: np.ndarray
    a_d: np.ndarray
    j_d: np.ndarray
    s_d: np.ndarray
    yaw: float  # heading set-point (YawMode.SETPOINT), its rate and acceleration
    yaw_rate: float
    yaw_acc: float
    thrust_n: float  # NaN: thrust commanded by the law; else the given (pilot's) thrust


@jit
def unit_q(q):
    """Q / ||Q|| for a kernel whose domain check already bounded ||Q|| (0.5..1.5): a division
    per component, the arithmetic the four controllers have always used (frames.qnormalize
    multiplies by 1/||Q|| and guards zero, so its last bits differ)."""
    qn = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn])


class LazyInternals(Mapping):
    """A controller's ``ControlOutput.internals`` (errors, estimates, flags, read from the
    kernel's fresh output record) built when first read -- by a log row or a plot -- rather
    than at every step: a replay that keeps no log never reads them. ``build`` returns the
    dict; the record it reads is the step's own, never written again."""

    __slots__ = ("_build", "_d")

    def __init__(self, build: Callable[[], dict]) -> None:
        self._build = build
        self._d = None

    def _dict(self) -> dict:
        d = self._d
        if d is None:
            d = self._d = self._build()
            self._build = None
        return d

    def __getitem__(self, key):
        return self._dict()[key]

    def __iter__(self):
        return iter(self._dict())

    def __len__(self) -> int:
        return len(self._dict())

    # the dict's own views and lookups (Mapping's generic ones call __getitem__ per key)
    def items(self):
        return self._dict().items()

    def keys(self):
        return self._dict().keys()

    def values(self):
        return self._dict().values()

    def get(self, key, default=None):
        return self._dict().get(key, default)

    def __contains__(self, key) -> bool:
        return key in self._dict()

    def __repr__(self) -> str:
        return f"LazyInternals({self._dict()!r})"


class FieldRecord(np.record):
    """np.record for the interpreted kernels: a field is looked up before the scalar's own
    attributes (np.record tries those first and pays for an exception on every field read;
    a kernel reads dozens of fields per call). No kernel record has a field named like an
    attribute of np.void (tests/test_jit_modes.py)."""

    def __getattribute__(self, attr, _vga=np.void.__getattribute__, _item=np.void.__getitem__):
        if attr in _vga(self, "dtype").fields:
            return _item(self, attr)  # the field: a scalar, or a view of a sub-array
        return _vga(self, attr)


def _first_record(a):
    """``a[0]``: the record a kernel reads and writes by field name."""
    return a[0]


class _RecordView:
    """``a[0]`` for the interpreted kernels: attribute access to the fields of a one-element
    record array, at the cost of a Python attribute instead of an np.void lookup (which
    takes microseconds, and a kernel makes a hundred of them a call). A sub-array field is
    a view of the array's storage, taken at its first read and kept; a scalar field is a
    property that reads (a numpy scalar, as np.record gives) and writes the storage. So the
    view is never stale, and the kernels see the values np.record would give them. As
    numba requires, a kernel writes a sub-array field element by element (``r.q_d[i] = x``),
    never by assigning the field."""

    def __init__(self, a: np.ndarray) -> None:
        self._a = a

    def __getattr__(self, name):  # the first read of a sub-array field
        try:
            view = self._a[name][0]
        except (ValueError, KeyError, IndexError):
            raise AttributeError(f"kernel record has no field {name!r}") from None
        self.__dict__[name] = view
        return view


def _scalar_field(name: str) -> property:
    def get(self):
        return self._a[name][0]

    def set(self, value) -> None:
        self._a[name][0] = value

    return property(get, set, doc=f"the record's scalar field {name!r}")


_VIEW_CLASSES: dict[np.dtype, type] = {}


def _record_view(a: np.ndarray) -> _RecordView:
    cls = _VIEW_CLASSES.get(a.dtype)
    if cls is None:
        dt = a.dtype
        scalars = {n: _scalar_field(n) for n in dt.names if not dt.fields[n][0].shape}
        cls = _VIEW_CLASSES[dt] = type("RecordView", (_RecordView,), scalars)
    return cls(a)


# The record of a one-element kernel record array, by field name: compiled, numba's own
# record (a reference into the array); interpreted, a _RecordView.
record_of = jit(_first_record) if _jit.JIT_ENABLED else _record_view


def record_dtype(fields) -> np.dtype:
    """The structured dtype of a kernel record. Compiled, numba reads fields as attributes;
    interpreted (``sitl_ctl._jit``), only np.record scalars have attribute access in CPython,
    so the dtype is made of ``FieldRecord`` there."""
    dt = np.dtype(fields)
    RECORD_DTYPES.append(dt)
    return dt if JIT_ENABLED else np.dtype((FieldRecord, dt))


RECORD_DTYPES: list[np.dtype] = []  # every kernel record's dtype, as defined


def thrust_arg(thrust_n: float | None) -> float:
    """The kernels' thrust argument: NaN = commanded (None); a given NaN is bad input (inf)."""
    if thrust_n is None:
        return math.nan
    t = float(thrust_n)
    return math.inf if t != t else t


class ThetaInMemory:
    """For a controller whose adaptive estimates θ live in its kernel's Memory record (field
    ``theta``), updated in place by ``step``: ``theta`` hands out a copy (a log row keeps the
    value of its tick), and setting it writes into the record."""

    _theta: np.ndarray

    @property
    def theta(self) -> np.ndarray:
        """The estimates the next ``step`` uses: a copy, since ``step`` updates its storage in place."""
        return self._theta.copy()

    @theta.setter
    def theta(self, value) -> None:
        self._theta[:] = value

    def _new_memory(self, dtype: np.dtype, theta0: np.ndarray) -> None:
        """A zeroed Memory record of ``dtype`` with θ = ``theta0`` (the first ``theta0.size``
        entries of the record's ``theta``, which may hold more for an optional extension)."""
        self._M = np.zeros(1, dtype=dtype)
        self._theta = self._M["theta"][0][:len(theta0)]
        self._theta[:] = theta0

