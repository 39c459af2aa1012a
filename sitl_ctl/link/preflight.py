"""What each autopilot must say before a session may fly it: the preflight policy.

The session (runtime/session.py) runs the phases; this module knows the autopilots:

- ArduPilot: the parameters the outputs and the altitude modes read (ANGLE_MAX, stick
  calibration RCn_MIN/TRIM/MAX/DZ/REVERSED through RCMAP_*, MOT_THST_HOVER, PILOT_*,
  THR_DZ), the GCS system id (MAV_GCS_SYSID, SYSID_MYGCS before 4.7) that must be ours for
  RC overrides to count, and the SERVOn_FUNCTION values of the motors handover; the
  ArduCopter flight modes each output flies in.
- PX4: the offboard failsafe and pilot-input parameters (link/px4.py), the rate PX4 wants
  for OFFBOARD, and why ``angles`` or an RC-less PX4 cannot do what was asked.
- Both: the streams each configuration needs (requested with SET_MESSAGE_INTERVAL), the
  rate each must reach, and which of them end the session when stale.

Every refusal is a ``PreflightError`` whose message says what to change.
"""
from __future__ import annotations

import math
from typing import Mapping

from sitl_ctl.link.ardupilot import COPTER_MODE_NUMBERS, COPTER_MODES  # noqa: F401 (COPTER_MODE_NUMBERS re-exported)
from sitl_ctl.link.connection import mavlink
from sitl_ctl.link.params import ParamClient
from sitl_ctl.runtime.outputs import OutputMode

__all__ = ["PreflightError", "ARDUCOPTER_MODES", "PREFERRED_MODE", "needs_rc", "needed_streams", "stale_checked",
           "px4_no_pilot", "read_ardupilot", "read_px4", "request_mode", "stream_rates", "stream_requirements",
           "stream_purpose", "imu_stream", "check_compass", "check_gps", "pilot_message", "watch_streams",
           "request_optional_streams", "OPTIONAL_STREAMS"]


class PreflightError(RuntimeError):
    """The vehicle is not fit for what was asked; the message says why and what to change."""


def _modes(*names: str) -> dict[int, str]:
    return {COPTER_MODE_NUMBERS[n]: n for n in names}


# ArduCopter custom modes each output may fly in (None: any), and the one we ask for.
ARDUCOPTER_MODES: dict[OutputMode, dict[int, str] | None] = {
    OutputMode.ANGLES: _modes("STABILIZE", "ALT_HOLD"), OutputMode.RATES: _modes("GUIDED_NOGPS"),
    OutputMode.MOTORS: None}
PREFERRED_MODE = {OutputMode.ANGLES: COPTER_MODE_NUMBERS["ALT_HOLD"], OutputMode.RATES: COPTER_MODE_NUMBERS["GUIDED_NOGPS"],
                  OutputMode.MOTORS: COPTER_MODE_NUMBERS["STABILIZE"]}

# Read from every ArduPilot: the stick scale and yaw feel (angles), the hover thrust
# (rates: stick -> thrust by ArduCopter's curve, outputs.py), the climb-rate scale
# (--altitude hold, control/altitude.py), the override timeout and the loop rate.
ARDUPILOT_PARAMS = ("ANGLE_MAX", "RC_OVERRIDE_TIME", "GUID_OPTIONS", "SCHED_LOOP_RATE", "PILOT_Y_RATE",
                    "PILOT_Y_EXPO", "RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW", "MOT_THST_HOVER",
                    "PILOT_SPEED_UP", "PILOT_SPEED_DN", "THR_DZ")
_RCMAP_DEFAULTS = (("ROLL", 1), ("PITCH", 2), ("THROTTLE", 3), ("YAW", 4))
_GCS_SYSID_NAMES = ("MAV_GCS_SYSID", "SYSID_MYGCS")  # 4.7+, older


def needs_rc(cfg, engage_now: bool) -> bool:
    """Whether the session needs the pilot's RC_CHANNELS: the engage switch, the stick
    set-point, or a pilot throttle (altitude pilot/hold). ``--altitude auto`` engaged at
    once needs none -- what an RC-less PX4 can fly."""
    return not (engage_now and cfg.altitude == "auto" and cfg.trajectory not in ("sticks", "pilot"))


def pilot_message(is_px4: bool) -> str:
    """The message carrying the pilot's sticks: PX4 passes on its own manual input (RC or a
    GCS joystick) as MANUAL_CONTROL; ArduPilot reports RC_CHANNELS."""
    return "MANUAL_CONTROL" if is_px4 else "RC_CHANNELS"


def needed_streams(cfg, max_hz: float = math.inf, rc: bool = True, pilot: str = "RC_CHANNELS") -> dict[str, float]:
    """Message -> requested rate (Hz). ATTITUDE_QUATERNION and SCALED_IMU belong to no
    ArduPilot SRn stream group, so SET_MESSAGE_INTERVAL is the only way to get them.
    ``rates`` also asks for ATTITUDE_TARGET: the vehicle's report of the target it flies,
    which shows a second sender's setpoints (runtime/failsafe.py ForeignTargetWatch)."""
    r = min(cfg.rate_hz, max_hz)
    s = {"ATTITUDE_QUATERNION": r, "LOCAL_POSITION_NED": min(r, 50.0), "RC_CHANNELS": min(r, 20.0),
         "GPS_RAW_INT": 5.0}
    if cfg.output != OutputMode.ANGLES.value:
        s["RC_CHANNELS"] = min(r, 50.0)  # the pilot's throttle goes into every command
    if not rc:
        del s["RC_CHANNELS"]
    elif pilot != "RC_CHANNELS":  # PX4 passes its pilot input on as it comes: a GCS joystick's 20 Hz
        s[pilot] = min(s.pop("RC_CHANNELS"), 20.0)
    if cfg.estimator == "ecf":
        s[imu_stream(cfg)] = r
    return s


def imu_stream(cfg, autopilot: str = "ardupilot") -> str:
    """The IMU message the ECF reads (PipelineConfig.imu, settled for the vehicle at connect)."""
    from sitl_ctl.runtime.pipeline import imu_for_autopilot

    return cfg.imu if cfg.imu != "auto" else imu_for_autopilot(autopilot)


def stream_purpose(name: str, cfg) -> str:
    """What the session reads a stream for (the preflight's words when it is missing)."""
    from sitl_ctl.runtime.pipeline import IMU_TYPES

    ecf = cfg.estimator == "ecf"
    if name in IMU_TYPES:
        return "the complementary filter's gyro, accelerometer and compass (--estimator ecf)"
    return {"ATTITUDE_QUATERNION": "the autopilot's attitude" + (" (logged beside ours)" if ecf else ""),
            "LOCAL_POSITION_NED": "the autopilot's position" + (" (logged beside ours)" if ecf else ""),
            "GPS_RAW_INT": ("the complementary filter's position and ground velocity" if ecf
                            else "the GPS fix check"),
            "RC_CHANNELS": "the pilot's sticks, throttle and engage switch",
            "MANUAL_CONTROL": "the pilot's sticks (PX4)",
            "ATTITUDE_TARGET": "the foreign-setpoint watch"}.get(name, "the session")


def check_compass(imu: str, msg) -> None:
    """The ECF's heading needs the compass the IMU message carries ([27]'s magnetometer)."""
    if msg is None:
        return
    mag = [float(getattr(msg, k)) for k in ("xmag", "ymag", "zmag")]
    if not all(math.isfinite(v) for v in mag) or all(v == 0.0 for v in mag):
        raise PreflightError(f"{imu} carries no magnetometer (xmag, ymag, zmag = {mag}): --estimator ecf "
                             "needs the vehicle's compass for its heading")


def stale_checked(cfg, rc: bool = True, pilot: str = "RC_CHANNELS") -> tuple[str, ...]:
    """Streams whose staleness ends a session (GPS_RAW_INT is checked in preflight only;
    ecf: the filter's inputs, the GPS fix's age is checked on the estimate)."""
    s = [imu_stream(cfg)] if cfg.estimator == "ecf" else ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"]
    if cfg.output != OutputMode.ANGLES.value and rc:
        s.append(pilot)
    return tuple(s)


def px4_no_pilot(cfg, engage_now: bool) -> str:
    need = []
    if not engage_now:
        need.append("the engage switch")
    if cfg.altitude in ("pilot", "hold"):
        need.append(f"the pilot's throttle (--altitude {cfg.altitude})")
    if cfg.trajectory in ("sticks", "pilot"):
        need.append("the pilot's sticks (--trajectory sticks)")
    return ("this PX4 has no pilot input (no MANUAL_CONTROL stream: no RC and no GCS joystick), so nothing "
            f"gives {' and '.join(need) or 'the session'}: fly --output rates --altitude auto --engage-now")


async def read_ardupilot(link, mode: OutputMode, sysid: int, motors_handover: bool = False
                         ) -> tuple[dict[str, float], dict[str, float] | None]:
    """The ArduPilot parameters the session needs, checked; (params, SERVOn_FUNCTION values
    to restore after a motors handover or None). ``params`` holds the handover values:
    outputs 1..4 follow RC 9..12 from engage to release (link/ardupilot_motors.py)."""
    pc = ParamClient(link)
    params: dict[str, float] = {}
    params.update({k: v for k, v in (await pc.read_many_async(ARDUPILOT_PARAMS, 0.3, 2)).items() if v is not None})
    rmap = [int(params.get(f"RCMAP_{a}", d)) for a, d in _RCMAP_DEFAULTS]
    more = [f"RC{ch}_{s}" for ch in sorted(set(rmap)) for s in ("MIN", "TRIM", "MAX", "DZ", "REVERSED")]
    if mode is OutputMode.MOTORS:
        more += [f"SERVO{i}_FUNCTION" for i in range(1, 5)]
    params.update({k: v for k, v in (await pc.read_many_async(more, 0.3, 2)).items() if v is not None})
    restore = None
    if mode is OutputMode.MOTORS and motors_handover:
        from sitl_ctl.link.ardupilot_motors import HandoverError, handover_functions, handover_plan

        try:
            restore = handover_plan(params)
        except HandoverError as exc:
            raise PreflightError(str(exc)) from None
        if restore:
            params.update(handover_functions())  # what the pipeline drives
    gcs = await pc.read_first_async(_GCS_SYSID_NAMES, 0.5, 2)
    if gcs is None:
        raise PreflightError("could not read MAV_GCS_SYSID / SYSID_MYGCS: cannot tell whether the vehicle "
                             "accepts our RC overrides")
    params[gcs[0]] = gcs[1]
    if int(gcs[1]) != sysid and mode is not OutputMode.RATES:
        raise PreflightError(f"{gcs[0]} = {int(gcs[1])} but we send as system id {sysid}: "
                             f"ArduPilot would ignore our overrides (use --sysid {int(gcs[1])})")
    if "ANGLE_MAX" not in params:
        raise PreflightError("could not read ANGLE_MAX: the angle scale of the sticks is unknown")
    return params, restore


async def read_px4(link, mode: OutputMode, rate_hz: float) -> tuple[dict[str, float], str]:
    """The PX4 parameters of the offboard handover, checked; (params, what PX4 does if we stop)."""
    from sitl_ctl.link.px4 import OFFBOARD_PARAMS, offboard_report

    if mode is OutputMode.ANGLES:
        # PX4 does fly ALTCTL from our MANUAL_CONTROL, but then counts that stream as its
        # RC: when it stops (every release, or sitl-ctl dying) PX4 flies its RC-loss
        # failsafe, even from LOITER (seen: RTL 6 s after the last MANUAL_CONTROL).
        raise PreflightError("angles on PX4 would be MANUAL_CONTROL sticks in ALTCTL, which PX4 takes as "
                             "its RC: every release would end in its RC-loss failsafe (NAV_RCL_ACT, RTL by "
                             "default). Use --output rates --altitude auto (OFFBOARD)")
    if mode is not OutputMode.RATES:
        raise PreflightError("PX4 takes no RC_CHANNELS_OVERRIDE for flight: use --output rates (offboard)")
    pc = ParamClient(link)
    params = {k: v for k, v in (await pc.read_many_async(OFFBOARD_PARAMS, 0.5, 2)).items() if v is not None}
    loss_s = max(float(params.get("COM_OF_LOSS_T", 1.0)), 1e-3)
    if rate_hz < max(2.0, 4.0 / loss_s):  # PX4's proof of life: > 2 Hz, and four setpoints inside COM_OF_LOSS_T
        raise PreflightError(
            f"--rate {rate_hz:g} Hz is too slow for OFFBOARD (PX4 wants > 2 Hz and leaves after "
            f"COM_OF_LOSS_T = {loss_s:g} s without a setpoint)")
    return params, offboard_report(params).text


def mode_refusal(info, mode: OutputMode) -> tuple[dict[int, str] | None, str]:
    """(the ArduCopter modes ``mode`` flies in, or None for any; why the current one will not do)."""
    allowed = ARDUCOPTER_MODES[mode] if info.is_ardupilot else None
    return allowed, ("" if allowed is None else
                     f"vehicle is in {info.mode_name}; the {mode.value} output flies in {' or '.join(allowed.values())}")


async def request_mode(link, mode: OutputMode):
    """MAV_CMD_DO_SET_MODE into the output's preferred ArduCopter mode; (the ACK, the mode's name).
    HEARTBEAT comes at 1 Hz: the new mode shows up to a second after the ACK."""
    number = PREFERRED_MODE[mode]
    ack = await link.command_long_async(mavlink.MAV_CMD_DO_SET_MODE,
                                        (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number), 1.0, 3)
    return ack, COPTER_MODES[number]


async def request_streams(link, streams: Mapping[str, float]) -> None:
    """SET_MESSAGE_INTERVAL for each stream; a refusal is a PreflightError."""
    for name, hz in streams.items():
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
        ack = await link.set_message_interval_async(msg_id, hz, 1.0, 3)
        if getattr(ack, "result", 0) is None:
            raise PreflightError(f"no answer to SET_MESSAGE_INTERVAL for {name} after {ack.attempts} tries "
                                 "(a lossy or dead link?)")
        if not getattr(ack, "accepted", True):
            raise PreflightError(f"vehicle refused SET_MESSAGE_INTERVAL for {name} at {hz:g} Hz ({ack})")


def stream_time(msg, lockstep: bool, t_rx: float) -> float | None:
    """The time a stream's rate is measured on: the vehicle's clock in lockstep
    (time_boot_ms, GPS_RAW_INT's time_usec), the receive clock in real time."""
    if not lockstep:
        return t_rx
    t = getattr(msg, "time_boot_ms", None)
    if t is not None:
        return float(t) * 1e-3
    if msg.get_type() == "GPS_RAW_INT":
        return msg.time_usec * 1e-6
    return None


def stream_rates(times: Mapping[str, list]) -> dict[str, float]:
    """Rate of each stream over the check window: (n - 1) / (last - first)."""
    return {n: ((len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0)
            for n, ts in times.items()}


# Streams that are optional: a vehicle that does not send them is flown without the check
# they feed (ATTITUDE_TARGET: the foreign-setpoint watch).
OPTIONAL_STREAMS = ("ATTITUDE_TARGET",)


def watch_streams(cfg) -> dict[str, float]:
    """Optional streams the foreign-control watch reads (runtime/failsafe.py): ATTITUDE_TARGET
    for ``rates``, which echoes what the vehicle was sent (ArduCopter its thrust, PX4 its body
    rates)."""
    if cfg.output == OutputMode.RATES.value and not cfg.dry_run:
        return {"ATTITUDE_TARGET": min(cfg.rate_hz, 50.0)}
    return {}


async def request_optional_streams(link, streams: Mapping[str, float]) -> dict[str, float]:
    """SET_MESSAGE_INTERVAL for each; the ones the vehicle accepted (a refusal only turns
    the check they feed off)."""
    ok = {}
    for name, hz in streams.items():
        ack = await link.set_message_interval_async(getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), hz, 1.0, 3)
        if getattr(ack, "accepted", False):
            ok[name] = hz
    return ok


def stream_requirements(streams: Mapping[str, float], rates: Mapping[str, float], params: Mapping[str, float],
                        stale_s: float, is_px4: bool, cfg, engage_now: bool, times: Mapping[str, list] | None = None,
                        window_s: float | None = None) -> dict[str, float]:
    """Check the measured stream rates; the per-stream stale limits that differ from ``stale_s``.

    Each stream must reach 70 % of its requested rate. PX4 passes its pilot input on as it
    arrives (a joystick's rate): there it must flow (>= 5 Hz), and it is stale after PX4's
    own manual-control loss time, COM_RC_LOSS_T."""
    need = {n: (min(0.7 * hz, 5.0) if n == "MANUAL_CONTROL" else 0.7 * hz) for n, hz in streams.items()}
    limits = {}
    if "MANUAL_CONTROL" in streams:
        limits["MANUAL_CONTROL"] = max(stale_s, params.get("COM_RC_LOSS_T", 0.5))
    slow = [f"{n} {rates[n]:.1f} Hz < {need[n]:.1f}" for n in streams
            if rates[n] < need[n] and n not in OPTIONAL_STREAMS]
    if is_px4 and any(x.startswith("MANUAL_CONTROL") for x in slow):
        raise PreflightError(px4_no_pilot(cfg, engage_now))
    missing = [n for n in streams if times is not None and not times.get(n) and n not in OPTIONAL_STREAMS]
    if missing:
        raise PreflightError(
            f"no {', '.join(missing)} from the vehicle in {window_s:g} s after asking for "
            f"{'it' if len(missing) == 1 else 'them'} (SET_MESSAGE_INTERVAL accepted); needed for "
            + "; ".join(f"{n}: {stream_purpose(n, cfg)}" for n in missing))
    if slow:
        raise PreflightError("streams below 70% of the requested rate: " + "; ".join(slow))
    return limits


def gps_fix_type(msg) -> int:
    """GPS_RAW_INT's fix type (GPS_FIX_TYPE: 3 = 3D)."""
    return int(msg.fix_type)


def check_gps(fix_type: int | None) -> int:
    """A position controller needs a 3D fix (GPS_RAW_INT fix_type >= 3)."""
    if fix_type is None or fix_type < mavlink.GPS_FIX_TYPE_3D_FIX:
        raise PreflightError(f"no 3D GPS fix (fix_type {fix_type}); a position controller needs one")
    return fix_type
