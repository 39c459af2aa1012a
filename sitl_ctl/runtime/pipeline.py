"""The per-tick pipeline shared by ``sitl-ctl fly`` and ``sitl-ctl replay``:

    MAVLink messages -> records -> estimator -> VehicleState -> controller -> output -> command

``Pipeline.on_message(t_rx_s, msg)`` takes every received message in order;
``Pipeline.tick(t_s)`` runs one control step and returns the MAVLink messages to send
(exactly one command per control tick). Nothing in here reads a clock, touches a socket or
draws an unseeded random number: the determinism rule is in ``sitl_ctl.runtime.loop``'s
docstring. Briefly, the math depends only on

* the messages' content and order: every record carries the *vehicle's* time from the
  message's own time field (time_boot_ms / time_usec), and the estimator's state and each
  input's age are evaluated at the newest vehicle time seen;
* the tick times ``t_s`` (the tlog stamps of the commands sent, wall time base) -- or, in
  the lockstep time base, not even those: tick k then runs at t0_v + k / rate.

``tick(t_s, log=False)`` is the same step without the log row (a replay that keeps no log);
the per-tick path is written in plain floats where NumPy on 3-vectors would cost more than
the math (finiteness, norms, the horizontal error), and what does not change per tick (the
angles encoder of the stick map, the record dispatch, m g) is bound once:
tests/test_pipeline_fast.py checks that bytes and rows are those of the straightforward code.

The first ``tick`` is the engage: the reference is anchored where the vehicle is then
(the thesis's semi-automatic mode: the desired position is held or moved horizontally from
there; the altitude stays with the pilot) and the controller is reset. Where the thrust of
a rates/motors command comes from is the altitude mode (``sitl_ctl.control.altitude``):
the pilot's stick passed through (pilot), our altitude loop on the stick's climb rate
(hold), or the controller's own u_t tracking the reference's altitude too (auto).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Mapping

import numpy as np

from sitl_ctl.control.registry import TrajectoryKind, trajectory_kind
from sitl_ctl.frames import q_to_euler
from sitl_ctl.link.decode import finite_values
from sitl_ctl.link.encode import CommandError
from sitl_ctl.records import (AttitudeSample, ControlOutput, GpsSample, ImuSample, LocalPositionSample,
                              MagSample, RcSample, ReferenceSample, VehicleState)
from sitl_ctl.runtime import outputs as out_mod
from sitl_ctl.control.altitude import AltitudeMode
from sitl_ctl.runtime.outputs import AnglesSettings, MotorsSettings, OutputMode, RatesSettings

__all__ = ["PipelineConfig", "Pipeline", "TickError", "AutopilotEstimator", "AnchoredReference", "CONSUMED_TYPES",
           "IMU_TYPES", "imu_for_autopilot", "decode_message", "is_command"]


class TickError(RuntimeError):
    """A tick produced something that must not be sent (NaN, infinity)."""


# ---------------------------------------------------------------------------------------
# Configuration (everything the pipeline's result depends on, besides its inputs)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PipelineConfig:
    output: str = OutputMode.ANGLES.value
    controller: str = "two-step"
    gains: str | None = None  # preset name or TOML path; None = the controller's default
    trajectory: str = "hover"
    trajectory_kw: dict = field(default_factory=dict)
    rate_hz: float = 100.0
    time_base: str = "wall"  # "wall": tick times are the tlog stamps; "lockstep": vehicle time
    estimator: str = "autopilot"  # "autopilot": ATTITUDE_QUATERNION + LOCAL_POSITION_NED; "ecf"
    vehicle: str | None = None  # VehicleParams TOML (None = packaged QAV250)
    target_system: int = 1
    target_component: int = 1
    yaw_mode: str = "setpoint"  # hold the heading of the engage moment (thesis form: "thesis")
    max_tilt_deg: float = 30.0
    vehicle_params: dict = field(default_factory=dict)  # autopilot parameters read at preflight
    dry_run: bool = False
    altitude: str | None = None  # pilot | hold | auto (sitl_ctl.control.altitude); None = the output's default
    autopilot: str = "ardupilot"  # whose thrust semantics (ardupilot: angle boost; px4), set at preflight
    # What the GPS and compass stamps mean (link.decode): "as-stamped" (the embedded vehicle,
    # the simulator: stamps are measurement times), "ardupilot" (ARDUPILOT_TIMING: GPS_RAW_INT
    # stamped when the fix arrived, a compass reading the mean of the last 0.1 s), or "auto":
    # ardupilot for an ArduPilot vehicle, as-stamped otherwise, fixed at its first message.
    sensor_timing: str = "as-stamped"
    # Which IMU message feeds the ECF (one IMU: two would interleave two sensors' samples):
    # SCALED_IMU, RAW_IMU (ArduPilot fills it in SCALED_IMU's units, microsecond stamps),
    # HIGHRES_IMU (PX4, SI), SCALED_IMU2/3; "auto": the one the session asks for (SCALED_IMU
    # from ArduPilot, HIGHRES_IMU from PX4), set before the first message, and in a replay
    # without a session the first IMU message in the log. The autopilot estimator's omega
    # takes SCALED_IMU under "auto".
    imu: str = "auto"
    # The decimal year the ECF evaluates the World Magnetic Model on (its reference field).
    # None: fixed when a session starts (the UTC clock then, recorded in session.json) or, in
    # a replay of a log without one, from the log's first stamp -- never read from the clock
    # while the pipeline runs, so a replay gives the same bits as the flight.
    mag_year: float | None = None

    def __post_init__(self) -> None:
        OutputMode(self.output)
        from sitl_ctl.control.altitude import AltitudeMode, default_altitude

        if self.altitude is None:
            object.__setattr__(self, "altitude", default_altitude(self.output))
        try:
            AltitudeMode(self.altitude)
        except ValueError:
            raise ValueError(f"altitude must be pilot, hold or auto, got {self.altitude!r}") from None
        if self.output == OutputMode.ANGLES.value and self.altitude != AltitudeMode.PILOT.value:
            raise ValueError(f"--altitude {self.altitude} needs --output rates or motors: angles leaves the "
                             "throttle to the pilot (in ALT_HOLD the autopilot holds the altitude on it)")
        if self.sensor_timing not in ("as-stamped", "ardupilot", "auto"):
            raise ValueError(f"sensor_timing must be as-stamped, ardupilot or auto, got {self.sensor_timing!r}")
        if self.imu != "auto" and self.imu not in IMU_TYPES:
            raise ValueError(f"imu must be auto or one of {', '.join(IMU_TYPES)}, got {self.imu!r}")
        if self.autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot must be 'ardupilot' or 'px4', got {self.autopilot!r}")
        if self.time_base not in ("wall", "lockstep"):
            raise ValueError(f"time_base must be 'wall' or 'lockstep', got {self.time_base!r}")
        if self.estimator not in ("autopilot", "ecf"):
            raise ValueError(f"estimator must be 'autopilot' or 'ecf', got {self.estimator!r}")
        if self.mag_year is not None and not (math.isfinite(self.mag_year) and 1900.0 <= self.mag_year <= 2100.0):
            raise ValueError(f"mag_year must be a decimal year, got {self.mag_year!r}")
        from sitl_ctl.runtime.loop import check_rate

        check_rate(self.rate_hz)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "PipelineConfig":
        known = set(PipelineConfig.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unrecognized pipeline config key(s): {', '.join(unknown)}")
        return PipelineConfig(**dict(d))


# ---------------------------------------------------------------------------------------
# Decoding (MAVLink units -> SI records stamped with the vehicle's time)
# ---------------------------------------------------------------------------------------


# The messages a pipeline consumes (what the session requests); everything else is ignored,
# so that, e.g., ArduPilot's default GLOBAL_POSITION_INT (the EKF's, not a GNSS fix) never
# reaches the estimator as a GPS sample. Replay decodes exactly these.
# The IMU messages, in the order "auto" prefers them in a log (PipelineConfig.imu).
IMU_TYPES = ("SCALED_IMU", "RAW_IMU", "HIGHRES_IMU", "SCALED_IMU2", "SCALED_IMU3")
CONSUMED_TYPES = frozenset({"ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GPS_RAW_INT",
                            "RC_CHANNELS", "MANUAL_CONTROL", *IMU_TYPES})  # MANUAL_CONTROL: PX4's pilot input


def imu_for_autopilot(autopilot: str) -> str:
    """The IMU message a live session asks for: PX4 streams HIGHRES_IMU (SI, its IMU's own
    sample stamps); ArduPilot SCALED_IMU (ms stamps; RAW_IMU is in its SRn stream groups)."""
    return "HIGHRES_IMU" if autopilot == "px4" else "SCALED_IMU"


def decode_message(msg, decoder=None):
    """One MAVLink message -> a tuple of records, or None (not consumed, or bad values).

    ``sitl_ctl.link.decode.Decoder`` does the units and rejects what is not finite or not
    physical (it counts them); records carry the vehicle's time from the message.
    """
    if msg.get_type() not in CONSUMED_TYPES:
        return None
    if decoder is None:
        from sitl_ctl.link.decode import Decoder

        decoder = Decoder()
    recs = decoder.decode(msg)
    return tuple(recs) if recs else None


# ---------------------------------------------------------------------------------------
# Estimator from the autopilot's own estimates (the default over MAVLink)
# ---------------------------------------------------------------------------------------


class AutopilotEstimator:
    """VehicleState from ATTITUDE_QUATERNION (Q, omega) and LOCAL_POSITION_NED (P, V).

    The same interface as ``sitl_ctl.estimation.StateEstimator`` (on_* and ``state(t)``);
    ages are ``t - sample time`` on the vehicle's clock.
    """

    def __init__(self) -> None:
        self.att: AttitudeSample | None = None
        self.pos: LocalPositionSample | None = None
        self.imu: ImuSample | None = None
        self._unit_q: tuple = (None, None)  # (attitude sample, its unit Q): once per sample

    def on_attitude(self, s: AttitudeSample) -> None:
        self.att = s

    def on_local_position(self, s: LocalPositionSample) -> None:
        self.pos = s

    def on_imu(self, s: ImuSample) -> None:
        self.imu = s

    def on_mag(self, s) -> None:
        pass

    def on_gps(self, s) -> None:
        pass

    @property
    def ready(self) -> bool:
        return self.att is not None and self.pos is not None

    def state(self, t_s: float) -> VehicleState:
        if not self.ready:
            raise TickError("no attitude or local position yet")
        att, pos, imu = self.att, self.pos, self.imu
        of, q = self._unit_q
        if of is not att:  # a new sample (ticks outnumber attitude messages)
            q = att.q
            # |Q| as np.linalg.norm computes it for a 1-D float vector, sqrt(q . q): the same float
            q = q / max(math.sqrt(float(q.dot(q))), 1e-12)
            self._unit_q = (att, q)
        omega = imu.gyro_rad_s if (imu is not None and imu.t_s >= att.t_s) else att.omega_rad_s
        return VehicleState(t_s, pos.p_ned_m, pos.v_ned_m_s, q, omega,
                            {"attitude": t_s - att.t_s, "local_position": t_s - pos.t_s})


def _make_estimator(kind: str, mag_year: float | None = None):
    if kind == "autopilot":
        return AutopilotEstimator()
    from sitl_ctl.estimation.estimator import EstimatorParams, StateEstimator  # the ECF on SCALED_IMU

    return StateEstimator("ecf", EstimatorParams(mag_year=mag_year))


# ---------------------------------------------------------------------------------------
# Reference anchored at the engage point
# ---------------------------------------------------------------------------------------


class AnchoredReference:
    """P_d(t) = P_engage + (P_ref(t - t0) - P_ref(0)); yaw likewise from the engage heading.

    Derivatives are the base reference's, unchanged (a shift in space and time).
    """

    def __init__(self, base, p0_ned_m: np.ndarray, yaw0_rad: float, t0_s: float) -> None:
        from sitl_ctl.control.reference import TableReference, _sample_from, shift_table

        self._sample_from = _sample_from
        self._shift_table = shift_table
        self.base = base
        s0 = base.sample(0.0)
        self._dp = np.asarray(p0_ned_m, dtype=float) - s0.p
        self._dyaw = float(yaw0_rad) - float(s0.yaw_rad)
        self._shift = np.array([*self._dp.tolist(), self._dyaw])
        self.t0_s = float(t0_s)
        # a reference sampled from its kernel's table: shifted there, one ReferenceSample a tick
        self._table = base.table if type(base).sample is TableReference.sample else None
        # a steady table (hover) is computed and shifted once; each tick gets a fresh copy
        self._steady = None
        if self._table is not None and base.steady:
            self._steady = self._table(0.0)
            shift_table(self._steady, self._shift)

    @property
    def tabled(self) -> bool:
        """True when the base reference is sampled from its kernel's table (``table_at``)."""
        return self._table is not None

    def table_at(self, t_s: float):
        """The anchored table at t, a fresh array (rows: P_d and its derivatives 1..4;
        column 3: the yaw and its derivatives); only for a tabled base reference."""
        if self._steady is not None:
            return self._steady.copy()
        d = self._table(float(t_s) - self.t0_s)  # a new table per call: shifted in place
        self._shift_table(d, self._shift)
        return d

    def sample_of(self, t_s: float, table) -> ReferenceSample:
        """The sample at t whose arrays are views of ``table_at(t)``'s rows."""
        return self._sample_from(float(t_s), table)

    def sample(self, t_s: float) -> ReferenceSample:
        t = float(t_s)
        if self._table is None:
            s = self.base.sample(t - self.t0_s)
            return ReferenceSample(t, s.p + self._dp, s.v, s.a, s.j, s.s,
                                   float(s.yaw_rad) + self._dyaw, s.yaw_rate_rad_s, s.yaw_acc_rad_s2)
        return self._sample_from(t, self.table_at(t))


# ---------------------------------------------------------------------------------------
# Commands (built by sitl_ctl.link.encode, through runtime.outputs)
# ---------------------------------------------------------------------------------------


def is_command(msg) -> bool:
    """True for a message a control tick sends. Not one: a release (all channels released),
    nor PX4's neutral setpoint (attitude and thrust, body rates ignored: ``link.px4``),
    streamed before the OFFBOARD switch and during the release."""
    t = msg.get_type()
    if t == "SET_ATTITUDE_TARGET":
        return msg.type_mask == out_mod.encode.ATTITUDE_TARGET_RATES_MASK
    if t == "RC_CHANNELS_OVERRIDE":
        return not out_mod.is_release(msg)
    return False


# ---------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------


class TickResult:
    """One tick's messages and what produced them. ``row`` (the log row; None from
    ``tick(t, log=False)``) is built when first read, from values the tick captured: a live
    loop sends the command first and builds the row after, off the input-to-command path.
    So are ``ref`` and ``out`` after a compiled tick (from its reference table and the law's
    output record, both the tick's own)."""

    __slots__ = ("messages", "command", "state", "horizontal_error_m", "_ref", "_out", "_row", "_row_of")

    def __init__(self, messages: list, row_of, command, state: VehicleState, ref, out,
                 horizontal_error_m: float) -> None:
        self.messages = messages
        self.command = command  # the MAVLink command message (== messages[0])
        self.state = state
        self._ref = ref  # a ReferenceSample, or (builder, its arguments)
        self._out = out  # a ControlOutput, or (builder, its arguments)
        self.horizontal_error_m = horizontal_error_m
        self._row = None
        self._row_of = row_of  # (builder, its arguments), or None: no row

    @property
    def ref(self) -> ReferenceSample:
        r = self._ref = _built(self._ref)
        return r

    @property
    def out(self) -> ControlOutput:
        o = self._out = _built(self._out)
        return o

    @property
    def row(self) -> dict | None:
        if self._row_of is not None:
            build, args = self._row_of
            self._row_of = None
            self._row = build(self.ref, self.out, *args)
        return self._row


class Pipeline:
    """estimator -> controller -> output encoder; see the module docstring for the rules."""

    def __init__(self, config: PipelineConfig, *, controller=None, estimator=None, reference=None,
                 vehicle=None) -> None:
        from sitl_ctl.model.params import load_vehicle

        self.config = config
        self.mode = OutputMode(config.output)
        self.vehicle = vehicle if vehicle is not None else load_vehicle(config.vehicle)
        self.controller = controller if controller is not None else self._build_controller()
        self.estimator = estimator if estimator is not None else _make_estimator(config.estimator, config.mag_year)
        if reference is None and trajectory_kind(config.trajectory) is TrajectoryKind.STICKS:  # the pilot's (4.2.2)
            from sitl_ctl.control.stick_reference import StickReference

            reference = StickReference(**dict(config.trajectory_kw))
            if self.mode is OutputMode.ANGLES:  # the stick channels with the default map (RCMAP at engage)
                reference.check_channels({}, (1, 2, 4))
        if reference is None:
            from sitl_ctl.control.reference import make_reference

            reference = make_reference(config.trajectory, **dict(config.trajectory_kw))
        self.base_reference = reference
        self.reference: AnchoredReference | None = None
        self.set_vehicle_params(config.vehicle_params, config.target_system, config.target_component)
        self.mixer = None
        if self.mode is OutputMode.MOTORS:
            from sitl_ctl.model.mixer import Mixer

            self.mixer = Mixer(self.vehicle)
        self.period_s = 1.0 / config.rate_hz
        self.rc: RcSample | None = None
        self.t_vehicle_s = -math.inf  # newest vehicle time seen
        self.ticks = 0
        self.t0_vehicle_s = math.nan
        self.t_prev_s = math.nan
        self.t_engage_s = math.nan
        self.messages_in = 0
        self.p_set_offset_us = 0.0
        from sitl_ctl.link.decode import Decoder

        # ecf: GPS_RAW_INT's ground speed and course are the filter's velocity (Decoder
        # docstring: v_D = 0, the pilot holds the altitude). Without them the velocity is the
        # difference of low-passed positions, ~0.5 s late at the 0.3 Hz cutoff, and there is
        # no gravity aiding: measured, the circle then ended on the 5 m tracking bound at 6.9 s.
        self.decoder = Decoder(gps_raw_velocity=config.estimator == "ecf")
        self._apply_sensor_timing()
        # The ECF's position is the RC low-pass of the GPS (thesis 1.7). LOCAL_POSITION_NED is
        # the autopilot's own EKF estimate: fed to the same filter it is a second position
        # source with another origin (the EKF's, not the first fix) and newer stamps than the
        # GPS fix epochs, so the filter rejected every later fix as out of order ("gps_time")
        # and flew on the EKF while age.gps kept growing. With ecf it is not an input.
        self._local_position_is_input = config.estimator != "ecf"
        self._lockstep = config.time_base == "lockstep"
        self._age_keys: dict[str, str] = {}  # log column names, made once per key: "age.<k>_s"
        self._ctl_keys: dict[str, str] = {}  # "ctl.<k>"
        # (the autopilot estimator takes only SCALED_IMU's gyro for omega, as it always has)
        self._imu_type: str | None = (config.imu if config.imu != "auto" else
                                      "SCALED_IMU" if config.estimator == "autopilot" else None)
        self._compiled: tuple | None = None  # the steady ticks' compiled call, bound at the engage
        self._bind()

    def _bind(self) -> None:
        """What every tick and message would otherwise look up again: the estimator's inputs
        by record class, the thrust given in angles/rates (the angles encoder is bound with
        the settings, in set_vehicle_params)."""
        est = self.estimator
        h: dict[type, Any] = {ImuSample: est.on_imu, MagSample: est.on_mag, GpsSample: est.on_gps,
                              RcSample: self._on_rc}
        if hasattr(est, "on_attitude"):
            h[AttitudeSample] = est.on_attitude
        else:
            h[AttitudeSample] = _ignore
        h[LocalPositionSample] = est.on_local_position if self._local_position_is_input else _ignore
        self._handlers = h
        self._bound_estimator = est
        self.decoder.want_mag = type(est).on_mag is not AutopilotEstimator.on_mag  # its on_mag ignores them
        self._weight_n = self.vehicle.mass_kg * self.vehicle.g_m_s2

    def _on_rc(self, r: RcSample) -> None:
        self.rc = r

    def _build_controller(self):
        from sitl_ctl.control.registry import ControllerOptions, build_controller

        opts = ControllerOptions(yaw_mode=self.config.yaw_mode, max_tilt_deg=self.config.max_tilt_deg,
                                 mode="sampled")
        return build_controller(self.config.controller, self.vehicle, self.config.gains, opts)

    def set_vehicle_params(self, params: Mapping[str, float], target_system: int | None = None,
                           target_component: int | None = None, autopilot: str | None = None) -> None:
        """Settle the output settings from the autopilot's parameters (read at preflight).

        Allowed until the first tick; the messages fed before it are kept, so a live session
        can build the pipeline at connect time and a replay can build it from the final
        config: both see the same inputs and the same settings at every tick.
        """
        if getattr(self, "ticks", 0):
            raise RuntimeError("vehicle parameters are fixed once the pipeline has ticked")
        vp = {str(k): float(v) for k, v in dict(params).items()}
        self.config = replace(self.config, vehicle_params=vp,
                              autopilot=self.config.autopilot if autopilot is None else autopilot,
                              target_system=self.config.target_system if target_system is None else int(target_system),
                              target_component=(self.config.target_component if target_component is None
                                                else int(target_component)))
        self._target_system = self.config.target_system  # (on_message's filter, read per message)
        self.angles = AnglesSettings.from_params(vp) if self.mode is OutputMode.ANGLES else None
        self._angles_encoder = (out_mod.encode.AnglesEncoder(self.angles.stick_map) if self.angles is not None
                                else None)
        self.rates = RatesSettings.from_params(vp) if self.mode is OutputMode.RATES else None
        # motors: the passthrough map is known once SERVOn_FUNCTION is read (preflight)
        has_servo = all(f"SERVO{i}_FUNCTION" in vp for i in range(1, 5))
        self.motors = (MotorsSettings.from_params(vp) if self.mode is OutputMode.MOTORS and has_servo else None)
        self.throttle_ch = int(vp.get("RCMAP_THROTTLE", 3))
        from sitl_ctl.control.altitude import AltitudeLoop, AltitudeMode, AltitudeSettings

        self.altitude_mode = AltitudeMode(self.config.altitude)
        self.altitude = None  # hold / auto: our altitude loop (sitl_ctl.control.altitude)
        if self.altitude_mode is not AltitudeMode.PILOT:
            self.altitude = AltitudeLoop(AltitudeSettings.from_params(self.config.altitude, vp, self.config.autopilot),
                                         self.vehicle.mass_kg, self.vehicle.g_m_s2)
            self._throttle_stick = RatesSettings.from_params(vp)  # the stick's calibration (hold)

    @property
    def driven_channels(self) -> tuple[int, ...]:
        """RC channels this output overrides (released on disengage)."""
        if self.mode is OutputMode.ANGLES:
            a = self.angles
            return (a.roll_ch, a.pitch_ch, a.yaw_ch) if a.yaw_control else (a.roll_ch, a.pitch_ch)
        if self.mode is OutputMode.MOTORS:
            return tuple(self.motors.motor_channels)
        return ()

    @staticmethod
    def from_config(d: Mapping[str, Any]) -> "Pipeline":
        return Pipeline(PipelineConfig.from_dict(d))

    # -- input --------------------------------------------------------------------------
    def _apply_sensor_timing(self) -> None:
        from sitl_ctl.link.decode import ARDUPILOT_TIMING

        timing = ARDUPILOT_TIMING if self.config.sensor_timing == "ardupilot" else {}
        self.decoder.gps_delay_s = float(timing.get("gps_delay_s", 0.0))
        self.decoder.mag_delay_s = float(timing.get("mag_delay_s", 0.0))

    def resolve_sensor_timing(self, autopilot: str, imu: bool = True) -> None:
        """Settle ``sensor_timing="auto"`` and (``imu``) ``imu="auto"`` for the vehicle's
        autopilot ("ardupilot", "px4", ...) before its first message is fed, so that a replay
        built from the final config decodes every message as the live pipeline did."""
        if self.config.sensor_timing != "auto" and (self.config.imu != "auto" or not imu
                                                    or self.config.estimator != "ecf"):
            return
        if self.messages_in:
            raise RuntimeError("the sensor timing is fixed once messages have been fed")
        if self.config.sensor_timing == "auto":
            self.config = replace(self.config, sensor_timing="ardupilot" if autopilot == "ardupilot" else "as-stamped")
            self._apply_sensor_timing()
        if self.config.imu == "auto" and imu and self.config.estimator == "ecf":
            self.config = replace(self.config, imu=imu_for_autopilot(autopilot))
            self._imu_type = self.config.imu

    def on_message(self, t_rx_s: float, msg) -> None:
        """Feed one received message (t_rx_s unused by the math: see the module docstring)."""
        if msg._header.srcSystem != self._target_system:
            return
        mtype = msg.get_type()
        if mtype not in CONSUMED_TYPES:  # = decode_message(msg, self.decoder), inlined
            return
        if mtype in IMU_TYPES and mtype != self._imu_type:
            if self._imu_type is not None:
                return  # another IMU (or the same one in other units): one source only
            self._imu_type = mtype  # "auto" in a log: the first IMU message it holds
        recs = self.decoder.decode(msg)
        if not recs:
            return
        self.messages_in += 1
        est = self.estimator
        if est is not self._bound_estimator:  # replaced since: bind its inputs again
            self._bind()
        for r in recs:
            t_r = r.t_s
            if math.isfinite(t_r) and t_r > self.t_vehicle_s and not isinstance(r, GpsSample):
                self.t_vehicle_s = t_r
            handler = self._handlers.get(type(r))
            if handler is not None:  # the exact record classes (the common case)
                handler(r)
            elif isinstance(r, AttitudeSample):
                if hasattr(est, "on_attitude"):
                    est.on_attitude(r)
            elif isinstance(r, LocalPositionSample):
                if self._local_position_is_input:
                    est.on_local_position(r)
            elif isinstance(r, ImuSample):
                est.on_imu(r)
            elif isinstance(r, MagSample):
                est.on_mag(r)
            elif isinstance(r, GpsSample):
                est.on_gps(r)
            elif isinstance(r, RcSample):
                self.rc = r

    def dropped_types(self) -> frozenset[str]:
        """Message types ``on_message`` drops unread, whatever they hold: the IMU messages
        other than the one the estimator reads, once that one is fixed. (A replay reads
        only their headers: ``TlogReader(header_only=...)``.)"""
        if self._imu_type is None:
            return frozenset()
        return frozenset(IMU_TYPES) - {self._imu_type}

    @property
    def imu_type(self) -> str | None:
        """The IMU message the estimator reads (None: none has arrived under imu="auto")."""
        return self._imu_type

    @property
    def ready(self) -> bool:
        return getattr(self.estimator, "ready", True) and math.isfinite(self.t_vehicle_s)

    def pilot_throttle_us(self) -> float:
        if self.rc is None or len(self.rc.channels_us) < self.throttle_ch:
            return math.nan
        return float(self.rc.channels_us[self.throttle_ch - 1])

    # -- one step -----------------------------------------------------------------------
    def _tick_time(self, t_s: float) -> float:
        if self._lockstep:
            if self.ticks == 0:
                self.t0_vehicle_s = self.t_vehicle_s
            return self.t0_vehicle_s + self.ticks * self.period_s
        return float(t_s)

    def _altitude_given(self, state: VehicleState, ref: ReferenceSample, dt: float, first: bool) -> float | None:
        """hold/auto: the thrust the controller is given (hold) or None (auto: its own u_t)."""
        alt = self.altitude
        q = state.q
        self._cos_tilt = 1.0 - 2.0 * (float(q[1]) ** 2 + float(q[2]) ** 2)
        z, vz = float(state.p_ned_m[2]), float(state.v_ned_m_s[2])
        if first:
            alt.engage(-z)
        stick_in, mid = math.nan, 500
        if self.altitude_mode is AltitudeMode.HOLD:
            thr = self.pilot_throttle_us()
            if not math.isfinite(thr):
                raise TickError(f"--altitude hold needs the pilot's throttle stick (RC channel {self.throttle_ch}) "
                                "and none has arrived")
            stick_in, mid = out_mod.throttle_control_in(thr, self._throttle_stick)
        return alt.given_thrust_n(-z, -vz, self._cos_tilt, stick_in, mid, -float(ref.p[2]), -float(ref.v[2]), dt)

    def _thrust_n(self) -> tuple[float, float]:
        """(thrust given to the controller, P_set) -- the pilot's, in the semi-automatic mode.

        angles/rates: the autopilot turns the pilot's throttle into thrust and the pilot
        holds altitude, so the vertical thrust balances gravity: T = m g is given (only the
        horizontal part of mu_d then shapes Q_d). motors: P_set follows the pilot's throttle
        PWM one for one (App. G: "P_set is the thrust input of the system in PWM signal"),
        offset once at engage so that the throttle the autopilot was hovering with maps to
        the hover P_set (m g = (P_set - 1100) c_F, about 1865 us): the handover is bumpless
        and a stick movement of d us changes the thrust by d c_F, as (G.4)-(G.5) say. (The
        thesis's pilot flew the raw ESC range, where hover sits at 86 % stick; a SITL pilot's
        stick is centred at hover.) T = (P_set - 1100) c_F is given to the controller.
        """
        if self.mode is OutputMode.MOTORS:
            thr = self.pilot_throttle_us()
            if not math.isfinite(thr):
                raise TickError("motors output needs the pilot's throttle (RC_CHANNELS) and none has arrived")
            if self.ticks == 0:
                self.p_set_offset_us = self.vehicle.hover_pwm_set_us - thr
            p_set = thr + self.p_set_offset_us
            return float(self.mixer.thrust_from_p_set(p_set)), p_set
        return self._weight_n, math.nan  # m g

    def tick(self, t_s: float, log: bool = True) -> TickResult:
        """One control step at tick time ``t_s``; returns the messages to send and the log row.

        ``log=False`` builds no row (``TickResult.row`` is None): for a caller that keeps no
        log (a replay without --save/--plot). The messages and the state are the same.
        """
        if not self.ready:
            raise TickError("pipeline not ready: no attitude/position received yet")
        t = self._tick_time(t_s)
        state = self.estimator.state(self.t_vehicle_s)
        first = self.ticks == 0
        if first:
            from sitl_ctl.runtime.outputs import yaw_of

            self.t_engage_s = t
            if getattr(self.base_reference, "stateful", False):  # sticks: integrated per tick
                self.reference = self.base_reference.anchor(
                    state.p_ned_m, yaw_of(state.q), t, self.config.vehicle_params,
                    self.driven_channels if self.mode is not OutputMode.MOTORS or self.motors else ())
            else:
                self.reference = AnchoredReference(self.base_reference, state.p_ned_m, yaw_of(state.q), t)
            self._ref_stateful = getattr(self.reference, "stateful", False)
        else:
            dt = min(max(t - self.t_prev_s, 0.0), 5.0 * self.period_s)
            fast = self._compiled
            if fast is not None and dt > 0.0 and self.controller is fast[1]:
                return self._tick_compiled(t, state, dt, log)
        ref = (self.reference.advance(t, self.rc, state.q, self.t_vehicle_s) if self._ref_stateful
               else self.reference.sample(t))
        if first:
            self.controller.reset(state, ref)
            dt = self.period_s
        alt = self.altitude
        if alt is None:
            thrust_n, p_set = self._thrust_n()
        else:
            thrust_n = self._altitude_given(state, ref, dt, first)
        out = self.controller.step(t, state, ref, dt, thrust_n)
        if not _all_finite(out.q_d, out.omega_cmd_rad_s, out.torque_nm):
            raise TickError(f"controller output is not finite at t = {t:.3f} s")
        thrust_frac = None
        alt_extra = {}
        if alt is not None:  # the thrust sent, as a multiple of hover (bounded, finite)
            scale = alt.scale(out.thrust_n if thrust_n is None else thrust_n)
            if self.mixer is not None:
                p_set = self.mixer.p_set_from_thrust(scale * self._weight_n)  # (G.4)-(G.5)
            else:
                thrust_frac = alt.thrust_fraction(scale, self._cos_tilt)
            alt_extra = {"alt.target_m": alt.alt_t_m if self.altitude_mode is AltitudeMode.HOLD else -float(ref.p[2]),
                         "alt.climb_target_m_s": alt.climb_t_m_s, "alt.hover_learn": alt.learn,
                         "alt.thrust_scale": scale}
        pwm = None
        saturated = 0.0
        ts, tc = self.config.target_system, self.config.target_component
        mode = self.mode
        try:
            if mode is OutputMode.ANGLES:
                msg, extra = out_mod.angles_command(out, state, self.angles, ts, tc, encoder=self._angles_encoder)
            elif mode is OutputMode.RATES:
                if thrust_frac is None and not math.isfinite(self.pilot_throttle_us()):
                    raise TickError("rates output with --altitude pilot needs the pilot's throttle (RC_CHANNELS) "
                                    "and none has arrived")
                msg, extra = out_mod.rates_command(out, self.pilot_throttle_us(), self.rates, ts, tc,
                                                   int(round((t - self.t_engage_s) * 1e3)), thrust_frac)
            else:
                if self.motors is None:
                    raise TickError("motors output: SERVO1..4_FUNCTION were never read")
                pwm, sat = self.mixer.pwm_from_wrench(p_set, out.torque_nm)  # (G.7)-(G.10)
                saturated = float(bool(sat))
                msg, extra = out_mod.motors_command(pwm, self.motors, ts, tc), {"p_set_us": p_set}
        except CommandError as exc:  # the encoder refuses anything non-finite
            raise TickError(str(exc)) from None
        if alt_extra:
            extra.update(alt_extra)
        if first:
            self._compiled = self._bind_compiled()
        return self._result(t, state, ref, out, msg, extra, pwm, saturated, log)

    def _bind_compiled(self) -> tuple | None:
        """At the engage: (tick kernel, controller, angles encoder, yaw control, thrust) where
        the steady ticks can run as one compiled call (``runtime.compiled_tick``: angles output,
        the pilot's throttle, two-step or four-step, a tabled reference, the compiler on),
        else None."""
        if (self.mode is not OutputMode.ANGLES or self.altitude is not None
                or not isinstance(self.reference, AnchoredReference) or not self.reference.tabled
                or not self._angles_encoder.compiled):
            return None
        from sitl_ctl.control.common import thrust_arg
        from sitl_ctl.runtime.compiled_tick import TICK_KERNELS

        kernel = TICK_KERNELS.get(type(self.controller))
        if kernel is None:
            return None
        return kernel, self.controller, self._angles_encoder, bool(self.angles.yaw_control), thrust_arg(self._weight_n)

    def _tick_compiled(self, t: float, state: VehicleState, dt: float, log: bool) -> TickResult:
        """A steady tick's law, finiteness check and angles command in one compiled call
        (``runtime.compiled_tick``): the same values as the steps ``tick`` takes one by one."""
        kernel, ctl, enc, has_yaw, thrust = self._compiled
        d = self.reference.table_at(t)
        o, (invalid, finite, ok, roll, pitch, yaw_rate, pr, pp, py) = kernel(
            t, state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s, d, thrust, ctl._theta, ctl._P, ctl._M,
            dt, has_yaw, enc._P)
        # the output and reference records are built when read (TickResult), except where the
        # controller notes why its input was invalid (its _output) or the Python encoder runs
        out = ctl._output(t, o) if invalid else (ctl._output, (t, o))
        ts, tc = self.config.target_system, self.config.target_component
        if not finite:
            raise TickError(f"controller output is not finite at t = {t:.3f} s")
        if ok:
            msg = enc._message(ts, tc, pr, pp, py if has_yaw else None)
            extra = {"cmd.roll_rad": roll, "cmd.pitch_rad": pitch, "cmd.yaw_rate_rad_s": yaw_rate}
        else:  # inputs the compiled encoder does not take: its Python steps encode them or say why
            if type(out) is tuple:
                out = ctl._output(t, o)
            try:
                msg, extra = out_mod.angles_command(out, state, self.angles, ts, tc, encoder=enc)
            except CommandError as exc:
                raise TickError(str(exc)) from None
        return self._result(t, state, (self.reference.sample_of, (t, d)), out, msg, extra, None, 0.0, log,
                            d[0].tolist())

    def _result(self, t, state, ref, out, msg, extra, pwm, saturated, log, p_d=None) -> TickResult:
        """The end of a tick: counted, and its result (the log row's inputs captured now).
        ``ref`` and ``out`` may be (builder, arguments) (``TickResult``); ``p_d`` (a list
        that starts with P_d's x and y) is then the reference's position."""
        self.ticks += 1
        self.t_prev_s = t
        if p_d is None:
            p_d = ref.p.tolist()
        x, y, _ = state.p_ned_m.tolist()
        err_h = math.hypot(p_d[0] - x, p_d[1] - y)
        # the row's inputs as they are now (the pipeline's own values change with the next
        # message or tick); theta is the controller's copy of its estimates after this step
        row_of = ((self._row, (t, state, extra, msg, pwm, saturated, self.t_vehicle_s,
                               self.pilot_throttle_us(), getattr(self.controller, "theta", None)))
                  if log else None)
        return TickResult([msg], row_of, msg, state, ref, out, err_h)

    def _row(self, ref, out, t, state, extra, cmd, pwm, saturated, t_vehicle_s, pilot_throttle_us,
             theta) -> dict[str, Any]:
        row: dict[str, Any] = {
            "t_s": t,
            "t_vehicle_s": t_vehicle_s,
            "p_ned_m": state.p_ned_m, "v_ned_m_s": state.v_ned_m_s, "q": state.q, "omega_rad_s": state.omega_rad_s,
            "euler_rad": q_to_euler(state.q),  # (2.29), a new array
            "p_d": ref.p, "v_d": ref.v, "a_d": ref.a, "yaw_d_rad": ref.yaw_rad,
            "q_d": out.q_d, "mu_d_m_s2": out.mu_d_m_s2, "thrust_n": out.thrust_n, "torque_nm": out.torque_nm,
            "omega_cmd_rad_s": out.omega_cmd_rad_s, "saturated": saturated,
            "pilot_throttle_us": pilot_throttle_us,
        }
        keys = self._age_keys
        for k, v in state.ages_s.items():
            name = keys.get(k)
            if name is None:
                name = keys[k] = f"age.{k}_s"
            row[name] = v
        keys = self._ctl_keys
        ndarray = np.ndarray
        for k, v in out.internals.items():
            # a float64 array is what np.asarray(v, dtype=float) returns for it: v itself;
            # a float stays a float (the run log stores both as float64)
            if type(v) is float or (type(v) is ndarray and (v.dtype is _F64 or v.dtype == _F64)):
                arr = v
            else:
                try:
                    arr = np.asarray(v, dtype=float)
                except (TypeError, ValueError):
                    continue
            name = keys.get(k)
            if name is None:
                name = keys[k] = k if k.startswith("ctl.") else f"ctl.{k}"
            row[name] = arr
        if theta is not None and np.size(theta):
            row["ctl.theta"] = np.asarray(theta, dtype=float)
        if pwm is not None:
            row["pwm_us"] = np.asarray(pwm, dtype=float)
        row.update(out_mod.command_fields(cmd))
        row.update(extra)
        return row


_F64 = np.dtype(np.float64)


def _all_finite(*arrays) -> bool:
    """np.all(np.isfinite(a)) for each small vector, in scalar code (``finite_values`` on
    their values)."""
    vals = []
    for a in arrays:
        vals += (a.tolist() if type(a) is np.ndarray and a.ndim == 1 else
                 np.asarray(a, dtype=float).ravel().tolist())
    return finite_values(*vals)


def _built(x):
    """``x``, or what its (builder, arguments) build."""
    return x[0](*x[1]) if type(x) is tuple else x


def _ignore(_r) -> None:
    pass
