"""What the embedded vehicle is told at start: its link, its clock, its world and where it starts.

One frozen record for both halves of the vehicle (``vehicle_endpoint``: ``listen``,
``lockstep``, ``rate_hz``, ``signing_key``, ``system_id``; ``arducopter_standin``: the rest),
validated on construction so that a bad value is one clear ``ValueError`` (or ``LinkError``
for ``listen``) before anything starts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from sitl_ctl.link.connection import parse_url
from sitl_ctl.sim.arducopter_standin import SUPPORTED_MODES
from sitl_ctl.sim.pilot import parse_stick_profile

__all__ = ["VehicleConfig", "DEFAULT_LISTEN"]

DEFAULT_LISTEN = "tcpin:127.0.0.1:5760"


@dataclass(frozen=True)
class VehicleConfig:
    """The embedded vehicle's settings; every field has the default ``sitl-ctl vehicle`` uses."""

    listen: str = DEFAULT_LISTEN
    lockstep: bool = False
    rate_hz: float = 100.0  # the controller's rate: one lockstep tick = 1 / rate_hz
    physics_hz: float = 1000.0
    wind_m_s: float = 0.0  # constant wind speed
    wind_from_deg: float = 0.0  # direction it blows from (0 = from the north)
    drag_n_s_m: float | None = None  # None: the vehicle file's (0), or 0.1 when wind is set
    seed: int = 0
    start: str = "air"  # "air": armed, hovering at start_alt_m; "ground": disarmed on the ground
    start_alt_m: float = 10.0
    start_mode: str = "STABILIZE"
    system_id: int = 1
    sched_loop_rate_hz: float | None = None  # None: physics_hz, the rate our autopilot loop runs at
    gcs_sysid_param: str = "MAV_GCS_SYSID"  # "SYSID_MYGCS" to look like ArduPilot < 4.7
    engage_at_s: float | None = None  # the pilot flips his engage switch at this sim time
    sensor_noise: bool = True
    vehicle_file: str | None = None  # VehicleParams TOML; None = the packaged QAV250
    tlog_path: str | None = None  # the vehicle's own tlog (optional)
    home: tuple[float, float, float] | None = None  # (lat, lon, alt); None = sensor defaults
    pilot_sticks: str | None = None  # scripted stick profile, sim time (sim/pilot.py parse_stick_profile)
    # a signing key already provisioned (as one stored by SETUP_SIGNING); None: signing off
    signing_key: bytes | None = field(default=None, repr=False)

    def __post_init__(self):
        parse_url(self.listen)  # raises LinkError with a clear message
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"rate_hz must be in [1, 1000], got {self.rate_hz}")
        if not (math.isfinite(self.physics_hz) and 100.0 <= self.physics_hz <= 10000.0):
            raise ValueError(f"physics_hz must be in [100, 10000], got {self.physics_hz}")
        if not (math.isfinite(self.wind_m_s) and 0.0 <= self.wind_m_s <= 30.0):
            raise ValueError(f"wind_m_s must be in [0, 30], got {self.wind_m_s}")
        if self.start not in ("air", "ground"):
            raise ValueError(f"start must be 'air' or 'ground', got {self.start!r}")
        if self.start_mode not in SUPPORTED_MODES:
            raise ValueError(f"start_mode must be one of {sorted(SUPPORTED_MODES)}, got {self.start_mode!r}")
        if not (math.isfinite(self.start_alt_m) and 0.0 <= self.start_alt_m <= 500.0):
            raise ValueError(f"start_alt_m must be in [0, 500], got {self.start_alt_m}")
        if self.gcs_sysid_param not in ("MAV_GCS_SYSID", "SYSID_MYGCS"):
            raise ValueError("gcs_sysid_param must be MAV_GCS_SYSID or SYSID_MYGCS")
        if not 1 <= self.system_id <= 254:
            raise ValueError("system_id must be 1..254")
        if self.sched_loop_rate_hz is not None and not (50.0 <= self.sched_loop_rate_hz <= 10000.0):
            raise ValueError(f"sched_loop_rate_hz must be in [50, 10000], got {self.sched_loop_rate_hz}")
        parse_stick_profile(self.pilot_sticks)  # raises ValueError naming the bad segment
        if self.signing_key is not None:
            from sitl_ctl.link.signing import Signing

            Signing(bytes(self.signing_key))  # raises ValueError: 32 bytes, not all zero
