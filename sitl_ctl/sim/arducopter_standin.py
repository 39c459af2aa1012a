"""The ArduCopter stand-in: the thesis's quadrotor and a small autopilot that flies it like ArduCopter.

This is the aircraft side of the embedded vehicle, with no socket and no MAVLink message
handling in it (MAVLink appears only as the parameters' MAV_PARAM_TYPE): the plant ((4.1)-(4.4), App. G motors and mixer, ``sitl_ctl.model``), its sensor models,
a simulated pilot (``pilot.py``) on the RC radio, ArduCopter's parameters for what it
implements, and the flight modes. ``vehicle_endpoint.VehicleSim`` puts the MAVLink endpoint
on top of it; what the endpoint decodes arrives here as plain calls (``set_armed``,
``set_mode``, ``override_rc``, ``set_guided_target``).

- RC: the pilot's radio, then RC_CHANNELS_OVERRIDE values by ArduPilot's rules
  (GCS_Common.cpp handle_rc_channels_override): channels 1-8: 65535 ignore, 0 release, else
  override; channels 9-16: 0 and 65535 ignore, 65534 release; each channel times out
  RC_OVERRIDE_TIME s after its last override (-1 never, 0 disables overrides).
- STABILIZE/ALT_HOLD: roll/pitch sticks -> angle targets by ArduCopter's own mapping
  (``sitl_ctl.link.ardupilot``: norm_input_dz, rc_input_to_roll_pitch with ANGLE_MAX), yaw
  stick -> yaw rate (PILOT_Y_RATE); STABILIZE throttle through ArduCopter's throttle curve
  (mid stick = MOT_THST_HOVER) with angle boost; ALT_HOLD throttle stick = climb rate
  (THR_DZ dead band, PILOT_SPEED_UP) into a P-position / PI-velocity vertical loop.
- GUIDED_NOGPS: the SET_ATTITUDE_TARGET body rates into the rate loop; thrust is a thrust
  (throttle 0..1) when GUID_OPTIONS has SetAttitudeTarget_ThrustAsThrust, else a climb rate
  (0.5 = hold, as handle_message_set_attitude_target); after GUID_TIMEOUT s without a target
  it levels and holds altitude, as ModeGuided's angle timeout.
- Motors passthrough: SERVOn_FUNCTION 51..66 = RCIN1..16 passes that RC channel to motor
  output n, **armed or not**, as ArduPilot does (that is why ``motors`` mode is SITL or
  props-off only).
- The simulated pilot holds the throttle (altitude truly manual) and has an engage switch
  (RC7), flipped at ``engage_at_s`` or by the endpoint's test hook.

The autopilot's own controllers (angle P 4.5 1/s as ArduCopter's ATC_ANG_*_P default, rate
PI on angular acceleration, torque = I alpha + omega x I omega) run at the physics rate,
1 kHz. They are simple stand-ins for AC_AttitudeControl, tuned for the QAV250 model, not a
copy of it.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from sitl_ctl.estimation.magfield import decimal_year
from sitl_ctl.frames import q_to_euler
from sitl_ctl.link.ardupilot import (
    COPTER_MODE_NUMBERS,
    COPTER_MODES,
    RC_IGNORE,
    RC_IGNORE_HIGH,
    RC_RELEASE_HIGH,
    input_expo,
    norm_input_dz,
    rc_input_to_roll_pitch,
)
from sitl_ctl.link.connection import mavlink
from sitl_ctl.model.dynamics import Plant, hover_state
from sitl_ctl.model.mixer import Mixer
from sitl_ctl.model.params import VehicleParams, load_vehicle
from sitl_ctl.model.sensors import SensorModel, SensorParams
from sitl_ctl.sim.pilot import PilotParams, SimulatedPilot, parse_stick_profile

if TYPE_CHECKING:
    from sitl_ctl.sim.vehicle_config import VehicleConfig

__all__ = ["ArduCopterStandin", "default_params", "SUPPORTED_MODES", "STABILIZE", "ALT_HOLD", "GUIDED_NOGPS"]

# ArduCopter Mode::Number of the flight modes the stand-in flies (custom_mode on the wire)
STABILIZE = COPTER_MODE_NUMBERS["STABILIZE"]  # 0
ALT_HOLD = COPTER_MODE_NUMBERS["ALT_HOLD"]  # 2
GUIDED_NOGPS = COPTER_MODE_NUMBERS["GUIDED_NOGPS"]  # 20
SUPPORTED_MODES = {"STABILIZE": STABILIZE, "ALT_HOLD": ALT_HOLD, "GUIDED_NOGPS": GUIDED_NOGPS}

N_RC = 16  # ArduPilot NUM_RC_CHANNELS
N_RC_LOW = 8  # channels 1-8 and 9-16 follow different override rules
N_MOTORS = 4
GCS_SYSID_DEFAULT = 255  # MAV_GCS_SYSID (SYSID_MYGCS before 4.7)
# GuidedOptions::SetAttitudeTarget_ThrustAsThrust (ModeGuided): SET_ATTITUDE_TARGET thrust is a
# thrust, not a climb rate
GUID_OPTION_THRUST_AS_THRUST = 1 << 3
# SERVOn_FUNCTION values (SRV_Channel::Aux_servo_function_t)
SERVO_FUNCTION_MOTOR1 = 33  # Motor1..4 = 33..36
SERVO_FUNCTION_RCIN1 = 51  # RCIN1..16 = 51..66: the RC input passed straight through
SERVO_FUNCTION_RCIN16 = 66
PWM_MOTOR_STOPPED_US = 1000.0  # disarmed, or an output with no motor function
# MOT_THST_HOVER's limits (AP_MOTORS_THST_HOVER_MIN / _MAX), as the throttle curve uses it
THST_HOVER_MIN, THST_HOVER_MAX = 0.125, 0.6875


def clamp(v, lo, hi):
    """v limited to [lo, hi] (scalars; cheaper than min(max()) in the 1 kHz step)."""
    return lo if v < lo else (hi if v > hi else v)


def default_params(vehicle: VehicleParams, cfg: VehicleConfig) -> dict[str, list]:
    """name -> [value, MAV_PARAM_TYPE]: ArduCopter defaults for what this vehicle implements."""
    T = mavlink
    i8, i16, i32, f32 = T.MAV_PARAM_TYPE_INT8, T.MAV_PARAM_TYPE_INT16, T.MAV_PARAM_TYPE_INT32, T.MAV_PARAM_TYPE_REAL32
    max_thrust = 4.0 * (vehicle.pwm_max_us - vehicle.pwm_zero_thrust_us) * vehicle.c_f_n_per_us
    p: dict[str, list] = {
        "FORMAT_VERSION": [120, i16],
        "SYSID_THISMAV": [cfg.system_id, i16],
        cfg.gcs_sysid_param: [GCS_SYSID_DEFAULT, i16],
        "ANGLE_MAX": [3000, i16],  # cdeg
        "RC_OVERRIDE_TIME": [3.0, f32],  # s
        "GUID_OPTIONS": [0, i32],
        "GUID_TIMEOUT": [3.0, f32],  # s
        "SCHED_LOOP_RATE": [int(cfg.sched_loop_rate_hz or cfg.physics_hz), i16],
        "PILOT_Y_RATE": [202.5, f32],  # deg/s
        "PILOT_Y_EXPO": [0.0, f32],
        "PILOT_SPEED_UP": [250, i16],  # cm/s
        "PILOT_SPEED_DN": [0, i16],  # 0 = PILOT_SPEED_UP
        "THR_DZ": [100, i16],  # of 1000
        "MOT_THST_HOVER": [round(vehicle.weight_n / max_thrust, 4), f32],  # as learned in flight
        "MOT_PWM_MIN": [int(vehicle.pwm_min_us), i16],
        "MOT_PWM_MAX": [int(vehicle.pwm_max_us), i16],
        "FRAME_CLASS": [1, i8],  # quad
        "FRAME_TYPE": [1, i8],  # X
        "RCMAP_ROLL": [1, i8], "RCMAP_PITCH": [2, i8], "RCMAP_THROTTLE": [3, i8], "RCMAP_YAW": [4, i8],
        "FLTMODE_CH": [5, i8],
        "ATC_ANG_RLL_P": [4.5, f32], "ATC_ANG_PIT_P": [4.5, f32], "ATC_ANG_YAW_P": [4.5, f32],
    }
    for ch in range(1, N_RC + 1):
        dz = 30 if ch == 3 else (20 if ch in (1, 2, 4) else 0)  # Copter::default_dead_zones
        sitl = ch <= N_RC_LOW  # Tools/autotest/default_params/copter.parm calibrates RC1..8 to 1000/1500/2000
        p[f"RC{ch}_MIN"] = [1000 if sitl else 1100, i16]  # RC_Channel defaults 1100/1500/1900 beyond
        p[f"RC{ch}_TRIM"] = [1500, i16]
        p[f"RC{ch}_MAX"] = [2000 if sitl else 1900, i16]
        p[f"RC{ch}_DZ"] = [dz, i16]
        p[f"RC{ch}_REVERSED"] = [0, i8]
    for n in range(1, 9):
        p[f"SERVO{n}_FUNCTION"] = [SERVO_FUNCTION_MOTOR1 - 1 + n if n <= N_MOTORS else 0, i16]
    return p


class ArduCopterStandin:
    """The aircraft and its autopilot, stepped by ``step(dt)``: plant, sensors, pilot, RC,
    flight modes, motors. State a MAVLink endpoint reports (``plant.x``, ``imu``/``mag``/``gps``,
    ``rc``, ``pwm_out``, ``armed``, ``mode``, ``t``) is read from the attributes."""

    # rate loop (a stand-in for AC_AttitudeControl's rate PIDs)
    _RATE_KP = 25.0  # 1/s: angular-acceleration per rate error (rate-loop bandwidth)
    _RATE_KI = 30.0  # 1/s^2
    _RATE_I_MAX = 8.0  # rad/s^2
    _RATE_MAX = 3.5  # rad/s (200 deg/s)
    _YAW_ERR_MAX = 0.5  # rad: the yaw target stays within reach (ArduPilot limits its error too)
    # vertical loop: P on altitude, PI on climb rate (a stand-in for AC_PosControl's z axis)
    _ALT_ERR_MAX = 3.0  # m: the altitude target stays this close to the altitude
    _ALT_KP = 1.0  # 1/s: climb rate per altitude error
    _CLIMB_MAX = 3.0  # m/s
    _VZ_KP = 4.0  # 1/s: vertical acceleration per climb-rate error
    _VZ_KI = 2.0  # 1/s^2
    _VZ_I_MAX = 3.0  # m/s^2
    _COS_TILT_MIN_VERTICAL = 0.5  # tilt compensation of the vertical loop stops at 60 deg

    def __init__(self, cfg: VehicleConfig):
        self.cfg = cfg
        vehicle = load_vehicle(cfg.vehicle_file)
        drag = cfg.drag_n_s_m
        if drag is None:
            drag = vehicle.linear_drag_n_s_m if (cfg.wind_m_s == 0.0 or vehicle.linear_drag_n_s_m > 0) else 0.1
        self.vehicle = replace(vehicle, linear_drag_n_s_m=float(drag))
        rng = np.random.default_rng(cfg.seed)
        self._rng_pilot, self._rng_sensors = rng.spawn(2)
        # the field of today (the WMM at home), as the companion's estimator looks it up
        home = {} if cfg.home is None else dict(home_lat_deg=cfg.home[0], home_lon_deg=cfg.home[1],
                                                 home_alt_m=cfg.home[2])
        sp = SensorParams(mag_year=decimal_year(time.time()), **home)
        if not cfg.sensor_noise:
            sp = sp.noiseless()
        self.sensor_params = sp
        self.home = sp.home
        self.sensors = SensorModel(sp, self._rng_sensors, self.vehicle.g_m_s2)
        self.mixer = Mixer(self.vehicle)
        self.max_thrust_n = self.vehicle.max_thrust_n
        self.params = default_params(self.vehicle, cfg)
        # parameter keys precomputed: the step runs 1000 times a second
        self._k_rc = {ch: (f"RC{ch}_MIN", f"RC{ch}_TRIM", f"RC{ch}_MAX", f"RC{ch}_DZ", f"RC{ch}_REVERSED")
                      for ch in range(1, N_RC + 1)}
        self._k_servo = tuple(f"SERVO{n}_FUNCTION" for n in range(1, N_MOTORS + 1))
        w = cfg.wind_m_s
        a = math.radians(cfg.wind_from_deg)
        self.wind_ned = np.array([-w * math.cos(a), -w * math.sin(a), 0.0])  # blows *from* wind_from_deg
        x0 = hover_state((0.0, 0.0, -cfg.start_alt_m if cfg.start == "air" else 0.0))
        self.plant = Plant(self.vehicle, x0)
        self.t = 0.0
        self.armed = cfg.start == "air"
        self.landed = cfg.start == "ground"
        self.mode = SUPPORTED_MODES[cfg.start_mode]
        self.pilot = SimulatedPilot(PilotParams(target_alt_m=cfg.start_alt_m,
                                                stick_profile=parse_stick_profile(cfg.pilot_sticks)), self._rng_pilot)
        # RC: the pilot's radio, then overrides per channel (value, last time)
        self.rc_radio = [0] * N_RC
        self.rc_override = [0] * N_RC
        self.rc_override_t = [-math.inf] * N_RC
        self.rc = [0] * N_RC
        self.pwm_out = [PWM_MOTOR_STOPPED_US] * N_MOTORS
        # controller state
        self._yaw_t = 0.0
        self._int_rate = [0.0, 0.0, 0.0]
        self._alt_t = -x0[2]
        self._int_vz = 0.0
        self._guided = None  # (t_received, q or None, body rates (3), thrust or climb rate, use_thrust)
        self.thrust_n = self.vehicle.weight_n
        self.torque_nm = (0.0, 0.0, 0.0)
        # sensors' latest samples
        self.imu = None
        self.mag = None
        self.gps = None
        self._engage_pending = cfg.engage_at_s is not None
        self.stats = {"physics_steps": 0}
        self._set_yaw_target_from_state()
        self._sample_sensors()

    # -- parameters ------------------------------------------------------------------
    def param(self, name: str) -> float:
        return self.params[name][0]

    @property
    def mode_name(self) -> str:
        return COPTER_MODES.get(self.mode, f"MODE({self.mode})")

    # -- what a GCS asks for -------------------------------------------------------------
    def set_armed(self, arm: bool) -> None:
        """Arm (the targets start from where the vehicle is) or disarm (motors stop)."""
        if arm and not self.armed:
            self.armed = True
            self._set_yaw_target_from_state()
            self._int_rate = [0.0, 0.0, 0.0]
            self._alt_t = -self.plant.x[2]
        elif not arm:
            self.armed = False

    def set_mode(self, custom_mode: int) -> bool:
        """Switch flight mode (ArduCopter Mode::Number); False for a mode not flown here."""
        if custom_mode not in SUPPORTED_MODES.values():
            return False
        if custom_mode != self.mode:
            self.mode = custom_mode
            self._alt_t = -self.plant.x[2]
            self._int_vz = 0.0
            self._guided = None
            self._set_yaw_target_from_state()
        return True

    def set_guided_target(self, q: list[float] | None, rates: tuple[float, float, float], thrust: float) -> None:
        """A GUIDED_NOGPS target: attitude quaternion (None: rates only), body rates (rad/s) and
        SET_ATTITUDE_TARGET's thrust, read as a thrust or a climb rate by GUID_OPTIONS."""
        use_thrust = bool(int(self.param("GUID_OPTIONS")) & GUID_OPTION_THRUST_AS_THRUST)
        if use_thrust:
            value = clamp(thrust, -1.0, 1.0)
        else:
            thrust = clamp(thrust, 0.0, 1.0)
            up = self.param("PILOT_SPEED_UP") * 0.01  # stands in for WPNAV_SPEED_UP (and _DN: same here)
            value = 0.0 if thrust == 0.5 else (thrust - 0.5) * 2.0 * up
        self._guided = (self.t, q, rates, value, use_thrust)

    def clear_guided_target(self) -> None:
        """No usable target: GUIDED_NOGPS levels and holds altitude."""
        self._guided = None

    # -- RC ----------------------------------------------------------------------------
    def override_rc(self, values: list[int]) -> None:
        """RC_CHANNELS_OVERRIDE's 16 channel values, applied by handle_rc_channels_override's rules."""
        now = self.t
        for i in range(N_RC):
            v = values[i]
            if i < N_RC_LOW:
                if v == RC_IGNORE:
                    continue
                self.rc_override[i] = v  # RC_RELEASE_LOW (0) = release
                self.rc_override_t[i] = now
            else:
                if v in (RC_IGNORE_HIGH, RC_IGNORE):
                    continue
                self.rc_override[i] = 0 if v == RC_RELEASE_HIGH else v
                self.rc_override_t[i] = now

    def _update_rc(self) -> None:
        radio = self.pilot.update(self.t, -self.plant.x[2], -self.plant.x[5])
        timeout = float(self.param("RC_OVERRIDE_TIME"))
        for i in range(N_RC):
            self.rc_radio[i] = radio[i]
            ov = self.rc_override[i]
            active = ov > 0 and (timeout < 0 or (timeout > 0 and self.t - self.rc_override_t[i] < timeout))
            self.rc[i] = ov if active else radio[i]

    def override_active(self, ch: int) -> bool:
        timeout = float(self.param("RC_OVERRIDE_TIME"))
        i = ch - 1
        return self.rc_override[i] > 0 and (timeout < 0 or (timeout > 0 and self.t - self.rc_override_t[i] < timeout))

    def _norm(self, ch: int) -> float:
        p = self.params
        k = self._k_rc[ch]
        return norm_input_dz(self.rc[ch - 1], p[k[0]][0], p[k[1]][0], p[k[2]][0], p[k[3]][0], bool(p[k[4]][0]))

    def _throttle_range(self) -> tuple[int, int, int]:
        """(RCn_MIN, RCn_MAX, RCn_MIN + RCn_DZ) of the throttle channel, in whole us."""
        k = self._k_rc[int(self.param("RCMAP_THROTTLE"))]
        p = self.params
        lo, hi = int(p[k[0]][0]), int(p[k[2]][0])
        return lo, hi, lo + int(p[k[3]][0])

    def _throttle_control(self) -> float:
        """channel_throttle->get_control_in() / 1000: 0..1 above RC3_MIN + dead zone, in
        RC_Channel::pwm_to_range_dz's integer arithmetic (control_in is an int16 of 0..1000)."""
        ch = int(self.param("RCMAP_THROTTLE"))
        k = self._k_rc[ch]
        lo, hi, low = self._throttle_range()
        r = int(clamp(int(self.rc[ch - 1]), lo, hi))
        if self.params[k[4]][0]:
            r = hi - (r - lo)
        return (1000 * (r - low) // (hi - low)) / 1000.0 if r > low and hi > low else 0.0

    def _throttle_mid(self) -> int:
        """RC_Channel::get_control_mid(): control_in at (RCn_MIN + RCn_MAX) / 2 (484 of 1000
        for 1000..2000 with the throttle's 30 us dead zone), 500 if degenerate
        (Copter::get_throttle_mid's divide-by-zero guard)."""
        lo, hi, low = self._throttle_range()
        mid = 1000 * ((lo + hi) // 2 - low) // (hi - low) if hi > low else 0
        return mid if 0 < mid < 1000 else 500

    # -- controllers -------------------------------------------------------------------
    def _set_yaw_target_from_state(self) -> None:
        self._yaw_t = float(q_to_euler(self.plant.x[6:10])[2])

    def _pilot_attitude_targets(self, dt: float):
        """STABILIZE/ALT_HOLD: (roll_t, pitch_t, yaw_rate_t) from the sticks."""
        amax = math.radians(self.param("ANGLE_MAX") / 100.0)
        r_in = self._norm(int(self.param("RCMAP_ROLL")))
        p_in = self._norm(int(self.param("RCMAP_PITCH")))
        y_in = self._norm(int(self.param("RCMAP_YAW")))
        roll_t, pitch_t = rc_input_to_roll_pitch(r_in, p_in, amax, amax)
        yaw_rate = math.radians(self.param("PILOT_Y_RATE")) * input_expo(y_in, float(self.param("PILOT_Y_EXPO")))
        return roll_t, pitch_t, yaw_rate

    def _attitude_to_rates(self, roll_t, pitch_t, yaw_rate_t, dt):
        """Angle P (ATC_ANG_*_P) on the body-frame attitude error, yaw-rate feed-forward."""
        x = self.plant.x
        q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
        yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
        self._yaw_t += yaw_rate_t * dt
        e = math.remainder(self._yaw_t - yaw, 2.0 * math.pi)
        if abs(e) > self._YAW_ERR_MAX:
            self._yaw_t = yaw + math.copysign(self._YAW_ERR_MAX, e)
        # target quaternion (2.28), then q_e = Q^-1 (x) Q_t in body axes
        cr, sr = math.cos(0.5 * roll_t), math.sin(0.5 * roll_t)
        cp, sp = math.cos(0.5 * pitch_t), math.sin(0.5 * pitch_t)
        cy, sy = math.cos(0.5 * self._yaw_t), math.sin(0.5 * self._yaw_t)
        t0 = cr * cp * cy + sr * sp * sy
        t1 = sr * cp * cy - cr * sp * sy
        t2 = cr * sp * cy + sr * cp * sy
        t3 = cr * cp * sy - sr * sp * cy
        # conj(q) (x) t
        w = q0 * t0 + q1 * t1 + q2 * t2 + q3 * t3
        vx = q0 * t1 - q1 * t0 - q2 * t3 + q3 * t2
        vy = q0 * t2 + q1 * t3 - q2 * t0 - q3 * t1
        vz = q0 * t3 - q1 * t2 + q2 * t1 - q3 * t0
        if w < 0:
            w, vx, vy, vz = -w, -vx, -vy, -vz
        n = math.sqrt(vx * vx + vy * vy + vz * vz)
        k = 2.0 * math.atan2(n, w) / n if n > 1e-12 else 2.0
        kr, kp, ky = self.param("ATC_ANG_RLL_P"), self.param("ATC_ANG_PIT_P"), self.param("ATC_ANG_YAW_P")
        # yaw-rate feed-forward: earth z in body axes = R_ib e3 (2.30)
        ez = (2.0 * (q1 * q3 - q0 * q2), 2.0 * (q2 * q3 + q0 * q1), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
        return (kr * k * vx + yaw_rate_t * ez[0], kp * k * vy + yaw_rate_t * ez[1], ky * k * vz + yaw_rate_t * ez[2])

    def _rates_to_torque(self, rt, dt):
        """Rate PI on angular acceleration, times the inertia, plus the gyroscopic term."""
        x = self.plant.x
        w = (x[10], x[11], x[12])
        I = self.plant.inertia
        tau = []
        for i in range(3):
            err = clamp(rt[i], -self._RATE_MAX, self._RATE_MAX) - w[i]
            self._int_rate[i] = clamp(self._int_rate[i] + self._RATE_KI * err * dt, -self._RATE_I_MAX, self._RATE_I_MAX)
            tau.append(I[i] * (self._RATE_KP * err + self._int_rate[i]))
        # + omega x (I omega): cancel the gyroscopic term of (4.4)
        Iw = (I[0] * w[0], I[1] * w[1], I[2] * w[2])
        tau[0] += w[1] * Iw[2] - w[2] * Iw[1]
        tau[1] += w[2] * Iw[0] - w[0] * Iw[2]
        tau[2] += w[0] * Iw[1] - w[1] * Iw[0]
        return tau

    def _cos_tilt(self) -> float:
        x = self.plant.x
        return 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])

    def _stabilize_throttle(self, thr_ctl: float) -> float:
        """Mode::get_pilot_desired_throttle(): mid stick = MOT_THST_HOVER, then angle boost.
        ``thr_ctl`` = throttle control_in / 1000. The stick is first normalised about
        mid_stick = get_control_mid() (two branches, so that the centred stick, 1500 us, is
        exactly 0.5 and hence exactly MOT_THST_HOVER), then the expo curve."""
        ctl, mid = round(thr_ctl * 1000.0), self._throttle_mid()
        thr_in = ctl * 0.5 / mid if ctl < mid else 0.5 + (ctl - mid) * 0.5 / (1000 - mid)
        thr_mid = clamp(float(self.param("MOT_THST_HOVER")), THST_HOVER_MIN, THST_HOVER_MAX)
        expo = clamp(-(thr_mid - 0.5) / 0.375, -0.5, 1.0)
        return self._boosted(thr_in * (1.0 - expo) + expo * thr_in ** 3)

    def _boosted(self, throttle: float) -> float:
        """AC_AttitudeControl_Multi::get_throttle_boosted: / cos(tilt), fading out when inverted."""
        c = self._cos_tilt()
        inverted = clamp(10.0 * c, 0.0, 1.0)
        return throttle * inverted / clamp(c, 0.1, 1.0)

    def _climb_from_stick(self) -> float:
        """Mode::get_pilot_desired_climb_rate() with THR_DZ, PILOT_SPEED_UP (m/s)."""
        from sitl_ctl.control.altitude import pilot_climb_rate

        up = self.param("PILOT_SPEED_UP") * 0.01
        dn = (self.param("PILOT_SPEED_DN") or self.param("PILOT_SPEED_UP")) * 0.01
        return pilot_climb_rate(self._throttle_control() * 1000.0, 500.0, float(self.param("THR_DZ")), up, dn)

    def _vertical_thrust(self, climb_t: float, dt: float) -> float:
        """P position / PI velocity on altitude -> thrust (N), tilt-compensated."""
        x = self.plant.x
        alt, v_up = -x[2], -x[5]
        self._alt_t = clamp(self._alt_t + climb_t * dt, alt - self._ALT_ERR_MAX, alt + self._ALT_ERR_MAX)
        v_t = clamp(climb_t + self._ALT_KP * (self._alt_t - alt), -self._CLIMB_MAX, self._CLIMB_MAX)
        err = v_t - v_up
        self._int_vz = clamp(self._int_vz + self._VZ_KI * err * dt, -self._VZ_I_MAX, self._VZ_I_MAX)
        a_up = self._VZ_KP * err + self._int_vz
        t = (self.vehicle.mass_kg * (self.vehicle.g_m_s2 + a_up)
             / clamp(self._cos_tilt(), self._COS_TILT_MIN_VERTICAL, 1.0))
        return clamp(t, 0.0, self.max_thrust_n)

    def _autopilot(self, dt: float):
        """(thrust_n, torque_nm) of the flight mode, or None when disarmed."""
        if not self.armed:
            self._int_rate = [0.0, 0.0, 0.0]
            return None
        if self.mode == GUIDED_NOGPS:
            g = self._guided
            timeout = float(self.param("GUID_TIMEOUT"))
            if g is None or self.t - g[0] > timeout:
                rates = self._attitude_to_rates(0.0, 0.0, 0.0, dt)  # level, hold heading
                thrust = self._vertical_thrust(0.0, dt)
            else:
                _t, q, body_rates, value, use_thrust = g
                if q is None:
                    rates = body_rates
                    self._set_yaw_target_from_state()
                else:
                    e = q_to_euler(np.array(q))
                    self._yaw_t = float(e[2])
                    rates = self._attitude_to_rates(float(e[0]), float(e[1]), 0.0, dt)
                    rates = (rates[0] + body_rates[0], rates[1] + body_rates[1], rates[2] + body_rates[2])
                if use_thrust:
                    # set_throttle_out(thrust, apply_angle_boost=true, ...) in angle_control_run
                    thrust = clamp(self._boosted(clamp(value, 0.0, 1.0)), 0.0, 1.0) * self.max_thrust_n
                    self._alt_t = -self.plant.x[2]
                else:
                    thrust = self._vertical_thrust(value, dt)
            return thrust, self._rates_to_torque(rates, dt)
        roll_t, pitch_t, yaw_rate = self._pilot_attitude_targets(dt)
        rates = self._attitude_to_rates(roll_t, pitch_t, yaw_rate, dt)
        if self.mode == ALT_HOLD:
            thrust = self._vertical_thrust(self._climb_from_stick(), dt)
        else:
            tc = self._throttle_control()
            thrust = clamp(self._stabilize_throttle(tc), 0.0, 1.0) * self.max_thrust_n
            if tc <= 0.0:
                self._int_rate = [0.0, 0.0, 0.0]  # throttle at zero: relax the rate controller
        return thrust, self._rates_to_torque(rates, dt)

    # -- physics -----------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """One physics step: pilot/RC, autopilot, motors (and passthrough), plant, sensors."""
        self._update_rc()
        cmd = self._autopilot(dt)
        pwm_ctrl = None
        if cmd is not None:
            self.thrust_n, tau = cmd
            self.torque_nm = tuple(tau)
            pwm_ctrl, _sat = self.mixer.pwm_from_thrust_torque(self.thrust_n, tau)
        for i in range(N_MOTORS):
            f = int(self.params[self._k_servo[i]][0])
            if SERVO_FUNCTION_RCIN1 <= f <= SERVO_FUNCTION_RCIN16:
                self.pwm_out[i] = float(self.rc[f - SERVO_FUNCTION_RCIN1])  # RCINn passthrough, armed or not
            elif f == SERVO_FUNCTION_MOTOR1 + i and pwm_ctrl is not None:
                self.pwm_out[i] = float(pwm_ctrl[i])
            else:
                self.pwm_out[i] = PWM_MOTOR_STOPPED_US
        self.plant.step_pwm(dt, self.pwm_out, self.wind_ned)
        self.t += dt
        self._ground()
        self.stats["physics_steps"] += 1
        self._sample_sensors()
        if self._engage_pending and self.t >= self.cfg.engage_at_s:
            self._engage_pending = False  # once: the switch may be flipped back later
            self.pilot.set_engage(True)

    def _ground(self) -> None:
        """Flat ground at D = 0: no falling through it; resting there when thrust < weight."""
        x = self.plant.x
        if x[2] >= 0.0:
            thrust = sum(max(0.0, p - self.vehicle.pwm_zero_thrust_us) for p in self.pwm_out) * self.vehicle.c_f_n_per_us
            if x[5] > 0.0 or thrust < self.vehicle.weight_n:
                yaw = float(q_to_euler(x[6:10])[2])
                x[2] = 0.0
                x[3:6] = 0.0
                x[6:10] = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
                x[10:13] = 0.0
                self.plant.accel_ned_m_s2 = np.zeros(3)
                self.landed = True
        else:
            self.landed = False

    def _sample_sensors(self) -> None:
        for s in self.sensors.poll(self.t, self.plant.x, self.plant.accel_ned_m_s2):
            name = type(s).__name__
            if name == "ImuSample":
                self.imu = s
            elif name == "MagSample":
                self.mag = s
            else:
                self.gps = s
