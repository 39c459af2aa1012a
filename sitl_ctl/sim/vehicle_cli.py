"""``sitl-ctl vehicle``: run the embedded vehicle (an ArduCopter-SITL stand-in) on loopback."""
from __future__ import annotations

import math
import signal
import sys

import click

from sitl_ctl.link.connection import LinkError


def _finite(ctx, param, value):
    if value is not None and not math.isfinite(value):
        raise click.BadParameter("must be a finite number")
    return value


@click.command("vehicle")
@click.option("--listen", default="tcpin:127.0.0.1:5760", show_default=True,
              help="Where to listen: tcpin:HOST:PORT (clients use tcp:HOST:PORT, as ArduPilot SITL's 5760) "
                   "or udpin:HOST:PORT (clients use udpout:HOST:PORT). Port 0 picks a free port. "
                   "udpout:HOST:PORT sends to a client listening there (udpin:HOST:PORT), as PX4 does.")
@click.option("--lockstep", is_flag=True,
              help="Advance simulated time by one control period per tick message from the controller "
                   "(RC_CHANNELS_OVERRIDE, SET_ATTITUDE_TARGET, or TIMESYNC with tc1=0) instead of the wall clock.")
@click.option("--rate", "rate_hz", type=float, default=100.0, show_default=True, callback=_finite,
              help="The controller's rate (Hz): one lockstep tick is 1/RATE of simulated time.")
@click.option("--wind", "wind_m_s", type=float, default=0.0, show_default=True, callback=_finite,
              help="Constant wind speed (m/s); with the model's zero drag a linear drag of 0.1 N/(m/s) is used.")
@click.option("--wind-from", "wind_from_deg", type=float, default=0.0, show_default=True, callback=_finite,
              help="Direction the wind blows from (deg, 0 = north).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the sensor noise and the pilot.")
@click.option("--start", type=click.Choice(["air", "ground"]), default="air", show_default=True,
              help="air: armed and hovering at --start-alt; ground: disarmed on the ground.")
@click.option("--start-alt", "start_alt_m", type=float, default=10.0, show_default=True, callback=_finite,
              help="Altitude above home (m) to start at and that the simulated pilot holds.")
@click.option("--mode", "start_mode", type=click.Choice(["STABILIZE", "ALT_HOLD", "GUIDED_NOGPS"]),
              default="STABILIZE", show_default=True, help="Flight mode at start.")
@click.option("--physics-hz", type=float, default=1000.0, show_default=True, callback=_finite)
@click.option("--sched-loop-rate", "sched_loop_rate_hz", type=float, default=None, callback=_finite,
              help="SCHED_LOOP_RATE to report; stream rates are capped at 0.8 x this, as on ArduPilot. "
                   "Default: the physics rate (the embedded autopilot's loop); 400 = a stock ArduCopter.")
@click.option("--sysid-param", "gcs_sysid_param", type=click.Choice(["MAV_GCS_SYSID", "SYSID_MYGCS"]),
              default="MAV_GCS_SYSID", show_default=True,
              help="Name of the GCS system-id parameter (SYSID_MYGCS before ArduPilot 4.7).")
@click.option("--engage-at", "engage_at_s", type=float, default=None, callback=_finite,
              help="Simulated time (s) at which the pilot flips his engage switch (RC7) high.")
@click.option("--no-noise", is_flag=True, help="Noiseless, bias-free sensors.")
@click.option("--drag", "drag_n_s_m", type=float, default=None, callback=_finite,
              help="Linear drag (N per m/s of airspeed); default: the vehicle file's.")
@click.option("--vehicle", "vehicle_file", default=None, help="Vehicle TOML (default: the packaged QAV250).")
@click.option("--tlog", "tlog_path", type=click.Path(dir_okay=False), default=None,
              help="Write the vehicle's own tlog of its traffic.")
@click.option("--duration", "duration_s", type=float, default=None, callback=_finite,
              help="Exit after this much simulated time (s).")
@click.option("--pilot-sticks", default=None, metavar="PROFILE",
              help="Scripted pilot sticks: 'T0-T1:pitch=-300,roll=0;...' offsets (us) from centre over "
                   "sim-time windows (s); pitch < 0 = stick forward.")
@click.option("--signing-key", "signing_key", default=None, metavar="FILE|HEX",
              help="MAVLink 2 signing on, with this key (a file of 32 raw bytes or 64 hex digits, or the hex), "
                   "as if provisioned before: everything sent is signed; unsigned or wrongly signed frames are "
                   "dropped except RADIO_STATUS/RADIO, as ArduPilot on a telemetry port. Without it, a "
                   "SETUP_SIGNING (while disarmed) turns signing on, as on ArduPilot.")
@click.option("--signing-passphrase", default=None, metavar="TEXT",
              help="The key as SHA-256 of this ASCII passphrase (MAVProxy's 'signing setup TEXT').")
@click.option("--announce", is_flag=True, help="Print 'READY <client url>' on stdout once listening.")
@click.option("--parent-pid", type=int, default=None, hidden=True,
              help="Exit when this process is no longer our parent (used by EmbeddedVehicle).")
def vehicle_cmd(listen, lockstep, rate_hz, wind_m_s, wind_from_deg, seed, start, start_alt_m, start_mode,
                physics_hz, sched_loop_rate_hz, gcs_sysid_param, engage_at_s, no_noise, drag_n_s_m,
                vehicle_file, tlog_path, duration_s, pilot_sticks, signing_key, signing_passphrase, announce,
                parent_pid):
    """Run the embedded vehicle: the thesis's QAV250 model, sensors and a simulated pilot
    behind a MAVLink 2 endpoint that behaves like ArduCopter SITL (heartbeat, modes STABILIZE /
    ALT_HOLD / GUIDED_NOGPS, arming, SET_MESSAGE_INTERVAL, parameters, RC override rules,
    motor passthrough). Stop with Ctrl-C.

    Examples: (two terminals)

    \b
      sitl-ctl vehicle --listen tcpin:127.0.0.1:5760
      sitl-ctl fly --connect tcp:127.0.0.1:5760 --engage-now     # or flip RC7 from a GCS
      mavproxy.py --master=tcp:127.0.0.1:5760                    # a GCS on the same vehicle
    """
    import os

    from sitl_ctl.link.signing import key_from_options
    from sitl_ctl.params import ParamError
    from sitl_ctl.sim.vehicle import SIGNING_KEY_ENV, VehicleConfig, VehicleServer

    try:
        key = key_from_options(signing_key, signing_passphrase)
        env_key = os.environ.get(SIGNING_KEY_ENV)
        if key is None and env_key:
            key = key_from_options(env_key, None)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--signing-key/--signing-passphrase") from None
    try:
        cfg = VehicleConfig(listen=listen, lockstep=lockstep, rate_hz=rate_hz, physics_hz=physics_hz,
                            wind_m_s=wind_m_s, wind_from_deg=wind_from_deg, drag_n_s_m=drag_n_s_m, seed=seed,
                            start=start, start_alt_m=start_alt_m, start_mode=start_mode,
                            sched_loop_rate_hz=sched_loop_rate_hz, gcs_sysid_param=gcs_sysid_param,
                            engage_at_s=engage_at_s, sensor_noise=not no_noise, vehicle_file=vehicle_file,
                            tlog_path=tlog_path, pilot_sticks=pilot_sticks, signing_key=key)
    except (ValueError, LinkError, ParamError) as e:
        raise click.BadParameter(str(e)) from None
    if duration_s is not None and duration_s <= 0:
        raise click.BadParameter("--duration must be > 0")
    try:
        server = VehicleServer(cfg, max_sim_s=duration_s, parent_pid=parent_pid)
    except (LinkError, ParamError, OSError) as e:
        raise click.ClickException(str(e)) from None

    def _stop(signum, frame):
        server.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    url = server.client_url
    if announce:
        print(f"READY {url}", flush=True)
    click.echo(f"embedded vehicle on {listen} (connect with {url}), "
               f"{'lockstep at ' + format(rate_hz, 'g') + ' Hz' if lockstep else 'wall clock'}, "
               f"mode {start_mode}, seed {seed}{', signing on' if key is not None else ''}", err=True)
    try:
        server.run()
    finally:
        st = server.sim.stats
        click.echo(f"vehicle stopped at t = {server.sim.t:.3f} s: {st['physics_steps']} physics steps, "
                   f"{st['ticks']} lockstep ticks, {st['resyncs']} resyncs, "
                   f"{st['rc_override_rejected_sysid']} overrides rejected (wrong sysid)", err=True)
        ls = server.link.stats
        if ls.rx_signed or ls.rejected or server.link.signing is not None:
            click.echo(f"  signing {'on' if server.link.signing is not None else 'off'}: {ls.rx_signed} signed frames "
                       f"in, rejected {ls.rejected_total} {dict(ls.rejected)}", err=True)
    sys.exit(0)
