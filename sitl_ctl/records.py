"""Typed records that cross the pipeline's seams (source -> estimator -> controller -> output, the same in every world).

    source -> measurements -> estimator -> state -> controller -> command -> output -> sink

Every field is SI with its frame and unit in the name; MAVLink units exist only in
``sitl_ctl.link``. Arrays are float64 and owned by the record: producers hand over fresh
arrays and consumers never write into them.
"""
from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields

import numpy as np


def _quick_init(cls):
    """Give a frozen slots dataclass an ``__init__`` that stores each field through its slot
    descriptor: what the generated one does (fields in order, the same defaults and
    default factories, the instance as frozen afterwards), at about half the cost of its
    ``object.__setattr__`` call per field -- several records are built every control tick."""
    params, body, env = [], [], {"_new_default": MISSING}
    for i, f in enumerate(fields(cls)):
        env[f"_set{i}"] = cls.__dict__[f.name].__set__
        if f.default is not MISSING:
            env[f"_dflt{i}"] = f.default
            params.append(f"{f.name}=_dflt{i}")
        elif f.default_factory is not MISSING:
            env[f"_fact{i}"] = f.default_factory
            params.append(f"{f.name}=_new_default")
            body.append(f"    if {f.name} is _new_default: {f.name} = _fact{i}()")
        else:
            params.append(f.name)
        body.append(f"    _set{i}(self, {f.name})")
    src = f"def __init__(self, {', '.join(params)}):\n" + "\n".join(body) + "\n"
    exec(src, env)  # noqa: S102 -- as dataclasses builds its own __init__
    init = env["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    cls.__init__ = init
    return cls

# ---------------------------------------------------------------------------------------
# Measurements (what a source yields: MAVLink link, tlog replay, or the simulator)
# ---------------------------------------------------------------------------------------


@_quick_init
@dataclass(frozen=True, slots=True)
class ImuSample:
    """6-axis IMU in the body frame (x forward, y right, z down)."""

    t_s: float
    gyro_rad_s: np.ndarray  # (3,)
    accel_m_s2: np.ndarray  # (3,) specific force: reads -g e3 in body axes when level at rest


@_quick_init
@dataclass(frozen=True, slots=True)
class MagSample:
    """3-axis magnetometer in the body frame; only the direction is used (any unit)."""

    t_s: float
    field_body: np.ndarray  # (3,)


@_quick_init
@dataclass(frozen=True, slots=True)
class GpsSample:
    """A GNSS fix. Position is geodetic; velocity NED when the receiver gives it."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float  # above mean sea level, positive up
    v_ned_m_s: np.ndarray | None  # (3,) or None when the receiver gives no velocity
    fix_type: int = 3  # MAVLink GPS_FIX_TYPE: 3 = 3D
    satellites: int = 10


@_quick_init
@dataclass(frozen=True, slots=True)
class LocalPositionSample:
    """Position/velocity already in a local NED frame (LOCAL_POSITION_NED, or sim truth)."""

    t_s: float
    p_ned_m: np.ndarray
    v_ned_m_s: np.ndarray


@_quick_init
@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """The autopilot's own attitude estimate (ATTITUDE_QUATERNION), for comparison."""

    t_s: float
    q: np.ndarray  # (4,) scalar first, body -> NED (R(Q) inertial -> body, (2.30))
    omega_rad_s: np.ndarray  # (3,) body rates


@_quick_init
@dataclass(frozen=True, slots=True)
class RcSample:
    """The pilot's RC inputs, PWM in microseconds, channel 1 at index 0."""

    t_s: float
    channels_us: tuple[int, ...]


# ---------------------------------------------------------------------------------------
# State (what the estimator gives the controller)
# ---------------------------------------------------------------------------------------


@_quick_init
@dataclass(frozen=True, slots=True)
class VehicleState:
    """The state the controllers see: (P, V, Q, omega) of (4.1)-(4.4)."""

    t_s: float
    p_ned_m: np.ndarray  # (3,) P
    v_ned_m_s: np.ndarray  # (3,) V
    q: np.ndarray  # (4,) Q, scalar first
    omega_rad_s: np.ndarray  # (3,) omega, body frame
    # Age of each input at t_s (s); empty for truth. A stale input is known by its age.
    ages_s: dict[str, float] = field(default_factory=dict)

    @staticmethod
    def hover(t_s: float = 0.0, p_ned_m=(0.0, 0.0, 0.0)) -> "VehicleState":
        return VehicleState(
            t_s,
            np.array(p_ned_m, dtype=float),
            np.zeros(3),
            np.array([1.0, 0.0, 0.0, 0.0]),
            np.zeros(3),
        )


# ---------------------------------------------------------------------------------------
# Command (what the controller gives the output stage)
# ---------------------------------------------------------------------------------------


@_quick_init
@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One controller step's result.

    ``thrust_n`` is T (commanded, (D.2), or the pilot's when thrust is given from outside);
    ``torque_nm`` is tau of (4.4); ``q_d`` the desired attitude (App. C); ``omega_cmd_rad_s``
    the body-rate command (omega_alpha of (4.44)/(4.106) for the backstepping laws);
    ``mu_d_m_s2`` the virtual acceleration (4.23)/(4.93). ``internals`` carries what a log
    or a plot wants (errors, adaptive estimates, Lyapunov value), keyed by thesis name.
    """

    t_s: float
    thrust_n: float
    torque_nm: np.ndarray  # (3,)
    q_d: np.ndarray  # (4,)
    omega_cmd_rad_s: np.ndarray  # (3,)
    mu_d_m_s2: np.ndarray  # (3,)
    internals: dict[str, np.ndarray | float] = field(default_factory=dict)


@_quick_init
@dataclass(frozen=True, slots=True)
class ReferenceSample:
    """P_d and its derivatives at t (Assumption 2 needs V_d up to its third derivative).

    ``p`` = P_d, ``v`` = V_d, ``a`` = V_d', ``j`` = V_d'', ``s`` = V_d''' (snap of P_d),
    all NED. ``yaw_rad``/``yaw_rate_rad_s`` are the heading set-point, used only by the
    yaw extension (App. C's q_d3 = 0 leaves heading free).
    """

    t_s: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    s: np.ndarray
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    yaw_acc_rad_s2: float = 0.0

    @staticmethod
    def hold(t_s: float, p_ned_m, yaw_rad: float = 0.0) -> "ReferenceSample":
        z = np.zeros(3)
        return ReferenceSample(t_s, np.array(p_ned_m, dtype=float), z, z.copy(), z.copy(), z.copy(), yaw_rad)
