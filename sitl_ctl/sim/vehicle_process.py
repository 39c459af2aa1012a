"""Start and stop the embedded vehicle from Python: in a subprocess (the second core) or a thread.

``EmbeddedVehicle`` is what ``sitl-ctl fly`` with no ``--connect`` and the tests use. The
subprocess is ``python -m sitl_ctl.cli vehicle`` (``sim/vehicle_cli.py``) with the
``VehicleConfig`` spelled out as its options; it prints ``READY <url>`` once it listens. A
signing key goes by the environment (``SIGNING_KEY_ENV``), never the command line.
"""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time

from sitl_ctl.sim.vehicle_config import VehicleConfig
from sitl_ctl.sim.vehicle_endpoint import VehicleServer

__all__ = ["EmbeddedVehicle", "SIGNING_KEY_ENV"]

SIGNING_KEY_ENV = "SITL_CTL_VEHICLE_SIGNING_KEY"  # hex key for a vehicle subprocess (`sitl-ctl vehicle`)


def _cli_args(cfg: VehicleConfig, listen: str) -> list[str]:
    """``sitl-ctl vehicle``'s arguments for ``cfg`` (the options of ``sim/vehicle_cli.py``)."""
    a = ["vehicle", "--listen", listen, "--rate", repr(cfg.rate_hz), "--seed", str(cfg.seed),
         "--wind", repr(cfg.wind_m_s), "--wind-from", repr(cfg.wind_from_deg), "--start", cfg.start,
         "--start-alt", repr(cfg.start_alt_m), "--mode", cfg.start_mode, "--physics-hz", repr(cfg.physics_hz),
         "--sysid-param", cfg.gcs_sysid_param, "--announce"]
    if cfg.sched_loop_rate_hz is not None:
        a += ["--sched-loop-rate", repr(cfg.sched_loop_rate_hz)]
    if cfg.lockstep:
        a.append("--lockstep")
    if not cfg.sensor_noise:
        a.append("--no-noise")
    if cfg.engage_at_s is not None:
        a += ["--engage-at", repr(cfg.engage_at_s)]
    if cfg.drag_n_s_m is not None:
        a += ["--drag", repr(cfg.drag_n_s_m)]
    if cfg.vehicle_file is not None:
        a += ["--vehicle", cfg.vehicle_file]
    if cfg.tlog_path is not None:
        a += ["--tlog", str(cfg.tlog_path)]
    if cfg.pilot_sticks:
        a += ["--pilot-sticks", cfg.pilot_sticks]
    return a


class EmbeddedVehicle:
    """Start the embedded vehicle in a subprocess (default) or a thread; ``url`` to connect.

    ``listen`` with port 0 picks a free port. The subprocess prints ``READY <url>`` once it
    listens; ``start()`` waits for that line (``timeout_s``, numba's first compile included).
    """

    def __init__(self, config: VehicleConfig | None = None, mode: str = "process", max_sim_s: float | None = None):
        if mode not in ("process", "thread"):
            raise ValueError("mode must be 'process' or 'thread'")
        self.config = config if config is not None else VehicleConfig(listen="tcpin:127.0.0.1:0")
        self.mode = mode
        self.max_sim_s = max_sim_s
        self.url: str | None = None
        self.proc: subprocess.Popen | None = None
        self.server: VehicleServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int | None:
        return None if self.url is None else int(self.url.rsplit(":", 1)[1])

    def start(self, timeout_s: float = 120.0, notice=None) -> "EmbeddedVehicle":
        """Start it and wait until it listens. ``notice`` (a line sink) hears what it waits
        for if that takes more than a second (the first run compiles the model's kernels),
        and every 10 s that it is still alive."""
        if self.mode == "thread":
            self.server = VehicleServer(self.config, max_sim_s=self.max_sim_s)
            self.url = self.server.client_url
            self._thread = threading.Thread(target=self.server.run, name="embedded-vehicle", daemon=True)
            self._thread.start()
            return self
        argv = [sys.executable, "-m", "sitl_ctl.cli"] + _cli_args(self.config, self.config.listen)
        argv += ["--parent-pid", str(os.getpid())]
        if self.max_sim_s is not None:
            argv += ["--duration", repr(self.max_sim_s)]
        # stderr to a file, not a pipe nobody drains (a full pipe would stall the vehicle)
        self._stderr = tempfile.TemporaryFile(mode="w+")
        env = None
        if self.config.signing_key is not None:  # the key goes by the environment, never the command line
            env = dict(os.environ, **{SIGNING_KEY_ENV: bytes(self.config.signing_key).hex()})
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
                                     start_new_session=True, env=env)
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        next_notice = t0 + 1.0
        line = ""
        while time.monotonic() < deadline:
            if notice is not None and time.monotonic() >= next_notice:
                notice("starting the embedded vehicle (a first run compiles its kernels; cached afterwards) ..."
                       if next_notice == t0 + 1.0 else f"  still starting: {time.monotonic() - t0:.0f} s")
                next_notice = time.monotonic() + 10.0
            r, _w, _x = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                if line.startswith("READY "):
                    self.url = line.split()[1]
                    return self
                if line == "":
                    break
            if self.proc.poll() is not None:
                break
        err = ""
        if self.proc.poll() is not None:
            self._stderr.seek(0)
            err = self._stderr.read()[-2000:]
        self.stop()
        raise RuntimeError(f"embedded vehicle did not start: {line.strip()} {err}".strip())

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.server is not None:
            self.server.stop()
            if self._thread is not None:
                self._thread.join(timeout_s)
            self.server = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout_s)
            if self.proc.stdout is not None:
                self.proc.stdout.close()
            self._stderr.close()
            self.proc = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

