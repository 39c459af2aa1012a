"""MAVLink messages -> the project's measurement records (sitl_ctl/records.py), in SI.

This is the only place that knows MAVLink units. Each record's ``t_s`` is the vehicle's
own clock (time_boot_ms / 1e3 or time_usec / 1e6), never the receive time: the runtime
compares it with the receive time to know each measurement's age and the link latency.

| message              | record                   | units on the wire -> SI                         |
|----------------------|--------------------------|-------------------------------------------------|
| ATTITUDE_QUATERNION  | AttitudeSample           | q1..q4 = w,x,y,z body->NED (the project's Q); rad/s |
| ATTITUDE             | AttitudeSample           | ZYX Euler rad -> Q by (2.28); rad/s             |
| SCALED_IMU(2,3)      | ImuSample + MagSample    | mG -> m/s^2 (x 9.80665e-3), mrad/s -> rad/s, mgauss |
| RAW_IMU              | ImuSample + MagSample    | ArduPilot fills it in SCALED_IMU's units (GCS_Common.cpp send_raw_imu: accel*1000/GRAVITY_MSS, gyro*1000, mag mgauss); other autopilots send ADC counts, so decode it only from ArduPilot |
| HIGHRES_IMU          | ImuSample + MagSample    | m/s^2, rad/s, gauss; PX4: time_usec the IMU sample's own (since boot), accel/gyro its integrated IMU less the EKF's bias estimate, a new compass reading where fields_updated has bits 6-8 (PX4 repeats the last one otherwise) |
| GLOBAL_POSITION_INT  | GpsSample                | degE7 -> deg, mm -> m (AMSL), cm/s NED -> m/s   |
| GPS_RAW_INT          | GpsSample                | degE7, mm AMSL; v None (no vertical speed), or (vel, cog, v_D = 0) with gps_raw_velocity; time_usec 0 (PX4 SIH) = no stamp: the newest vehicle time |
| LOCAL_POSITION_NED   | LocalPositionSample      | m, m/s NED                                      |
| RC_CHANNELS          | RcSample                 | us; UINT16_MAX (unused) -> 0                    |
| MANUAL_CONTROL       | RcSample                 | PX4's pilot input (RC or joystick) as RC us: ch1 roll 1500 + 0.4 y, ch2 pitch 1500 - 0.4 x, ch3 throttle 1100 + 0.8 z (z 0..1000), ch4 yaw 1500 + 0.4 r; stamped with the newest vehicle time (the message has none) |
| HEARTBEAT            | VehicleInfo              | (connection.py)                                 |

Magnetometer readings held by the autopilot and repeated in every IMU message become one
MagSample each, at their first appearance (``Decoder._mag_reading``). ``gps_delay_s`` and
``mag_delay_s`` move the GPS and magnetometer stamps back to the measurement
(``ARDUPILOT_TIMING`` holds ArduCopter's values).

Body axes are FRD in all IMU messages, as the project's body frame. The accelerometer is
specific force (reads about -g on z when level and still), as ImuSample expects.

Bad values (NaN/inf floats, a quaternion far from unit norm, latitude beyond +-90 deg,
accelerations beyond 50 g, ...) give None and a count in ``Decoder.bad``; nothing here
raises on anything the wire can carry.
"""
from __future__ import annotations

import math
import operator
from collections import Counter

import numpy as np

from sitl_ctl.frames import euler_to_q
from sitl_ctl.link.connection import VehicleInfo, is_vehicle_heartbeat, vehicle_info_from_heartbeat
from sitl_ctl.records import AttitudeSample, GpsSample, ImuSample, LocalPositionSample, MagSample, RcSample

__all__ = ["Decoder", "G_MAVLINK_M_S2", "ARDUPILOT_TIMING", "MAG_REPEAT_S"]

# pymavlink/ArduPilot GRAVITY_MSS: the g in "milli-g".
G_MAVLINK_M_S2 = 9.80665

_MAX_ACCEL_M_S2 = 50.0 * G_MAVLINK_M_S2
_MAX_GYRO_RAD_S = 40.0  # int16 mrad/s tops out at 32.767 rad/s
_MAX_SPEED_M_S = 200.0
_UINT16_MAX = 65535
# An unchanged magnetometer value this long after its first appearance is a new reading
# (Decoder._mag_reading): just under ArduCopter's compass read period (10 Hz), so that a
# still compass's next, identical reading is not missed.
MAG_REPEAT_S = 0.095
# What ArduCopter's stamps mean, as Decoder(**ARDUPILOT_TIMING) takes them (the defaults are 0:
# a stamp is the measurement's time, as the embedded vehicle sends it). Both are measured on
# the recorded SITL flight by tests/test_sitl_estimation.py:
# - gps_delay_s: GPS_RAW_INT's velocity lags the EKF's time-aligned GLOBAL_POSITION_INT
#   velocity by 0.1 s +- 0.03 (the receiver's latency; ArduPilot's SITL GPS lag is 100 ms);
#   within that, 0.08 s puts our position closest to SIMSTATE's (0.015 m RMS horizontal,
#   0.026 m at 0.1 s, 0.043 m at 0.06 s; tools/sitl_estimation_report.py);
# - mag_delay_s: a compass reading is the mean of the samples accumulated over the 0.1 s
#   since the previous read, i.e. centred half a read period before it appears.
ARDUPILOT_TIMING = {"gps_delay_s": 0.08, "mag_delay_s": 0.05}
# A time_usec this large is UNIX epoch time (MAVLink allows either), not time since boot.
_EPOCH_USEC_THRESHOLD = 1.0e15  # ~31 years of uptime
# A time_usec of 0 once the vehicle has been up this long is no stamp, not the boot instant.
_NO_STAMP_AFTER_S = 1.0


_RC_RAW = operator.attrgetter(*(f"chan{i}_raw" for i in range(1, 19)))  # RC_CHANNELS' 18 fields


def finite_values(*vals) -> bool:
    """Every value (a number) finite. A sum of finite numbers is finite unless it overflows, and one
    NaN or infinity makes it NaN or infinite: a finite sum answers at once."""
    if math.isfinite(sum(vals)):
        return True
    for v in vals:
        if not math.isfinite(v):
            return False
    return True


class Decoder:
    """Stateful only for counters and the boot clock; ``decode(msg)`` is the entry point.

    ``decode`` returns a list of records (IMU messages give an ImuSample and a MagSample),
    possibly empty. ``counts``/``bad``/``ignored`` count per message type.
    """

    def __init__(self, ardupilot_raw_imu: bool = True, gps_raw_velocity: bool = False,
                 mag_repeat_s: float = MAG_REPEAT_S, mag_delay_s: float = 0.0, gps_delay_s: float = 0.0):
        self.ardupilot_raw_imu = ardupilot_raw_imu
        # Held magnetometer readings (see _mag_reading): one MagSample per reading.
        self.mag_repeat_s = float(mag_repeat_s)
        self.mag_delay_s = float(mag_delay_s)
        self._mag_last: dict[str, tuple[tuple, float]] = {}
        # GPS_RAW_INT's time_usec is when the autopilot got the fix (ArduPilot: the driver's
        # last_fix_time_ms), the receiver's latency after the measurement: subtracted here.
        self.gps_delay_s = float(gps_delay_s)
        # GPS_RAW_INT's ground speed and course as v = (vel cos cog, vel sin cog, 0): see _gps_raw_int
        self.gps_raw_velocity = gps_raw_velocity
        # False: the consumer reads no compass (the autopilot's own estimate): an IMU message
        # gives its ImuSample only (still rejected whole if any of its fields is not finite)
        self.want_mag = True
        self.counts: Counter = Counter()
        self.bad: Counter = Counter()
        self.ignored: Counter = Counter()
        self.last_boot_s: float | None = None  # newest vehicle clock seen (for epoch-stamped messages)
        self.gps_fix_type: int = 0  # newest GPS_RAW_INT fix type (0 until one arrives)
        self.gps_satellites: int = 0
        self._table = {
            "ATTITUDE_QUATERNION": self._attitude_quaternion,
            "ATTITUDE": self._attitude,
            "SCALED_IMU": self._scaled_imu,
            "SCALED_IMU2": self._scaled_imu,
            "SCALED_IMU3": self._scaled_imu,
            "RAW_IMU": self._raw_imu,
            "HIGHRES_IMU": self._highres_imu,
            "GLOBAL_POSITION_INT": self._global_position_int,
            "GPS_RAW_INT": self._gps_raw_int,
            "LOCAL_POSITION_NED": self._local_position_ned,
            "RC_CHANNELS": self._rc_channels,
            "MANUAL_CONTROL": self._manual_control,
            "HEARTBEAT": self._heartbeat,
        }

    # -- entry point -----------------------------------------------------------------
    def decode(self, msg, t_rx_s: float = 0.0) -> list:
        mtype = msg.get_type()
        fn = self._table.get(mtype)
        if fn is None:
            self.ignored[mtype] += 1
            return []
        try:
            out = fn(msg, t_rx_s)
        except (TypeError, ValueError, AttributeError, OverflowError):
            out = None  # a field of the wrong kind: count it, never propagate
        if out is None:
            self.bad[mtype] += 1
            return []
        if not isinstance(out, list):
            out = [out]
        elif not out:
            return []
        self.counts[mtype] += 1
        return out

    # -- clocks ----------------------------------------------------------------------
    def _t_ms(self, msg) -> float:
        t = msg.time_boot_ms * 1.0e-3
        self.last_boot_s = t
        return t

    def _t_us(self, msg) -> float | None:
        us = msg.time_usec
        if us >= _EPOCH_USEC_THRESHOLD:
            return self.last_boot_s  # epoch stamp: fall back to the newest boot time seen
        if us == 0 and self.last_boot_s is not None and self.last_boot_s > _NO_STAMP_AFTER_S:
            # no stamp: PX4 SIH's GPS_RAW_INT carries time_usec = 0 (its receiver has no UTC
            # time): the newest vehicle time seen, i.e. its arrival
            return self.last_boot_s
        t = us * 1.0e-6
        self.last_boot_s = t
        return t

    # -- attitude --------------------------------------------------------------------
    def _attitude_quaternion(self, m, _t):
        q0, q1, q2, q3 = q = (float(m.q1), float(m.q2), float(m.q3), float(m.q4))
        w0, w1, w2 = w = (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed))
        if not finite_values(*q, *w):
            return None
        n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        if abs(n - 1.0) > 0.1:
            return None
        if max(abs(w0), abs(w1), abs(w2)) > _MAX_GYRO_RAD_S:
            return None
        # Q / |Q| divided as floats: the bits np.array(q) / n has, without the array operation
        return AttitudeSample(self._t_ms(m), np.array((q0 / n, q1 / n, q2 / n, q3 / n)), np.array(w))

    def _attitude(self, m, _t):
        e = (float(m.roll), float(m.pitch), float(m.yaw))
        w = (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed))
        if (not finite_values(*e, *w) or max(abs(c) for c in e) > 2.0 * math.pi
                or max(abs(c) for c in w) > _MAX_GYRO_RAD_S):
            return None
        return AttitudeSample(self._t_ms(m), euler_to_q(e[0], e[1], e[2]), np.array(w))  # (2.28)

    # -- IMU -------------------------------------------------------------------------
    def _mag_reading(self, key: str, t: float, mag) -> float | None:
        """The time stamp of ``mag`` if it is a new reading, else None.

        An IMU message carries the newest magnetometer reading, which the autopilot holds
        between its own compass reads (ArduCopter reads at 10 Hz, the embedded vehicle at
        its mag_rate_hz): repeated in every IMU message, the same reading would reach the
        filter as if measured anew, and be taken to NED with an attitude that has turned
        since. A reading is therefore emitted once, at the first message that carries it;
        an unchanged value counts as a new reading only ``mag_repeat_s`` later (a still,
        noise-free compass). ``mag_delay_s`` is subtracted from its stamp (the reading's
        age when it first appears).
        """
        prev = self._mag_last.get(key)
        if prev is not None and prev[0] == mag and t - prev[1] < self.mag_repeat_s and t >= prev[1]:
            return None
        self._mag_last[key] = (mag, t)
        return t - self.mag_delay_s

    def _imu_pair(self, key, t, acc, gyro, mag, mag_new: bool | None = None):
        """``mag_new``: the message says whether its compass reading is new (HIGHRES_IMU's
        fields_updated); None: judged by ``_mag_reading``."""
        if t is None or not finite_values(*acc, *gyro, *mag):
            return None
        if (max(abs(acc[0]), abs(acc[1]), abs(acc[2])) > _MAX_ACCEL_M_S2
                or max(abs(gyro[0]), abs(gyro[1]), abs(gyro[2])) > _MAX_GYRO_RAD_S):
            return None
        out = [ImuSample(t, np.array(gyro), np.array(acc))]
        if mag_new is False or not self.want_mag:
            return out
        if mag[0] != 0.0 or mag[1] != 0.0 or mag[2] != 0.0:  # all-zero field = no compass
            t_mag = t - self.mag_delay_s if mag_new else self._mag_reading(key, t, mag)
            if t_mag is not None:
                out.append(MagSample(t_mag, np.array(mag)))
        return out

    def _scaled_imu(self, m, _t):
        k = G_MAVLINK_M_S2 * 1.0e-3
        acc = (m.xacc * k, m.yacc * k, m.zacc * k)
        gyro = (m.xgyro * 1.0e-3, m.ygyro * 1.0e-3, m.zgyro * 1.0e-3)
        mag = (m.xmag * 1.0e-3, m.ymag * 1.0e-3, m.zmag * 1.0e-3)  # mgauss -> gauss
        return self._imu_pair(m.get_type(), self._t_ms(m), acc, gyro, mag)

    def _raw_imu(self, m, _t):
        if not self.ardupilot_raw_imu:
            return None
        k = G_MAVLINK_M_S2 * 1.0e-3
        acc = (m.xacc * k, m.yacc * k, m.zacc * k)
        gyro = (m.xgyro * 1.0e-3, m.ygyro * 1.0e-3, m.zgyro * 1.0e-3)
        mag = (m.xmag * 1.0e-3, m.ymag * 1.0e-3, m.zmag * 1.0e-3)
        return self._imu_pair(m.get_type(), self._t_us(m), acc, gyro, mag)

    def _highres_imu(self, m, _t):
        acc = (float(m.xacc), float(m.yacc), float(m.zacc))
        gyro = (float(m.xgyro), float(m.ygyro), float(m.zgyro))
        mag = (float(m.xmag), float(m.ymag), float(m.zmag))
        if not finite_values(*mag):
            mag = (0.0, 0.0, 0.0)  # PX4 sends NaN for a missing magnetometer: keep the IMU
        # PX4 (mavlink HIGHRES_IMU stream) sets bits 0-5 on every message and bits 6-8 when
        # vehicle_magnetometer published a new reading since the last message; otherwise the
        # magnetometer fields repeat the last reading. A sender that leaves the bitmap empty
        # is judged by value (_mag_reading).
        fu = int(getattr(m, "fields_updated", 0) or 0)
        mag_new = bool(fu & 0x1C0) if fu & 0x3F else None
        return self._imu_pair(m.get_type(), self._t_us(m), acc, gyro, mag, mag_new)

    # -- position --------------------------------------------------------------------
    @staticmethod
    def _latlon_ok(lat, lon) -> bool:
        return -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and not (lat == 0.0 and lon == 0.0)

    def _global_position_int(self, m, _t):
        lat, lon, alt = m.lat * 1.0e-7, m.lon * 1.0e-7, m.alt * 1.0e-3
        v = (m.vx * 1.0e-2, m.vy * 1.0e-2, m.vz * 1.0e-2)  # cm/s, NED (vz positive down)
        if not self._latlon_ok(lat, lon) or not -1000.0 < alt < 100000.0:
            return None
        if max(abs(c) for c in v) > _MAX_SPEED_M_S:
            return None
        return GpsSample(self._t_ms(m), lat, lon, alt, np.array(v))

    def _gps_raw_int(self, m, _t):
        self.gps_fix_type = int(m.fix_type)
        self.gps_satellites = int(m.satellites_visible) if m.satellites_visible != 255 else 0
        if m.fix_type < 2:  # GPS_FIX_TYPE_2D_FIX; below it lat/lon mean nothing
            return None
        lat, lon, alt = m.lat * 1.0e-7, m.lon * 1.0e-7, m.alt * 1.0e-3
        if not self._latlon_ok(lat, lon) or not -1000.0 < alt < 100000.0:
            return None
        t = self._t_us(m)
        if t is None:
            return None
        t -= self.gps_delay_s
        # GPS_RAW_INT carries ground speed and course but no vertical speed: not a NED vector,
        # unless ``gps_raw_velocity``: then v_N, v_E from vel/cog and v_D = 0 -- a choice for
        # the semi-automatic mode, where the pilot holds the altitude. The ECF's GPS aiding
        # uses V' (4.2), so a steady climb costs nothing; only vertical acceleration is missed.
        # Unknown vel or cog (UINT16_MAX) gives no velocity.
        v = None
        if self.gps_raw_velocity and m.vel != _UINT16_MAX and m.cog != _UINT16_MAX:
            speed, course = m.vel * 1.0e-2, math.radians(m.cog * 1.0e-2)
            if speed > _MAX_SPEED_M_S:
                return None
            v = np.array([speed * math.cos(course), speed * math.sin(course), 0.0])
        return GpsSample(t, lat, lon, alt, v, fix_type=int(m.fix_type), satellites=self.gps_satellites)

    def _local_position_ned(self, m, _t):
        p = (float(m.x), float(m.y), float(m.z))
        v = (float(m.vx), float(m.vy), float(m.vz))
        if (not finite_values(*p, *v) or max(abs(p[0]), abs(p[1]), abs(p[2])) > 1.0e6
                or max(abs(v[0]), abs(v[1]), abs(v[2])) > _MAX_SPEED_M_S):
            return None
        return LocalPositionSample(self._t_ms(m), np.array(p), np.array(v))

    # -- pilot -----------------------------------------------------------------------
    def _rc_channels(self, m, _t):
        n = int(m.chancount)
        if not 0 < n <= 18:
            n = 18
        raw = _RC_RAW(m)[:n]
        chans = tuple(0 if v == _UINT16_MAX else int(v) for v in raw)
        return RcSample(self._t_ms(m), chans)

    def _manual_control(self, m, _t):
        """PX4 streams its manual_control_setpoint (the pilot's sticks, from RC or a GCS
        joystick) as MANUAL_CONTROL: the sticks as the PWM of a default-calibrated radio
        (RCn 1100/1500/1900), so the pilot-input code reads both alike. INT16_MAX = axis absent."""
        if self.last_boot_s is None:
            return None
        x, y, z, r = (int(m.x), int(m.y), int(m.z), int(m.r))
        if z == 32767 or not (0 <= z <= 1000) or any(abs(v) > 1000 for v in (x, y, r) if v != 32767):
            return None
        c = lambda v, s: 1500 if v == 32767 else int(round(1500 + s * 0.4 * v))  # noqa: E731
        return RcSample(self.last_boot_s, (c(y, 1), c(x, -1), int(round(1100 + 0.8 * z)), c(r, 1)))

    # -- identity --------------------------------------------------------------------
    def _heartbeat(self, m, t_rx) -> VehicleInfo | list | None:
        if not is_vehicle_heartbeat(m):
            self.ignored["HEARTBEAT(non-vehicle)"] += 1
            return []
        return vehicle_info_from_heartbeat(m, t_rx)
