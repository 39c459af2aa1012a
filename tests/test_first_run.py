"""A newcomer's first run: a cold numba cache, every wait saying what it waits for."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from sitl_ctl.runtime.pipeline import PipelineConfig
from sitl_ctl.runtime.session import EXIT_NOT_STARTED, EndReason, Session, SessionOptions

pytestmark = pytest.mark.integration


def _fly(tmp_path, *args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-c", "from sitl_ctl.cli import main; main()", "fly", *args],
                          cwd=tmp_path, env=dict(os.environ, **(env or {})), capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_cold_cache_flies_first_time_and_says_why_it_waits(tmp_path):
    """An empty numba cache (NUMBA_CACHE_DIR: this process and the vehicle's compile from
    nothing, the suite's own cache untouched) flies the default flight to its end."""
    r = _fly(tmp_path, "--duration", "2", "--log-dir", "log", "--json", "-",
             env={"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")})
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(r.stdout)  # with --json -, stdout is the JSON alone
    assert d["end_reason"] == "duration" and d["ticks"] == 201
    assert "compiling the controller and estimator kernels" in r.stderr and "done in" in r.stderr
    assert "starting the embedded vehicle" in r.stderr
    assert "ended: duration" in r.stderr  # the human summary went to stderr
    assert any((tmp_path / "numba-cache").rglob("*.nbi"))  # and the cache is filled for next time


def test_connect_to_nothing_is_a_clear_preflight_failure(tmp_path):
    r = _fly(tmp_path, "--connect", "udpin:127.0.0.1:0", "--duration", "1", "--log-dir", "log")
    assert r.returncode == EXIT_NOT_STARTED
    assert "connecting to udpin:127.0.0.1:0; waiting for the vehicle's heartbeat" in r.stderr
    assert "ended: preflight_failed" in r.stdout and "no vehicle heartbeat" in r.stdout
    logs = r.stdout.split("logs:")[1].split()
    assert logs and all((tmp_path / p).exists() or os.path.exists(p) for p in logs)


def test_engage_wait_speaks_at_start_while_alive_and_on_giving_up(tmp_path):
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    said = []
    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0,
                                        start_mode="ALT_HOLD"), mode="thread").start()
    try:
        cfg = PipelineConfig(controller="two-step", trajectory="hover", time_base="lockstep")
        opts = SessionOptions(url=veh.url, pipeline=cfg, log_dir=tmp_path, engage_now=False, set_mode=True,
                              stream_check_s=0.5, engage_timeout_s=3.0, notice_every_s=1.0, notice=said.append)
        res = __import__("asyncio").run(Session(opts).run())
    finally:
        veh.stop()
    assert res.end_reason == EndReason.NOT_ENGAGED.value
    assert said[0].startswith("connecting to ")
    assert any("preflight:" in s for s in said)
    waiting = [s for s in said if "waiting for RC7 high" in s]
    assert "--engage-now" in waiting[0] and "giving up after 3 s" in waiting[0]
    assert len([s for s in said if "still waiting for RC7 high: RC7 = " in s]) >= 2
