"""``sitl-ctl fly``: a semi-automatic session against SITL, a Pixhawk, or the embedded vehicle.

With no ``--connect`` it starts the embedded vehicle (``sitl-ctl vehicle``) in a subprocess
on loopback, in lockstep by default (the flight is then a deterministic function of the
seed and the commands, whatever the machine's load; ``--no-lockstep`` runs both on the wall
clock), asks it for the output's flight mode and engages at once.
"""
from __future__ import annotations

import asyncio
import json
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

import click

from sitl_ctl.cli_options import TrajectoryParam, controller_option, trajectory_epilog, trajectory_help
from sitl_ctl.control.registry import DEFAULT_CONTROLLER as _DEFAULT_KIND, TrajectoryKind
from sitl_ctl.runtime.loop import MAX_RATE_HZ
from sitl_ctl.runtime.outputs import OutputMode

DEFAULT_CONTROLLER = _DEFAULT_KIND.value


def _status_sink(text: str) -> None:
    """The live status line (~2 Hz): rewritten in place on a terminal, a line each otherwise."""
    sys.stderr.write("\r\x1b[2K" + text if sys.stderr.isatty() else text + "\n")
    sys.stderr.flush()


def _notice_sink(text: str) -> None:
    """A line that stays: what the session waits for, that it is alive, why it gave up."""
    sys.stderr.write(("\r\x1b[2K" if sys.stderr.isatty() else "") + text + "\n")
    sys.stderr.flush()


def _default_log_dir() -> Path:
    """logs/<UTC second>/, or logs/<UTC second>-2/ ... when a flight started in the same second."""
    base = Path("logs") / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def _fmt(v, unit="", nd=3):
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return str(v)
    return f"{v:.{nd}f}{unit}" if isinstance(v, float) else f"{v}{unit}"


def print_summary(d: dict, err: bool = False) -> None:
    lp = d["loop"]
    lines = [
        f"fly: {d['controller']} ({d['gains'] or 'default gains'}), {d['output']} output, {d['trajectory']}, "
        f"altitude {d.get('altitude')}",
        f"  ended: {d['end_reason']} ({d.get('end_detail', '')})",
        f"  flown {_fmt(d.get('duration_s'), ' s', 2)}, {d['ticks']} ticks",
        "  tracking (horizontal):",
        f"    rmse {_fmt(d['rmse_position_m'], ' m')}   final {_fmt(d['final_position_error_m'], ' m')}   "
        f"max {_fmt(d['max_position_error_m'], ' m')}   max tilt {_fmt(d['max_tilt_deg'], ' deg', 1)}   "
        f"diverged {d['diverged']}",
        f"  altitude ({'error to our target' if d.get('altitude') in ('hold', 'auto') else 'change since engage; the pilot holds it'}):"
        f" rmse {_fmt(d.get('rmse_altitude_m'), ' m')}   max {_fmt(d.get('max_altitude_error_m'), ' m')}",
        f"  loop{' (lockstep: achieved = wall ticks per second)' if lp.get('lockstep') else ''}: "
        f"target {_fmt(lp.get('rate_hz_target'), ' Hz', 0)}  achieved {_fmt(lp.get('rate_hz_achieved'), ' Hz', 1)}"
        f"  jitter p50/p99 {_fmt(lp.get('jitter_p50_ms'), '', 3)}/{_fmt(lp.get('jitter_p99_ms'), ' ms', 3)}"
        f"  overruns {lp.get('overruns')}  latency p99 {_fmt(lp.get('latency_p99_ms'), ' ms', 3)}",
        "  logs: " + ("  ".join(p for p in (d["tlog"], d["controller_log"]) if p and Path(p).exists())
                      or "none written"),
    ]
    to = d.get("preflight", {}).get("takeoff")
    if to:
        lines.insert(2, f"  takeoff: {to['altitude_m']:g} m in GUIDED, held at {to['held_at_m']:.2f} m "
                        f"after {to['takeoff_s']:.1f} s")
    ld = d.get("landing")
    if ld:
        lines.append(f"  landing: LAND, {'disarmed after %.1f s' % ld['land_s'] if ld.get('disarmed') else 'not disarmed'}"
                     f"{' (' + ld['note'] + ')' if ld.get('note') else ''}")
    if d.get("preflight", {}).get("px4_offboard"):
        lines.insert(2, f"  px4: {d['preflight']['px4_offboard']}")
    click.echo("\n".join(lines), err=err)


def run_fly(*, connect=None, output="angles", controller=DEFAULT_CONTROLLER, gains=None, trajectory="hover",
            rate_hz=100.0, duration_s=20.0, log_dir=None, lockstep=None, engage_now=None, dry_run=False,
            sysid=255, engage_channel=7, stale_s=0.2, max_error_m=5.0, estimator="autopilot",
            props_off=False, set_mode=None, status=None, notice=None, vehicle_seed=0, overwrite=False, realtime=False,
            trajectory_kw=None, pilot_sticks=None, altitude=None, takeoff_m=None, land=False, vehicle=None) -> dict:
    """Run one session and return the JSON summary (the ``fly`` command's engine)."""
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import Session, SessionOptions

    embedded = None
    mode = OutputMode(output)
    if lockstep is None:
        lockstep = connect is None
    if lockstep and connect is not None:
        pass  # an external vehicle in lockstep must speak the embedded vehicle's protocol
    if mode is OutputMode.MOTORS and connect is not None and not props_off:
        raise click.ClickException(
            "the motors output drives the ESCs through RC passthrough, which ArduPilot applies even when "
            "disarmed: refusing unless the vehicle is SITL or has its propellers off (--i-confirm-props-off)")
    if (takeoff_m is not None or land) and connect is None:
        raise click.BadParameter("the embedded vehicle starts in the air: --takeoff and --land are for an "
                                 "autopilot (--connect)", param_hint="--takeoff/--land")
    if takeoff_m is not None:
        if not (math.isfinite(takeoff_m) and 0.5 <= takeoff_m <= 100.0):
            raise click.BadParameter("must be in [0.5, 100] m above home", param_hint="--takeoff")
        if set_mode is False:
            raise click.BadParameter("a takeoff ends in GUIDED: the session must switch to the output's mode",
                                     param_hint="--no-set-mode")
        set_mode = True
    if pilot_sticks is not None and connect is not None:
        raise click.BadParameter("a scripted pilot flies the embedded vehicle only (no --connect)",
                                 param_hint="--pilot-sticks")
    cfg = PipelineConfig(output=output, controller=controller, gains=gains, trajectory=trajectory,
                         trajectory_kw=dict(trajectory_kw or {}), rate_hz=rate_hz,
                         time_base="lockstep" if lockstep else "wall", estimator=estimator, dry_run=dry_run,
                         altitude=altitude, sensor_timing="as-stamped" if connect is None else "auto",
                         vehicle=vehicle)
    from sitl_ctl.runtime.session import claim_log_dir

    log_dir = claim_log_dir(Path(log_dir) if log_dir else _default_log_dir(), overwrite)
    # Bad input is found before anything starts: the URL, the controller and its preset,
    # the trajectory (building a Pipeline checks the last three).
    if connect is not None:
        from sitl_ctl.link.connection import parse_url

        parse_url(connect)
    from sitl_ctl.runtime.pipeline import Pipeline

    Pipeline(cfg)
    try:
        if connect is None:
            from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

            start_mode = {OutputMode.ANGLES: "ALT_HOLD", OutputMode.RATES: "GUIDED_NOGPS",
                          OutputMode.MOTORS: "STABILIZE"}[mode]
            embedded = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=lockstep, rate_hz=rate_hz,
                                                     start_mode=start_mode, seed=vehicle_seed,
                                                     pilot_sticks=pilot_sticks, vehicle_file=vehicle)).start(notice=notice)
            connect = embedded.url
            engage_now = True if engage_now is None else engage_now
            set_mode = True if set_mode is None else set_mode
        opts = SessionOptions(url=connect, pipeline=cfg, duration_s=duration_s, log_dir=log_dir, sysid=sysid,
                              engage_now=bool(engage_now), engage_channel=engage_channel, stale_s=stale_s,
                              max_error_m=max_error_m, set_mode=bool(set_mode), props_off_confirmed=props_off,
                              status=status, notice=notice, realtime=realtime, overwrite=overwrite,
                              motors_handover=mode is OutputMode.MOTORS, takeoff_m=takeoff_m, land=land)
        if mode is OutputMode.RATES and embedded is not None:
            _set_guid_options(connect)
        result = asyncio.run(Session(opts).run())
    finally:
        if embedded is not None:
            embedded.stop()
    return result.to_json()


def _set_guid_options(url: str) -> None:
    """The embedded vehicle starts with GUID_OPTIONS 0 (as ArduCopter): set bit 3 for rates."""
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient

    with open_link(url) as link:
        link.wait_heartbeat(10.0)
        ParamClient(link).set("GUID_OPTIONS", 8.0)


@click.command("fly", epilog=trajectory_epilog())
@click.option("--connect", default=None, metavar="URL",
              help="MAVLink connection string (tcp:127.0.0.1:5760, udpin:0.0.0.0:14550, /dev/ttyACM0,921600). "
                   "Default: start the embedded vehicle and fly it.")
@click.option("--output", type=click.Choice([m.value for m in OutputMode]), default="angles", show_default=True,
              help="angles: RC override roll/pitch/yaw (STABILIZE/ALT_HOLD); rates: SET_ATTITUDE_TARGET body rates "
                   "(ArduCopter GUIDED_NOGPS with GUID_OPTIONS bit 3; PX4 OFFBOARD, entered at engage and left to "
                   "LOITER at release); motors: per-motor PWM by (G.7)-(G.10) (SITL/props off).")
@click.option("--altitude", type=click.Choice(["pilot", "hold", "auto"]), default=None,
              help="pilot: the pilot's throttle passed through (the thesis's semi-automatic mode; default for angles); "
                   "hold: throttle stick = climb rate as in ALT_HOLD, sitl-ctl holds the altitude on the thrust it "
                   "sends (default for rates and motors); auto: the controller's own thrust (App. D), tracking "
                   "the trajectory's altitude too (rates and motors).")
@controller_option(DEFAULT_CONTROLLER)
@click.option("--gains", default=None, help="Gain preset name or TOML file (default: the controller's).")
@click.option("--trajectory", type=TrajectoryParam(), default=None,
              help=trajectory_help() + " Anchored where the vehicle is at engage: the path starts there, its "
                   "north, east, altitude and heading are relative to that point. "
                   "sticks (or pilot): the pilot's roll/pitch sticks command a horizontal velocity that is "
                   "integrated into the set-point, yaw stick a heading rate (thesis 4.2.2; reads RC_CHANNELS, "
                   "so --output rates or motors). "
                   "Default: circle (R 1 m, 0.5 rad/s) on the embedded vehicle, hover with --connect.")
@click.option("--stick-speed", "stick_speed_m_s", type=float, default=None,
              help="sticks: horizontal speed at full stick, m/s (default 2; the same as sticks:speed=).")
@click.option("--pilot-sticks", default=None, metavar="PROFILE",
              help="Embedded vehicle: the simulated pilot's scripted sticks, 'T0-T1:pitch=-300,roll=0;...' "
                   "(us from centre over vehicle-time windows in s; pitch < 0 = forward).")
@click.option("--rate", "rate_hz", type=float, default=100.0, show_default=True, help=f"Loop rate, Hz (<= {MAX_RATE_HZ:g}).")
@click.option("--duration", "duration_s", type=float, default=20.0, show_default=True, help="Seconds under control.")
@click.option("--log-dir", type=click.Path(file_okay=False), default=None,
              help="Where the tlog, controller log and session summary go. Default: ./logs/<UTC timestamp>/ "
                   "(a new one per flight). One that already holds a flight is refused, unless --overwrite.")
@click.option("--overwrite", is_flag=True, help="Allow a --log-dir that already holds a flight's logs.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Write the summary as JSON to FILE ('-': stdout).")
@click.option("--lockstep/--no-lockstep", default=None,
              help="Advance the vehicle only when we answer (embedded vehicle; default there) or run on the wall clock.")
@click.option("--engage-now", is_flag=True, default=None, help="Engage without the RC switch (SITL; default for the embedded vehicle).")
@click.option("--engage-channel", type=click.IntRange(5, 16), default=7, show_default=True, help="RC channel of the engage switch.")
@click.option("--dry-run", is_flag=True, help="Run and log everything, send nothing.")
@click.option("--sysid", type=click.IntRange(1, 255), default=255, show_default=True,
              help="Our system id; must equal the vehicle's MAV_GCS_SYSID / SYSID_MYGCS.")
@click.option("--stale", "stale_s", type=float, default=0.2, show_default=True, help="A needed stream older than this (s) disengages.")
@click.option("--max-error", "max_error_m", type=float, default=5.0, show_default=True,
              help="Horizontal tracking error (m) that disengages.")
@click.option("--estimator", type=click.Choice(["autopilot", "ecf"]), default="autopilot", show_default=True)
@click.option("--set-mode/--no-set-mode", default=None, help="Ask the vehicle for the output's flight mode.")
@click.option("--realtime", is_flag=True,
              help="Run the control loop under SCHED_FIFO (needs root or CAP_SYS_NICE): less jitter on a busy machine.")
@click.option("--takeoff", "takeoff_m", type=float, default=None, metavar="ALT",
              help="ArduCopter on the ground: wait for the EKF and a 3D fix, arm in GUIDED, take off to ALT m "
                   "above home with the autopilot's own takeoff, then switch to the output's mode and engage. "
                   "Refuses, quoting the autopilot's own Arm:/PreArm: text, when the vehicle will not arm. "
                   "angles: waits in GUIDED until the throttle is centred (ALT_HOLD holds there).")
@click.option("--land", is_flag=True,
              help="At the end (whatever ends the session, after the release): LAND and wait for the disarm.")
@click.option("--vehicle", default=None, metavar="NAME|TOML",
              help="The vehicle model the controller and the motors mixer use: qav250 (the thesis's, default), "
                   "arducopter-sitl-x (ArduPilot's SITL --model x), or a VehicleParams TOML file.")
@click.option("--i-confirm-props-off", "props_off", is_flag=True,
              help="Required for --output motors against anything but the embedded vehicle.")
def fly(connect, output, altitude, controller, gains, trajectory, stick_speed_m_s, pilot_sticks, rate_hz, duration_s,
        log_dir, overwrite, json_path, lockstep, engage_now, engage_channel, dry_run, sysid, stale_s, max_error_m,
        estimator, set_mode, realtime, takeoff_m, land, vehicle, props_off):
    """Fly the thesis's semi-automatic mode: the controller holds or moves the horizontal
    position from where the vehicle is at engage; the pilot keeps the throttle.

    Every way out (the engage switch, Ctrl-C, SIGTERM/SIGHUP/SIGQUIT, heartbeat or stream
    lost, tracking error, a NaN, the duration) releases the overrides at once and leaves the
    logs. Exit status: 0 ended as asked (duration, or the pilot's switch), 2 bad command
    line, 3 did not start (preflight refused, not engaged), 4 a failsafe ended it,
    5 interrupted by a signal.

    Examples:

    \b
      sitl-ctl fly                                   # the embedded vehicle: a 1 m circle, 20 s
      sitl-ctl fly --controller four-step --trajectory figure8 --duration 30 --json -
      sitl-ctl fly --output rates --duration 10      # SET_ATTITUDE_TARGET in GUIDED_NOGPS
      sitl-ctl fly --connect tcp:127.0.0.1:5762 --engage-now   # ArduCopter SITL in ALT_HOLD
      sitl-ctl fly --connect /dev/ttyACM0,921600 --dry-run     # a Pixhawk on the bench: log, send nothing
    """
    if not (math.isfinite(rate_hz) and 0 < rate_hz <= MAX_RATE_HZ):
        raise click.BadParameter(f"must be in (0, {MAX_RATE_HZ:g}] Hz", param_hint="--rate")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise click.BadParameter("must be > 0", param_hint="--duration")
    if not (math.isfinite(stale_s) and stale_s > 0) or not (math.isfinite(max_error_m) and max_error_m > 0):
        raise click.BadParameter("--stale and --max-error must be > 0")
    from sitl_ctl.outpaths import BadInput, Report, check_dir, check_file

    check_file(json_path, "--json")
    check_dir(log_dir, "--log-dir")
    if trajectory is None:
        from sitl_ctl.control.trajectory_spec import parse_trajectory

        trajectory = parse_trajectory("circle" if connect is None else "hover")
    trajectory_kw = dict(trajectory.kwargs)
    if stick_speed_m_s is not None:
        if trajectory.kind is not TrajectoryKind.STICKS:
            raise click.BadParameter("only with --trajectory sticks", param_hint="--stick-speed")
        if not (math.isfinite(stick_speed_m_s) and stick_speed_m_s > 0):
            raise click.BadParameter(f"must be > 0 m/s, got {stick_speed_m_s:g}", param_hint="--stick-speed")
        if trajectory_kw.setdefault("max_speed_m_s", stick_speed_m_s) != stick_speed_m_s:
            raise click.BadParameter(f"{stick_speed_m_s:g} m/s, but --trajectory {trajectory} says "
                                     f"{trajectory_kw['max_speed_m_s']:g}: give one", param_hint="--stick-speed")
    trajectory = trajectory.name
    try:
        d = run_fly(connect=connect, output=output, controller=controller, gains=gains, trajectory=trajectory,
                    rate_hz=rate_hz, duration_s=duration_s, log_dir=log_dir, lockstep=lockstep,
                    engage_now=engage_now, dry_run=dry_run, sysid=sysid, engage_channel=engage_channel,
                    stale_s=stale_s, max_error_m=max_error_m, estimator=estimator, props_off=props_off,
                    set_mode=set_mode, status=_status_sink, notice=_notice_sink, realtime=realtime,
                    trajectory_kw=trajectory_kw, pilot_sticks=pilot_sticks, overwrite=overwrite, altitude=altitude,
                    takeoff_m=takeoff_m, land=land, vehicle=vehicle)
    except (ValueError, OSError) as exc:
        raise BadInput(str(exc)) from None
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    out = Report(json_path)
    print_summary(d, err=out.json_to_stdout)
    out.write_json(json.dumps(d, indent=2, default=str))
    from sitl_ctl.runtime.session import EXIT_CODES, EndReason

    code = EXIT_CODES[EndReason(d["end_reason"])]
    if code:
        raise SystemExit(code)


def bench_loop(rate_hz: float, seconds: float, *, lockstep: bool = False, realtime: bool = True,
               controller: str = DEFAULT_CONTROLLER) -> dict:
    """The runtime loop flying the embedded vehicle on the wall clock (lockstep=False): achieved
    rate, jitter p50/p99, overruns, input-to-command latency p99 (ms) -- for ``sitl-ctl bench``.
    The vehicle runs in its own process (the second core), as a SITL would. ``realtime``
    asks for SCHED_FIFO during the control phase (``fly --realtime``); the result's
    ``realtime`` says whether it was granted (True) or why not (a string)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        d = run_fly(rate_hz=rate_hz, duration_s=seconds, lockstep=lockstep, controller=controller,
                    log_dir=Path(tmp) / "bench", max_error_m=50.0, realtime=realtime)
    out = dict(d["loop"])
    out["end_reason"] = d["end_reason"]
    out["realtime"] = d["preflight"].get("realtime", False)
    return out
