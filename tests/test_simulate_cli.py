"""``sitl-ctl simulate`` through click's CliRunner: short runs, JSON, npz, bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl import runlog
from sitl_ctl.cli import main

REQUIRED = ("controller", "gains", "trajectory", "duration_s", "rmse_position_m", "final_position_error_m",
            "max_position_error_m", "max_tilt_deg", "saturation_fraction", "diverged", "mode", "rate_hz",
            "wall_s", "realtime_factor")


def _run(*args):
    return CliRunner().invoke(main, ["simulate", *args])


def test_short_run_prints_a_table_and_writes_json_and_npz(tmp_path):
    j, npz = tmp_path / "out.json", tmp_path / "run.npz"
    r = _run("--controller", "cascade", "--trajectory", "step", "--duration", "1.5", "--no-noise",
             "--json", str(j), "--save", str(npz))
    assert r.exit_code == 0, r.output
    assert "rmse_position_m" in r.output and "realtime_factor" in r.output
    d = json.loads(j.read_text())
    for key in REQUIRED:
        assert key in d, key
    assert d["controller"] == "cascade" and d["gains"] == "cascade-default" and d["trajectory"] == "step"
    assert d["duration_s"] == 1.5 and d["mode"] == "sampled" and d["rate_hz"] == 100.0
    assert isinstance(d["diverged"], bool) and d["diverged"] is False
    assert d["estimator"] == "truth"  # --no-noise
    assert "attitude_error_rms_deg" not in d  # no estimator ran
    arrays, meta = runlog.load(npz)
    assert arrays["t_s"].shape == (151,)
    assert meta["controller"] == "cascade" and meta["summary"]["rmse_position_m"] == pytest.approx(d["rmse_position_m"])


def test_options_reach_the_simulation(tmp_path):
    npz = tmp_path / "run.npz"
    r = _run("--controller", "se3", "--duration", "1", "--no-noise", "--rate", "200", "--physics-rate", "2000",
             "--wind", "3,1,0", "--inertia-change", "0.5:0.07,0.07,0.12", "--thrust", "pilot", "--seed", "7",
             "--offset", "0.2,0,0", "--save", str(npz), "--json", "-")
    assert r.exit_code == 0, r.output
    arrays, meta = runlog.load(npz)
    assert meta["control_hz"] == 200.0 and meta["physics_hz"] == 2000.0 and meta["seed"] == 7
    assert meta["wind_ned_m_s"] == [3.0, 1.0, 0.0] and meta["thrust"] == "pilot"
    assert meta["inertia_change"] == [0.5, 0.07, 0.07, 0.12]
    assert arrays["t_s"].shape == (201,)
    np.testing.assert_allclose(arrays["true_inertia_kg_m2"][-1], [0.07, 0.07, 0.12])
    np.testing.assert_array_equal(arrays["thrust_n"], arrays["thrust_pilot_n"])
    assert arrays["true_p_ned_m"][0, 0] - arrays["p_d"][0, 0] == pytest.approx(0.2)


def test_gusts_flag():
    r = _run("--controller", "cascade", "--duration", "9", "--gusts", "--no-noise", "--json", "-", "--quiet")
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize("args, needle", [
    (["--inertia-change", "5:0.07,0.07"], "expected 3 numbers"),
    (["--inertia-change", "0.07,0.07,0.12"], "T:IX,IY,IZ"),
    (["--inertia-change", "x:0.07,0.07,0.12"], "not a number"),
    (["--inertia-change", "5:0.07,-0.07,0.12"], "positive"),
    (["--wind", "3,4"], "one speed"),
    (["--wind", "fast"], "not a comma-separated"),
    (["--offset", "1,2"], "expected 3"),
    (["--rate", "300"], "integer multiple"),
    (["--rate", "0"], "control_hz must be > 0"),
    (["--duration", "-1"], "> 0"),
    (["--controller", "cascade", "--gains", "no-such-preset"], "unknown gain preset"),
    (["--controller", "cascade", "--gains", "se3-default"], "for the se3 controller"),
    (["--mode", "continuous", "--estimator", "ecf"], "continuous mode"),
    (["--save", "run.txt"], ".npz"),
    (["--controller", "pid"], "Invalid value"),
])
def test_bad_input_is_a_clear_error(args, needle):
    r = _run("--duration", "0.2", "--no-noise", *args)
    assert r.exit_code != 0
    assert needle in r.output, r.output
    assert "Traceback" not in r.output
    assert not isinstance(r.exception, Exception) or isinstance(r.exception, SystemExit)


def test_plot_missing_module_is_a_clear_error(monkeypatch, tmp_path):
    """Without the analysis extra --plot says which package and how to get it, before the run."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else real(name, *a))
    r = _run("--controller", "cascade", "--duration", "0.2", "--no-noise", "--plot", str(tmp_path / "figs"))
    assert r.exit_code != 0 and "--plot needs matplotlib" in r.output and "sitl-ctl[analysis]" in r.output
    assert not (tmp_path / "figs").exists()


def test_diverging_run_reports_and_does_not_crash(tmp_path):
    # a 250 m/s wind with 0.1 N s/m drag pushes 25 N: more than the motors' 21.6 N can resist
    j = tmp_path / "d.json"
    r = _run("--controller", "cascade", "--duration", "10", "--no-noise", "--wind", "250", "--drag", "0.1",
             "--json", str(j), "--quiet")
    assert r.exit_code == 0, r.output
    d = json.loads(j.read_text())
    assert d["diverged"] is True and "position error" in d["diverged_reason"]
    assert d["simulated_s"] < 10.0  # stopped early


def test_plot_writes_figures(tmp_path):
    out = tmp_path / "figs"
    r = _run("--controller", "cascade", "--duration", "0.5", "--no-noise", "--offset", "0.2,0,0", "--plot", str(out))
    assert r.exit_code == 0, r.output
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) >= 3 and "figures to" in r.output


def test_ecf_estimator_reports_estimation_keys(tmp_path):
    j = tmp_path / "e.json"
    r = _run("--controller", "cascade", "--duration", "0.5", "--estimator", "ecf", "--estimator-beside",
             "--json", str(j), "--quiet")
    assert r.exit_code == 0, r.output
    d = json.loads(j.read_text())
    assert d["estimator"] == "ecf" and d["estimator_in_loop"] is False
    assert d["attitude_error_rms_deg"] >= 0 and d["position_estimate_rms_m"] > 0


def test_reference_parameters(tmp_path):
    npz = tmp_path / "c.npz"
    r = _run("--controller", "cascade", "--trajectory", "circle", "--ref", "radius_m=2", "--ref", "omega_rad_s=0.8",
             "--duration", "0.5", "--no-noise", "--save", str(npz), "--quiet")
    assert r.exit_code == 0, r.output
    _, meta = runlog.load(npz)
    assert "radius_m=2.0" in meta["reference"] and "omega_rad_s=0.8" in meta["reference"]
    bad = _run("--trajectory", "circle", "--ref", "diameter=2", "--duration", "0.2", "--no-noise")
    assert bad.exit_code != 0 and "diameter" in bad.output and "Traceback" not in bad.output
    bad = _run("--trajectory", "circle", "--ref", "radius_m", "--duration", "0.2", "--no-noise")
    assert bad.exit_code != 0 and "KEY=VALUE" in bad.output
