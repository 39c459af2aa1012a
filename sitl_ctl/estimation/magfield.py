"""The reference magnetic field where the vehicle is: the World Magnetic Model.

The complementary filter's magnetometer term ([27] (32c)) compares the measured field
direction with a known one, f0 (NED). The thesis flew in one place and used that place's
field; anywhere else the declination (which sets the heading) and the inclination (which
``mag_mode = "full"`` uses for roll and pitch) differ. Here f0 comes from the World Magnetic
Model (NOAA/BGS; through the ``pygeomag`` package, which ships the WMM2015, WMM2020 and
WMM2025 coefficients) at the vehicle's GPS position and the date:

- ``wmm_field(lat, lon, alt, year)`` -> ``ReferenceField``: NED components (gauss),
  declination D (deg, east of true north), inclination I (deg, down positive), intensity F;
  X = H cos D, Y = H sin D, Z = F sin I, H = F cos I. The altitude is taken as above the
  WGS-84 ellipsoid (the WMM's own input; the geoid-ellipsoid difference, tens of metres,
  changes nothing the filter can see). Outside a model's five-year life the nearest model
  is extrapolated (``extrapolated`` says so).
- ``FieldTracker``: fixed at the first good fix (3D or better), recomputed when the vehicle
  is more than ``update_distance_m`` from where it was last computed (the field is smooth:
  see ``DEFAULT_UPDATE_DISTANCE_M``), never on every fix.

The date is a decimal year; ``decimal_year(unix_s)`` converts a clock reading (UTC).
"""
from __future__ import annotations

import calendar
import math
import time
from dataclasses import dataclass
from functools import lru_cache

from sitl_ctl import geo
from sitl_ctl.params import require

__all__ = ["ReferenceField", "wmm_field", "decimal_year", "FieldTracker", "DEFAULT_UPDATE_DISTANCE_M",
           "NT_PER_GAUSS"]

NT_PER_GAUSS = 1.0e5
# Over 10 km the WMM's declination moves by less than 0.15 deg at the project's homes
# (Canberra, Thunder Bay; tests/test_magfield.py), well under the filter's yaw error; towards
# the magnetic poles it changes faster (about 0.4 deg per 10 km at 70 N, 100 W), where the
# horizontal field that sets the heading is weak anyway.
DEFAULT_UPDATE_DISTANCE_M = 10_000.0
# pygeomag's models and the years each is valid for (its coefficient files).
_MODELS = ((2015.0, 2020.0), (2020.0, 2025.0), (2025.0, 2030.0))


@dataclass(frozen=True, slots=True)
class ReferenceField:
    """The geomagnetic field at one place and date (or a configured value: ``model`` 'config')."""

    ned_gauss: tuple[float, float, float]
    declination_deg: float
    inclination_deg: float
    intensity_gauss: float
    model: str  # e.g. "WMM-2025", or "config"
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_m: float = math.nan
    year: float = math.nan
    extrapolated: bool = False

    @classmethod
    def from_ned(cls, ned, model: str = "config") -> "ReferenceField":
        x, y, z = (float(c) for c in ned)
        h = math.hypot(x, y)
        return cls((x, y, z), math.degrees(math.atan2(y, x)), math.degrees(math.atan2(z, h)),
                   math.sqrt(h * h + z * z), model)

    def to_dict(self) -> dict:
        return {"model": self.model, "declination_deg": self.declination_deg,
                "inclination_deg": self.inclination_deg, "intensity_gauss": self.intensity_gauss,
                "ned_gauss": list(self.ned_gauss), "lat_deg": self.lat_deg, "lon_deg": self.lon_deg,
                "alt_m": self.alt_m, "year": self.year, "extrapolated": self.extrapolated}


def decimal_year(unix_s: float) -> float:
    """UTC decimal year of a Unix time, e.g. 2025.5 in early July 2025."""
    tm = time.gmtime(unix_s)
    y = tm.tm_year
    start = calendar.timegm((y, 1, 1, 0, 0, 0))
    end = calendar.timegm((y + 1, 1, 1, 0, 0, 0))
    return y + (unix_s - start) / (end - start)


@lru_cache(maxsize=4)
def _geomag(base_year: float):
    try:
        from pygeomag import GeoMag
    except ImportError as e:  # a runtime dependency: say what is missing, not a traceback
        raise ImportError("the World Magnetic Model needs the 'pygeomag' package (pip install pygeomag), "
                          "or set the reference field in the configuration (mag_field_ned)") from e
    return GeoMag(base_year=base_year)


def wmm_field(lat_deg: float, lon_deg: float, alt_m: float, year: float) -> ReferenceField:
    """The WMM field at a geodetic point (deg, deg, m) on a decimal year."""
    require(math.isfinite(lat_deg) and -90.0 <= lat_deg <= 90.0, f"latitude must be in [-90, 90], got {lat_deg}")
    require(math.isfinite(lon_deg) and -180.0 <= lon_deg <= 180.0, f"longitude must be in [-180, 180], got {lon_deg}")
    require(math.isfinite(alt_m) and -1000.0 <= alt_m <= 850_000.0, f"altitude must be in [-1, 850] km, got {alt_m} m")
    require(math.isfinite(year), f"year must be finite, got {year}")
    lo, hi = _MODELS[0][0], _MODELS[-1][1]
    base = min(max(year, lo), hi - 1e-6)
    base = next(a for a, b in _MODELS if a <= base < b)
    extrapolated = not lo <= year < hi
    r = _geomag(base).calculate(glat=float(lat_deg), glon=float(lon_deg), alt=float(alt_m) / 1000.0,
                                time=float(year), allow_date_outside_lifespan=True)
    ned = (r.x / NT_PER_GAUSS, r.y / NT_PER_GAUSS, r.z / NT_PER_GAUSS)
    return ReferenceField(ned, float(r.d), float(r.i), float(r.f) / NT_PER_GAUSS, f"WMM-{int(base)}",
                          float(lat_deg), float(lon_deg), float(alt_m), float(year), extrapolated)


class FieldTracker:
    """The WMM field at the vehicle: computed at the first good fix, again only after a move.

    ``year`` is the decimal year to evaluate the model on; None reads the UTC clock (the
    companion computer's) once, at the first computation. ``on_fix(lat, lon, alt, fix_type)``
    returns the new ``ReferenceField`` when it changed, else None; ``field`` is the latest.
    """

    def __init__(self, year: float | None = None, update_distance_m: float = DEFAULT_UPDATE_DISTANCE_M,
                 min_fix_type: int = 3, clock=time.time) -> None:
        require(year is None or math.isfinite(year), f"year must be finite, got {year}")
        require(math.isfinite(update_distance_m) and update_distance_m > 0,
                f"update_distance_m must be > 0, got {update_distance_m}")
        self.year = year
        self.update_distance_m = float(update_distance_m)
        self.min_fix_type = int(min_fix_type)
        self._clock = clock
        self.field: ReferenceField | None = None
        self.updates = 0
        _geomag(_MODELS[-1][0])  # a missing package is an error now, at start-up, not at the first fix

    def _year(self) -> float:
        if self.year is None:
            self.year = decimal_year(self._clock())
        return self.year

    def on_fix(self, lat_deg: float, lon_deg: float, alt_m: float, fix_type: int = 3) -> ReferenceField | None:
        if fix_type < self.min_fix_type or not (math.isfinite(lat_deg) and math.isfinite(lon_deg)
                                                 and math.isfinite(alt_m)):
            return None
        f = self.field
        if f is not None:
            d = geo.ned_from_geodetic(lat_deg, lon_deg, f.alt_m, (f.lat_deg, f.lon_deg, f.alt_m))
            if math.hypot(d[0], d[1]) <= self.update_distance_m:
                return None
        try:
            self.field = wmm_field(lat_deg, lon_deg, alt_m, self._year())
        except ValueError:
            return None  # a fix the model cannot take (altitude out of range): keep the last field
        self.updates += 1
        return self.field
