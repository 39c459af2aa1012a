"""The runtime imports nothing from the extras: fly, replay, simulate and inertia run with
scipy, matplotlib and every test-only package made unimportable (in this process and in the
embedded vehicle's subprocess, through a sitecustomize on PYTHONPATH)."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytestmark = pytest.mark.integration

# What `pip install sitl-ctl` does not bring: the analysis extra and the test extra.
BLOCKED = ("scipy", "matplotlib", "mavsdk", "MAVProxy", "pytest", "hypothesis", "ahrs", "defusedxml", "pynmeagps")

SITECUSTOMIZE = textwrap.dedent(f"""
    import sys
    class _Block:
        BLOCKED = {BLOCKED!r}
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in self.BLOCKED:
                raise ModuleNotFoundError(f"No module named {{name!r}} (blocked: not a runtime dependency)")
            return None
    sys.meta_path.insert(0, _Block())
""")


def _run(tmp_path, *args, timeout=240):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    return subprocess.run([sys.executable, "-c", "from sitl_ctl.cli import main; main()", *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_runtime_commands_need_no_extra(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(SITECUSTOMIZE)
    probe = subprocess.run([sys.executable, "-c", "import scipy"], env=dict(os.environ, PYTHONPATH=str(tmp_path)),
                           capture_output=True, text=True)
    assert probe.returncode != 0 and "blocked" in probe.stderr  # the blocker itself works

    fly = _run(tmp_path, "fly", "--duration", "2", "--log-dir", "fl")
    assert fly.returncode == 0, fly.stdout + fly.stderr
    assert "ended: duration" in fly.stdout
    rep = _run(tmp_path, "replay", "fl/flight.tlog")
    assert rep.returncode == 0, rep.stdout + rep.stderr
    sim = _run(tmp_path, "simulate", "--duration", "1", "--turbulence", "--wind", "3", "--gusts")
    assert sim.returncode == 0, sim.stdout + sim.stderr
    t = np.arange(0, 30, 0.01)
    np.savetxt(tmp_path / "swing.csv", np.c_[t, 8 * np.cos(2 * np.pi * 0.8821 * t)], delimiter=",",
               header="time_s,angle", comments="")
    ine = _run(tmp_path, "inertia", "--mass", "0.526", "--arm", "0.1125", "--csv", "swing.csv")
    assert ine.returncode == 0, ine.stdout + ine.stderr
    assert "0.0122" in ine.stdout

    # What does need an extra says so, in one line, before any work.
    plot = _run(tmp_path, "simulate", "--duration", "1", "--plot", "figs")
    assert plot.returncode != 0
    assert "needs matplotlib" in plot.stderr and "sitl-ctl[analysis]" in plot.stderr
    assert "Traceback" not in plot.stderr and not (tmp_path / "figs").exists()
