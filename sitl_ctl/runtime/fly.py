"""The ``fly`` session's engine: build the pipeline, start the embedded vehicle when there is
no ``--connect``, run one ``Session`` and return its summary (``sitl-ctl fly`` parses and
prints; ``sitl-ctl bench`` calls ``bench_loop``).

With no ``connect`` the embedded vehicle (``sitl-ctl vehicle``) runs in a subprocess on
loopback, in lockstep by default (the flight is then a deterministic function of the seed
and the commands, whatever the machine's load; ``lockstep=False`` runs both on the wall
clock); the session asks it for the output's flight mode and engages at once.
"""
from __future__ import annotations

import asyncio
import math
from datetime import datetime, timezone
from pathlib import Path

from sitl_ctl.control.registry import DEFAULT_CONTROLLER as _DEFAULT_KIND
from sitl_ctl.outpaths import BadInput
from sitl_ctl.runtime.outputs import OutputMode

__all__ = ["DEFAULT_CONTROLLER", "NotStarted", "run_fly", "bench_loop", "default_log_dir"]

DEFAULT_CONTROLLER = _DEFAULT_KIND.value


class NotStarted(RuntimeError):
    """The vehicle could not be prepared for the session (e.g. it did not take the signing
    key); ``fly`` exits 3, as for a refused preflight."""


def default_log_dir() -> Path:
    """logs/<UTC second>/, or logs/<UTC second>-2/ ... when a flight started in the same second."""
    base = Path("logs") / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def run_fly(*, connect=None, output="angles", controller=DEFAULT_CONTROLLER, gains=None, trajectory="hover",
            rate_hz=100.0, duration_s=20.0, log_dir=None, lockstep=None, engage_now=None, dry_run=False,
            sysid=255, engage_channel=7, stale_s=0.2, max_error_m=5.0, max_tilt_deg=60.0, estimator="autopilot",
            props_off=False, set_mode=None, status=None, notice=None, vehicle_seed=0, overwrite=False, realtime=False,
            trajectory_kw=None, pilot_sticks=None, altitude=None, takeoff_m=None, land=False, vehicle=None,
            signing_key=None, signing_setup=False) -> dict:
    """Run one session and return its JSON summary; option combinations that cannot fly
    raise ``BadInput`` before anything starts, a vehicle that cannot be prepared
    ``NotStarted``.

    ``signing_key`` (32 bytes): MAVLink 2 signing on the session's link; the embedded
    vehicle is started with the same key, an autopilot must hold it already or be given it
    first with ``signing_setup`` (SETUP_SIGNING, link/signing.py ``provision``)."""
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import Session, SessionOptions

    embedded = None
    mode = OutputMode(output)
    if lockstep is None:
        lockstep = connect is None
    # (an external vehicle in lockstep must speak the embedded vehicle's protocol)
    if mode is OutputMode.MOTORS and connect is not None and not props_off:
        raise BadInput(
            "the motors output drives the ESCs through RC passthrough, which ArduPilot applies even when "
            "disarmed: refusing unless the vehicle is SITL or has its propellers off (--i-confirm-props-off)")
    if (takeoff_m is not None or land) and connect is None:
        raise BadInput("--takeoff/--land: the embedded vehicle starts in the air; --takeoff and --land are for "
                       "an autopilot (--connect)")
    if takeoff_m is not None:
        if not (math.isfinite(takeoff_m) and 0.5 <= takeoff_m <= 100.0):
            raise BadInput(f"--takeoff: must be in [0.5, 100] m above home, got {takeoff_m:g}")
        if set_mode is False:
            raise BadInput("--no-set-mode: a takeoff ends in GUIDED, so the session must switch to the "
                           "output's mode")
        set_mode = True
    if signing_setup and signing_key is None:
        raise BadInput("--signing-setup: needs the key: --signing-key or --signing-passphrase")
    if signing_setup and connect is None:
        raise BadInput("--signing-setup: the embedded vehicle is started with the key; --signing-setup provisions "
                       "an autopilot (--connect)")
    if pilot_sticks is not None and connect is not None:
        raise BadInput("--pilot-sticks: a scripted pilot flies the embedded vehicle only (no --connect)")
    if gains is None:  # the controller's preset for this output, where it has one (registry.OUTPUT_PRESET)
        from sitl_ctl.control.registry import ControllerKind, output_preset

        if controller in {k.value for k in ControllerKind}:  # else building the pipeline below says so
            gains = output_preset(controller, mode.value)
    cfg = PipelineConfig(output=output, controller=controller, gains=gains, trajectory=trajectory,
                         trajectory_kw=dict(trajectory_kw or {}), rate_hz=rate_hz,
                         time_base="lockstep" if lockstep else "wall", estimator=estimator, dry_run=dry_run,
                         altitude=altitude, sensor_timing="as-stamped" if connect is None else "auto",
                         vehicle=vehicle)
    from sitl_ctl.runtime.session import claim_log_dir

    log_dir = claim_log_dir(Path(log_dir) if log_dir else default_log_dir(), overwrite)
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
                                                     pilot_sticks=pilot_sticks, vehicle_file=vehicle,
                                                     signing_key=signing_key)).start(notice=notice)
            connect = embedded.url
            engage_now = True if engage_now is None else engage_now
            set_mode = True if set_mode is None else set_mode
        signing = None
        if signing_key is not None:
            from sitl_ctl.link.signing import Signing, provision

            t0 = None
            if signing_setup:
                try:
                    t0 = provision(connect, signing_key, source_system=sysid, notice=notice)["timestamp"] + 1
                except (ValueError, OSError) as exc:  # no vehicle, armed, or it did not take the key
                    raise NotStarted(str(exc)) from None
            signing = Signing(signing_key, initial_timestamp=t0)
        opts = SessionOptions(url=connect, pipeline=cfg, duration_s=duration_s, log_dir=log_dir, sysid=sysid,
                              engage_now=bool(engage_now), engage_channel=engage_channel, stale_s=stale_s,
                              max_error_m=max_error_m, max_tilt_deg=max_tilt_deg, set_mode=bool(set_mode), props_off_confirmed=props_off,
                              status=status, notice=notice, realtime=realtime, overwrite=overwrite,
                              motors_handover=mode is OutputMode.MOTORS, takeoff_m=takeoff_m, land=land,
                              signing=signing)
        if mode is OutputMode.RATES and embedded is not None:
            _set_guid_options(connect, signing)
        result = asyncio.run(Session(opts).run())
    finally:
        if embedded is not None:
            embedded.stop()
    return result.to_json()


def _set_guid_options(url: str, signing=None) -> None:
    """The embedded vehicle starts with GUID_OPTIONS 0 (as ArduCopter): set bit 3 for rates."""
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient

    with open_link(url, signing=signing) as link:
        link.wait_heartbeat(10.0)
        ParamClient(link).set("GUID_OPTIONS", 8.0)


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
