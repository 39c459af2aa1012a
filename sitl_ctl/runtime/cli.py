"""``sitl-ctl fly``: the command; it parses, checks the options and prints the summary.
The session itself is ``sitl_ctl.runtime.fly.run_fly``."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import click

from sitl_ctl.cli_options import TrajectoryParam, controller_option, trajectory_epilog, trajectory_help
from sitl_ctl.control.registry import TrajectoryKind
from sitl_ctl.runtime.fly import DEFAULT_CONTROLLER, NotStarted, run_fly
from sitl_ctl.runtime.loop import MAX_RATE_HZ
from sitl_ctl.runtime.outputs import OutputMode


class _NotStartedExit(click.ClickException):
    """The session could not start (exit 3, as a refused preflight)."""

    exit_code = 3


def _status_sink(text: str) -> None:
    """The live status line (~2 Hz): rewritten in place on a terminal, a line each otherwise."""
    sys.stderr.write("\r\x1b[2K" + text if sys.stderr.isatty() else text + "\n")
    sys.stderr.flush()


def _notice_sink(text: str) -> None:
    """A line that stays: what the session waits for, that it is alive, why it gave up."""
    sys.stderr.write(("\r\x1b[2K" if sys.stderr.isatty() else "") + text + "\n")
    sys.stderr.flush()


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
    ]
    to = d.get("preflight", {}).get("takeoff")
    if to:
        lines.insert(2, f"  takeoff: {to['altitude_m']:g} m in GUIDED, held at {to['held_at_m']:.2f} m "
                        f"after {to['takeoff_s']:.1f} s")
    ld = d.get("landing")
    if ld:
        lines.append(f"  landing: LAND, {'disarmed after %.1f s' % ld['land_s'] if ld.get('disarmed') else 'not disarmed'}"
                     f"{' (' + ld['note'] + ')' if ld.get('note') else ''}")
    lk = d.get("link") or {}
    if lk:
        sg, lo, rej = lk.get("signing"), lk.get("locked_on"), lk.get("rejected") or {}
        lines.append(
            f"  link: {'signed (key ' + sg['key_id'] + ')' if sg else 'unsigned'}"
            f"{', ' + str(lk.get('rx_signed', 0)) + ' signed frames in' if sg else ''}; "
            + (f"locked on {lo['source']} sysid {lo['system_id']} comp {lo['component_id']}; " if lo else "")
            + (f"dropped {lk.get('rejected_total', 0)}: "
               + ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in sorted(rej.items())) if rej else "dropped none"))
    if d.get("preflight", {}).get("px4_offboard"):
        lines.insert(2, f"  px4: {d['preflight']['px4_offboard']}")
    # last, so that a script can take every path after "logs:"
    lines.append("  logs: " + ("  ".join(p for p in (d["tlog"], d["controller_log"]) if p and Path(p).exists())
                               or "none written"))
    click.echo("\n".join(lines), err=err)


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
@click.option("--gains", default=None, help="Gain preset name or TOML file (default: the controller's; four-step in "
              "rates: 4step-rates, a slower yaw gain for the autopilot's rate loop).")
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
@click.option("--max-tilt", "max_tilt_deg", type=click.FloatRange(5.0, 90.0), default=60.0, show_default=True,
              help="Tilt of the estimated attitude (deg) that disengages: a vehicle past it is being lost.")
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
@click.option("--signing-key", default=None, metavar="FILE|HEX",
              help="MAVLink 2 signing: a 32-byte key (a file of 32 raw bytes or 64 hex digits, or the hex). Every "
                   "frame we send is signed; vehicle frames unsigned or wrongly signed are dropped and counted.")
@click.option("--signing-passphrase", default=None, metavar="TEXT",
              help="The signing key as SHA-256 of this ASCII passphrase, as MAVProxy's 'signing setup TEXT'.")
@click.option("--signing-setup", is_flag=True,
              help="First put the key on the vehicle with SETUP_SIGNING (ArduPilot: disarmed; once it signs, "
                   "only over SERIAL0/USB or signed with its current key) and check that it signs with it.")
@click.option("--i-confirm-props-off", "props_off", is_flag=True,
              help="Required for --output motors against anything but the embedded vehicle.")
def fly(connect, output, altitude, controller, gains, trajectory, stick_speed_m_s, pilot_sticks, rate_hz, duration_s,
        log_dir, overwrite, json_path, lockstep, engage_now, engage_channel, dry_run, sysid, stale_s, max_error_m,
        max_tilt_deg,
        estimator, set_mode, realtime, takeoff_m, land, vehicle, signing_key, signing_passphrase, signing_setup, props_off):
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
    from sitl_ctl.link.signing import key_from_options

    try:
        key = key_from_options(signing_key, signing_passphrase)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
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
                    stale_s=stale_s, max_error_m=max_error_m, max_tilt_deg=max_tilt_deg, estimator=estimator,
                    props_off=props_off,
                    set_mode=set_mode, status=_status_sink, notice=_notice_sink, realtime=realtime,
                    trajectory_kw=trajectory_kw, pilot_sticks=pilot_sticks, overwrite=overwrite, altitude=altitude,
                    takeoff_m=takeoff_m, land=land, vehicle=vehicle, signing_key=key, signing_setup=signing_setup)
    except NotStarted as exc:
        raise _NotStartedExit(str(exc)) from None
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
