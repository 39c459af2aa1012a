"""sitl-ctl sweep: the study file, the runs it makes, the mapping onto the simulator, the rows,
the summary, the heat-maps, and short real sweeps inline and on a loopback Dask cluster."""
import csv
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl import compare as C
from sitl_ctl.cli import main
from sitl_ctl.params import ParamError
from sitl_ctl.sweep import engine
from sitl_ctl.sweep.plots import heatmap_cells, make_axis
from sitl_ctl.sweep.study import (PARAM_MEANING, PARAMS, Arm, Run, Scenario, load_study, parse_value,
                                  study_from_mapping)


def write(tmp_path, text, name="study.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


STUDY = """
controllers = ["two-step", "cascade"]
presets = ["2step-sampled", "thesis-2step-sim"]
duration_s = 2.0

[grid]
task = "circle"
wind_m_s = [0.0, 5.0]
inertia_scale = [1.0, 3.0]
seed = [0, 10]

[plot]
x = "wind_m_s"
y = "inertia_scale"
"""


def test_grid_runs_are_grid_by_arms_with_arms_innermost(tmp_path):
    study = load_study(write(tmp_path, STUDY))
    arms = study.arms()
    # two presets for two-step, none for cascade: cascade flies its default
    assert [a.label for a in arms] == ["two-step [2step-sampled]", "two-step [thesis-2step-sim]", "cascade"]
    runs = study.runs()
    assert len(runs) == 2 * 2 * 2 * 3
    assert [r.index for r in runs] == list(range(len(runs)))
    assert all(runs[i].scenario == runs[i + 1].scenario == runs[i + 2].scenario for i in range(0, len(runs), 3))
    assert {(r.scenario.wind_m_s, r.scenario.inertia_scale, r.scenario.seed) for r in runs} == \
        {(w, i, s) for w in (0.0, 5.0) for i in (1.0, 3.0) for s in (0, 10)}
    assert all(r.scenario.task == "circle" and r.duration_s == 2.0 and r.sample is None for r in runs)
    assert study.heatmap_axes() == ("wind_m_s", "inertia_scale")
    assert study.varying() == ["wind_m_s", "inertia_scale", "seed"]


def test_monte_carlo_draws_are_seeded_shared_by_arms_and_seed_each_run(tmp_path):
    text = """
controllers = ["cascade", "se3"]
[grid]
seed = 100
[random]
samples = 5
seed = 7
mass_scale = {uniform = [0.8, 1.2]}
wind_m_s = {loguniform = [0.5, 8.0]}
task = {choice = ["hover", "circle"]}
"""
    a = load_study(write(tmp_path, text)).runs()
    b = load_study(write(tmp_path, text)).runs()
    assert len(a) == 5 * 2
    assert [r.scenario for r in a] == [r.scenario for r in b]  # reproducible
    for k in range(5):
        pair = [r for r in a if r.sample == k]
        assert pair[0].scenario == pair[1].scenario and pair[0].arm != pair[1].arm  # like for like
        assert pair[0].scenario.seed == 100 + k
        assert 0.8 <= pair[0].scenario.mass_scale <= 1.2 and 0.5 <= pair[0].scenario.wind_m_s <= 8.0
    assert len({r.scenario.mass_scale for r in a}) == 5
    other = load_study(write(tmp_path, text.replace("seed = 7", "seed = 8"))).runs()
    assert [r.scenario.mass_scale for r in other] != [r.scenario.mass_scale for r in a]


@pytest.mark.parametrize("text, key", [
    ("controlers = ['se3']", "'controlers'"),
    ("[grid]\nwind = [1.0]", "'wind'"),
    ("[random]\nsamples = 2\nmass = {uniform = [1, 2]}", "'mass'"),
    ("[random]\nsamples = 2\nmass_scale = {gauss = [1, 2]}", "'gauss'"),
    ("[random]\nsamples = 2\nmass_scale = {uniform = [2, 1]}", "mass_scale.uniform"),
    ("[random]\nsamples = 2\nseed = 3\nseed_x = 1", "'seed_x'"),
    ("[random]\nmass_scale = {uniform = [1, 2]}", "samples"),
    ("[plot]\nx = 'wind_m_s'\ny = 'seed'\ncolour = 'red'", "'colour'"),
    ("[plot]\nx = 'wind_m_s'\ny = 'seed'", "plot.x"),  # wind_m_s does not vary
    ("[grid]\nwind_m_s = ['strong']", "wind_m_s: expected float"),
    ("[grid]\nrate_hz = [300.0]", "rate_hz"),
    ("[grid]\nsensor_noise = [2.0]", "sensor_noise"),
    ("[grid]\ninertia_scale = [0.0]", "inertia_scale"),
    ("[grid]\ntask = ['loop']", "task"),
    ("[grid]\nadapt = [1]", "adapt: expected bool"),
    ("controllers = ['cascade']\npresets = ['2step-sampled']", "presets"),
    ("controllers = ['pid']", "'pid'"),
    ("[grid]\nwind_m_s = [1.0, 2.0]\n[random]\nsamples = 2\nwind_m_s = {uniform = [0, 1]}", "wind_m_s"),
    ("[random]\nsamples = 2\nadapt = {uniform = [0, 1]}", "adapt"),
    ("[random]\nsamples = 2\nseed = 1\n[grid]\nseed = [1]\n[plot]\nx = 'seed'", "give both x and y"),
    ("grid = 3", "[grid] must be a table"),
])
def test_bad_study_files_name_the_key(tmp_path, text, key):
    with pytest.raises(ParamError) as err:
        load_study(write(tmp_path, text)).runs()
    assert key in str(err.value), str(err.value)
    assert "study.toml" in str(err.value)


def test_every_parameter_is_documented_and_parsed():
    assert set(PARAM_MEANING) == set(PARAMS)
    assert parse_value("adapt", "false") is False and parse_value("seed", "3") == 3
    assert parse_value("wind_m_s", "2.5") == 2.5 and parse_value("task", "circle") == "circle"
    with pytest.raises(ParamError, match="seed"):
        parse_value("seed", "1.5")
    with pytest.raises(ParamError, match="unknown parameter 'gust'"):
        parse_value("gust", "1")


def _run(**scenario):
    arm = Arm(scenario.pop("controller", "cascade"), scenario.pop("preset", None))
    return Run(0, arm, Scenario(**scenario), 2.0)


def test_a_compare_case_as_a_sweep_run_is_the_same_flight():
    # reuse, not a copy: compare's hover-gusts / wind-5 and circle / inertia-x3 cases
    cfg = engine.sim_config(_run(controller="two-step", task="hover", gusts=1.0, wind_m_s=5.0))
    assert cfg == C.sim_config(C.Case("two-step", C.Task.HOVER_GUSTS, C.Condition.WIND_5, 2.0, 0))
    cfg = engine.sim_config(_run(controller="se3", task="circle", inertia_scale=3.0))
    assert cfg == C.sim_config(C.Case("se3", C.Task.CIRCLE, C.Condition.INERTIA_X3, 2.0, 0))
    cfg = engine.sim_config(_run(controller="se3", task="figure8", seed=4))
    assert cfg == C.sim_config(C.Case("se3", C.Task.FIGURE8, C.Condition.NOMINAL, 2.0, 4))


def test_every_scenario_parameter_reaches_the_simulator():
    base = engine.sim_config(_run())
    cfg = engine.sim_config(_run(preset="se3-default", controller="se3", gusts=2.0, turbulence=0.5,
                                 mass_scale=1.2, initial_error_m=0.3, estimator="ecf", sensor_noise=2.0,
                                 rate_hz=50.0, drag_n_s_m=0.2, adapt=False, seed=9))
    assert base.gusts == () and not base.turbulence and base.estimator == "truth"
    assert [g.amplitude_m_s for g in cfg.gusts] == [2.0 * g.amplitude_m_s for g in
                                                     engine.sim_config(_run(gusts=1.0)).gusts]
    assert cfg.turbulence and cfg.turbulence_intensity == 0.5
    assert cfg.plant_vehicle.mass_kg == pytest.approx(1.2 * base.plant_vehicle.mass_kg)
    assert cfg.vehicle.mass_kg == base.vehicle.mass_kg  # the controller is not told
    assert cfg.initial_offset_ned_m == (0.3, 0.0, 0.0)
    assert cfg.estimator == "ecf" and cfg.sensor_noise
    from sitl_ctl.model.sensors import SensorParams

    assert cfg.sensors.gps_pos_noise_std_m == tuple(2.0 * v for v in SensorParams().gps_pos_noise_std_m)
    assert cfg.sensors.gyro_noise_density_rad_s_sqrt_hz == 2.0 * SensorParams().gyro_noise_density_rad_s_sqrt_hz
    assert cfg.sensors.gyro_bias_rad_s == SensorParams().gyro_bias_rad_s  # biases are not noise
    assert cfg.control_hz == 50.0 and cfg.plant_vehicle.linear_drag_n_s_m == 0.2
    assert cfg.options.adapt is False and cfg.seed == 9 and cfg.preset == "se3-default"


def test_plant_mass_is_the_plants_alone():
    # a heavier plant sags under the nominal hover thrust (the controller is built nominal)
    nominal = engine.run_one(_run(controller="cascade"))
    heavy = engine.run_one(_run(controller="cascade", mass_scale=1.3))
    assert nominal.error is None and heavy.error is None
    assert nominal.rmse_position_m < 1e-6 < 0.01 < heavy.rmse_position_m


def fake_result(i, arm, rmse, lost=False, **scenario):
    r = engine.RunResult(Run(i, Arm(arm), Scenario(**scenario), 1.0), rmse_position_m=rmse,
                         max_tilt_deg=5.0 + i, diverged=lost)
    return r


def test_summary_and_heatmap_cells():
    res = [fake_result(0, "se3", 0.1, wind_m_s=0.0, inertia_scale=1.0),
           fake_result(1, "se3", 0.3, wind_m_s=0.0, inertia_scale=1.0, seed=1),
           fake_result(2, "se3", None, lost=True, wind_m_s=5.0, inertia_scale=1.0),
           fake_result(3, "se3", 0.5, wind_m_s=5.0, inertia_scale=3.0),
           fake_result(4, "cascade", 0.2, wind_m_s=0.0, inertia_scale=1.0)]
    rows = {s["arm"]: s for s in engine.summary_rows(res)}
    assert rows["se3"]["runs"] == 4 and rows["se3"]["lost"] == 1
    assert rows["se3"]["rmse_median_m"] == pytest.approx(0.3) and rows["se3"]["rmse_max_m"] == 0.5
    assert rows["se3"]["worst_run"] == 2 and "wind_m_s=5" in rows["se3"]["worst"]
    assert rows["cascade"]["lost"] == 0 and rows["cascade"]["worst_run"] == 4
    md = engine.summary_markdown(res)
    assert "| se3 | 4 | 1 (25 %) | 0.300 |" in md
    cells = heatmap_cells(res, "wind_m_s", "inertia_scale")
    assert cells.arms == ("se3", "cascade") and cells.x.labels == ("0", "5") and cells.y.labels == ("1", "3")
    se3 = 0
    assert cells.rmse_median_m[se3, 0, 0] == pytest.approx(0.2)  # median of 0.1 and 0.3
    assert math.isnan(cells.rmse_median_m[se3, 0, 1])  # the one run there lost control
    assert cells.lost_fraction[se3, 0, 1] == 1.0 and cells.lost_fraction[se3, 1, 1] == 0.0
    assert math.isnan(cells.lost_fraction[1, 1, 1]) and cells.runs[1].sum() == 1  # cascade: one run


def test_many_values_are_binned():
    ax = make_axis("mass_scale", list(np.linspace(0.8, 1.2, 40)), bins=4)
    assert len(ax.labels) == 4 and ax.index(0.8) == 0 and ax.index(1.2) == 3 and ax.index(1.01) == 2
    cat = make_axis("task", ["hover", "circle", "hover"], bins=4)
    assert cat.labels == ("circle", "hover") and cat.index("hover") == 1


def test_csv_has_every_input_and_metric(tmp_path):
    res = [fake_result(0, "se3", 0.1, wind_m_s=2.0), fake_result(1, "se3", None, lost=True, wind_m_s=4.0)]
    res[1].error = "RuntimeError: boom"
    p = engine.write_csv(res, tmp_path / "runs.csv")
    rows = list(csv.DictReader(p.open()))
    assert list(rows[0]) == engine.columns()
    assert set(PARAMS) <= set(rows[0]) and set(C.METRICS) <= set(rows[0])
    assert rows[0]["wind_m_s"] == "2.0" and rows[0]["rmse_position_m"] == "0.1" and rows[0]["lost_control"] == "False"
    assert rows[1]["rmse_position_m"] == "" and rows[1]["error"] == "RuntimeError: boom"
    assert rows[1]["lost_control"] == "True"


def test_cli_rejects_bad_input(tmp_path):
    r = CliRunner().invoke(main, ["sweep", str(write(tmp_path, "[grid]\nwindy = [1.0]")), "--dry-run"])
    assert r.exit_code == 2 and "'windy'" in r.output
    r = CliRunner().invoke(main, ["sweep", "--grid", "wind=1,2", "--dry-run"])
    assert r.exit_code == 2 and "'wind'" in r.output
    r = CliRunner().invoke(main, ["sweep", "--random", "mass_scale=uniform:1", "--samples", "2", "--dry-run"])
    assert r.exit_code == 2 and "two finite numbers" in r.output
    r = CliRunner().invoke(main, ["sweep", "--inline", "--scheduler", "tcp://127.0.0.1:1"])
    assert r.exit_code == 2 and "exclude each other" in r.output
    r = CliRunner().invoke(main, ["sweep", "--grid", "mass_scale=5", "--controller", "se3", "--dry-run"])
    assert r.exit_code == 2 and "cannot lift" in r.output  # found before any run
    r = CliRunner().invoke(main, ["sweep", str(tmp_path / "none.toml"), "--dry-run"])
    assert r.exit_code == 2 and "no such file" in r.output


def test_cli_dry_run_counts_and_options_override_the_file(tmp_path):
    p = write(tmp_path, STUDY)
    r = CliRunner().invoke(main, ["sweep", str(p), "--dry-run", "--grid", "seed=1,2,3", "--controller", "two-step"])
    assert r.exit_code == 0, r.output
    assert "24 runs (12 scenarios x 2 controller/preset)" in r.stderr


def test_short_real_sweep_inline(tmp_path):
    # hover, 1 s: a calm and a windy point, and one that starts beyond the divergence limit
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["sweep", "--inline", "--controller", "cascade", "--duration", "1",
                                  "--grid", "wind_m_s=0,5", "--grid", "initial_error_m=0,60",
                                  "--out", str(out), "--json", "-"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    runs = {(row["wind_m_s"], row["initial_error_m"]): row for row in doc["runs"]}
    assert len(runs) == 4
    assert runs[(0.0, 0.0)]["rmse_position_m"] < 1e-6 < 0.05 < runs[(5.0, 0.0)]["rmse_position_m"] < 0.5
    for w in (0.0, 5.0):
        diverged = runs[(w, 60.0)]
        assert diverged["diverged"] and diverged["lost_control"] and "position error" in diverged["diverged_reason"]
    assert doc["summary"][0]["lost"] == 2
    assert "| cascade | 4 | 2 (50 %)" in r.stderr  # with --json - the summary goes to stderr
    assert "[4/4]" in r.stderr
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert [float(x["rmse_position_m"] or "nan") for x in rows][:2] == \
        pytest.approx([runs[(0.0, 0.0)]["rmse_position_m"], runs[(0.0, 60.0)]["rmse_position_m"] or math.nan],
                      nan_ok=True)
    for name in ("heatmap-rmse.png", "heatmap-lost.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def flaky_runner(run):
    """Module-level (the Dask workers import it): the run with seed 1 raises."""
    if run.scenario.seed == 1:
        raise RuntimeError("worker-side failure")
    return engine.run_one(run)


def test_sweep_on_the_loopback_cluster_matches_inline_and_keeps_failures(dask_scheduler):
    study = study_from_mapping({"controllers": ["se3"], "duration_s": 1.0,
                                "grid": {"wind_m_s": [3.0], "gusts": [1.0], "seed": [0, 1, 2]}})
    remote = engine.run_study(study, scheduler=dask_scheduler, runner=flaky_runner)
    assert [r.run.index for r in remote] == [0, 1, 2]
    assert remote[1].error == "RuntimeError: worker-side failure" and remote[1].lost
    local = engine.run_study(study, inline=True)
    for i in (0, 2):
        assert remote[i].error is None and remote[i].rmse_position_m > 0.01
        assert (remote[i].rmse_position_m, remote[i].max_tilt_deg) == (local[i].rmse_position_m, local[i].max_tilt_deg)


@pytest.mark.parametrize("name, runs", [("sweep-wind-inertia.toml", 96), ("sweep-monte-carlo.toml", 40 * 3)])
def test_the_documented_studies_load(name, runs):
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "docs" / name
    r = CliRunner().invoke(main, ["sweep", str(path), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert f"sweep: {runs} runs" in r.stderr
