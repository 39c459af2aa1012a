"""The embedded vehicle: the thesis's quadrotor behind a MAVLink endpoint, acting like ArduCopter SITL.

With no autopilot at hand ``sitl-ctl fly`` still flies something real over a real link:
the project's plant ((4.1)-(4.4), App. G motors and mixer, ``sitl_ctl.model``), its sensor
models and a simulated pilot behind a MAVLink 2 endpoint on loopback, behaving like
ArduCopter SITL wherever the runtime depends on it. This module is the public face; the
parts live in

- ``arducopter_standin``: the aircraft and its autopilot -- plant, sensors, the simulated
  pilot on the RC radio, RC overrides as ArduCopter applies them, ArduCopter's parameters,
  the flight modes STABILIZE / ALT_HOLD / GUIDED_NOGPS and their controllers;
- ``vehicle_endpoint``: the MAVLink endpoint on top of it -- ``VehicleSim`` (streams and
  message intervals, the parameter protocol, commands and their acks, SETUP_SIGNING, the
  lockstep tick) and ``VehicleServer`` (the listening link, signing, the wall-clock and
  lockstep loops);
- ``vehicle_config``: ``VehicleConfig``, the settings of both;
- ``vehicle_process``: ``EmbeddedVehicle``, which starts a server in a subprocess or a thread.

Time
----
Physics runs at ``physics_hz`` (1 kHz). Without ``lockstep`` simulated time follows the
wall clock (monotonic), catching up in bursts after a stall and giving up the backlog when
more than 0.1 s behind (counted in ``stats["resyncs"]``).

Lockstep protocol (``--lockstep``, ``rate_hz`` = the controller's rate)
------------------------------------------------------------------------
Simulated time advances only when the controller has answered:

1. When a client is present the vehicle emits, at t = 0, every stream due at t = 0.
2. Each *tick message* from the GCS system id (MAV_GCS_SYSID) advances simulated time by
   exactly one control period P = 1/rate_hz: RC_CHANNELS_OVERRIDE, SET_ATTITUDE_TARGET, or
   TIMESYNC with tc1 == 0 (send TIMESYNC on ticks where no command goes out, including
   during preflight: streams only flow while ticks come). Send exactly one tick message per
   tick; two in a row advance two periods. The command is applied first, then time advances.
3. The period is integrated in ceil(P x physics_hz) equal physics steps; every stream whose
   deadline falls in (t, t + P] is emitted at the physics step that reaches it, stamped with
   that step's simulated time (time_boot_ms / time_usec), all in one write after the step.
4. After each tick's messages the vehicle sends SYSTEM_TIME (time_boot_ms = the new simulated
   time, time_unix_usec = 0): the end-of-tick marker. Wait for it rather than for a stream
   message, whose interval (whole milliseconds, capped) need not divide the period.
5. Everything else (commands, parameters, SET_MESSAGE_INTERVAL) is answered at once without
   advancing time. HEARTBEAT goes out at 1 Hz of simulated time, and also every 0.5 s of
   wall time while no tick comes (liveness only; it carries the same state).

So a flight in lockstep is a deterministic function of the seed and the commands, however
loaded the machine is. Only the controller should send tick messages from the GCS system id:
a second GCS on 255 (MAVProxy sending overrides) would advance time too; peers with other
ids (MAVSDK's TIMESYNC from 245) do not.

Python API
----------
``EmbeddedVehicle(VehicleConfig(...)).start()`` runs the vehicle in a subprocess
(``python -m sitl_ctl.cli vehicle``, the second core) or, with ``mode="thread"``, in a
daemon thread; ``.url`` is the connection string for the client (``tcp:127.0.0.1:PORT``),
``.stop()`` ends it. ``VehicleSim`` is the socket-free core that tests drive directly.
"""
from __future__ import annotations

from sitl_ctl.sim.arducopter_standin import SUPPORTED_MODES, ArduCopterStandin, default_params
from sitl_ctl.sim.vehicle_config import DEFAULT_LISTEN, VehicleConfig
from sitl_ctl.sim.vehicle_endpoint import VehicleServer, VehicleSim, client_url_for, warm_kernels
from sitl_ctl.sim.vehicle_process import SIGNING_KEY_ENV, EmbeddedVehicle

__all__ = ["VehicleConfig", "VehicleSim", "VehicleServer", "EmbeddedVehicle", "default_params",
           "client_url_for", "SUPPORTED_MODES", "warm_kernels", "ArduCopterStandin", "DEFAULT_LISTEN",
           "SIGNING_KEY_ENV"]
