"""sitl-ctl compare: the scenario grid, the table, Dask, and a short real run."""
import json

import pytest
from click.testing import CliRunner

from sitl_ctl import compare as C
from sitl_ctl.cli import main


def fake_runner(case):
    """Deterministic stand-in for the closed loop: rmse encodes the case."""
    ctrl = C.CONTROLLERS.index(case.controller)
    task = list(C.Task).index(case.task)
    cond = list(C.Condition).index(case.condition)
    r = C.CaseResult(case.controller, case.task.value, case.condition.value, case.duration_s,
                     rmse_position_m=0.1 * (ctrl + 1) + 0.01 * task + 0.001 * cond, max_tilt_deg=10.0 + ctrl)
    if case.controller == "se3" and case.condition is C.Condition.INERTIA_X3:
        r.diverged = True
    return r


def test_grid_is_controllers_by_tasks_by_conditions():
    cases = C.cases_for(C.CONTROLLERS, list(C.Task), list(C.Condition), 1.0, 0)
    assert len(cases) == 4 * 3 * 3
    assert len({(c.controller, c.task, c.condition) for c in cases}) == 36


def test_scenarios_are_feasible_references():
    from sitl_ctl.control.reference import make_reference

    for spec in C.TASKS.values():
        ref = make_reference(spec.reference, **spec.reference_kwargs)
        s = ref.sample(0.0)
        assert s.p.tolist() == [0.0, 0.0, -1.0]  # every task starts at the hover point, at rest
        assert not s.v.any() and not s.a.any()
    assert C.condition_plant(C.Condition.NOMINAL) == (1.0, (0.0, 0.0, 0.0))
    assert C.condition_plant(C.Condition.INERTIA_X3) == (3.0, (0.0, 0.0, 0.0))
    assert C.condition_plant(C.Condition.WIND_5) == (1.0, (5.0, 0.0, 0.0))
    assert C.condition_plant(C.Condition.INERTIA_X3, 10.0, 7.0) == (10.0, (0.0, 0.0, 0.0))
    assert C.condition_label(C.Condition.INERTIA_X3, 10.0) == "inertia ×10"
    assert C.condition_label(C.Condition.WIND_5, wind_m_s=2.5) == "wind 2.5 m/s"


@pytest.mark.parametrize("where", ["inline", "dask"])
def test_run_cases_keeps_order_and_reports_progress(where, request):
    cases = C.cases_for(C.CONTROLLERS, [C.Task.CIRCLE], list(C.Condition), 1.0, 0)
    seen = []
    scheduler = request.getfixturevalue("dask_scheduler") if where == "dask" else None
    res = C.run_cases(cases, progress=lambda d, n, c, r: seen.append((d, n)), runner=fake_runner,
                      scheduler=scheduler)
    assert [(r.controller, r.condition) for r in res] == [(c.controller, c.condition.value) for c in cases]
    assert sorted(seen) == [(i, len(cases)) for i in range(1, len(cases) + 1)]


def test_markdown_table_marks_best_and_diverged():
    cases = C.cases_for(C.CONTROLLERS, list(C.Task), list(C.Condition), 1.0, 0)
    res = C.run_cases(cases, runner=fake_runner)
    table = C.markdown_table(res)
    lines = table.splitlines()
    assert len(lines) == 2 + 12
    assert lines[0].startswith("| task | controller | nominal: RMSE (m)")
    four_step_circle = next(ln for ln in lines if ln.startswith("| circle | four-step"))
    assert "**0.110**" in four_step_circle  # four-step has the lowest rmse in the fake
    se3 = next(ln for ln in lines if ln.startswith("| figure-8 | se3"))
    assert se3.count("diverged") == 2  # rmse and tilt cells under inertia x3 (no stop time in the fake)
    assert "**" not in se3


def test_inverted_runs_are_flagged_not_best():
    rows = [C.CaseResult("two-step", "circle", "nominal", 1.0, rmse_position_m=0.01, max_tilt_deg=169.0),
            C.CaseResult("cascade", "circle", "nominal", 1.0, rmse_position_m=0.05, max_tilt_deg=9.0)]
    table = C.markdown_table(rows, ["two-step", "cascade"], [C.Task.CIRCLE], [C.Condition.NOMINAL])
    assert "| circle | two-step | 0.010 † | 169.0 |" in table
    assert "| circle | cascade | **0.050** | 9.0 |" in table
    assert "† tilted past 90°" in table


def test_errors_become_rows_not_crashes(monkeypatch):
    def boom(config):
        raise RuntimeError("plant went NaN")

    import sitl_ctl.compare as mod

    monkeypatch.setattr(mod, "sim_config", lambda case: None)
    import types

    fake = types.ModuleType("sitl_ctl.sim.closed_loop")
    fake.simulate = boom
    monkeypatch.setitem(__import__("sys").modules, "sitl_ctl.sim.closed_loop", fake)
    r = C.run_case(C.Case("two-step", C.Task.CIRCLE, C.Condition.NOMINAL, 1.0, 0))
    assert r.error == "RuntimeError: plant went NaN" and r.diverged
    assert "error" in C.markdown_table([r], ["two-step"], [C.Task.CIRCLE], [C.Condition.NOMINAL])


def test_cli_bad_arguments():
    r = CliRunner().invoke(main, ["compare", "--duration", "-1"])
    assert r.exit_code == 2 and "--duration" in r.output
    r = CliRunner().invoke(main, ["compare", "--controller", "pid"])
    assert r.exit_code == 2 and "pid" in r.output


def test_short_real_run_through_the_command(tmp_path):
    # the real closed loop, 1 simulated second per run, baselines on one task
    out = tmp_path / "cmp.json"
    r = CliRunner().invoke(main, ["compare", "--duration", "1", "--inline", "--controller", "cascade",
                                  "--controller", "se3", "--task", "circle", "--json", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert len(doc["runs"]) == 2 * 3
    for run in doc["runs"]:
        assert run["error"] is None, run
        assert 0.0 <= run["rmse_position_m"] < 1.0 and 0.0 <= run["max_tilt_deg"] < 90.0
    # the table went to stdout; progress lines went to stderr
    assert "| circle | cascade |" in r.stdout and "| circle | se3 |" in r.stdout
    assert "[6/6]" in r.stderr and "[6/6]" not in r.stdout


def test_wind_and_inertia_reach_the_plant():
    # the conditions must change what the plant does (a condition that changes nothing is a bug)
    cfg = {k: C.sim_config(C.Case("se3", C.Task.HOVER_GUSTS, k, 2.0, 0)) for k in C.Condition}
    assert cfg[C.Condition.NOMINAL].inertia_change is None
    ic = cfg[C.Condition.INERTIA_X3].inertia_change
    assert ic[0] == 0.0 and ic[1:] == pytest.approx([3 * i for i in cfg[C.Condition.NOMINAL].vehicle.inertia_kg_m2])
    assert cfg[C.Condition.WIND_5].wind_ned_m_s == (5.0, 0.0, 0.0)
    assert cfg[C.Condition.NOMINAL].vehicle.linear_drag_n_s_m > 0  # otherwise wind cannot act
    assert len(cfg[C.Condition.NOMINAL].gusts) == 2
    calm = C.run_case(C.Case("se3", C.Task.CIRCLE, C.Condition.NOMINAL, 2.0, 0))
    windy = C.run_case(C.Case("se3", C.Task.CIRCLE, C.Condition.WIND_5, 2.0, 0))
    assert windy.rmse_position_m > 1.5 * calm.rmse_position_m


def test_dask_and_inline_give_the_same_numbers(dask_scheduler):
    # deterministic for a seed, whichever process runs it
    cases = C.cases_for(["cascade", "se3"], [C.Task.HOVER_GUSTS], [C.Condition.WIND_5], 1.5, 3)
    a = C.run_cases(cases, inline=True)
    b = C.run_cases(cases, scheduler=dask_scheduler)
    for x, y in zip(a, b):
        assert x.error is None and y.error is None
        assert x.rmse_position_m > 0.01  # the wind and the gusts moved it: a number worth comparing
        assert (x.rmse_position_m, x.max_tilt_deg, x.saturation_fraction) == \
            (y.rmse_position_m, y.max_tilt_deg, y.saturation_fraction)


def test_the_command_on_an_existing_cluster(dask_scheduler):
    r = CliRunner().invoke(main, ["compare", "--duration", "1", "--controller", "cascade", "--task", "circle",
                                  "--condition", "nominal", "--scheduler", dask_scheduler, "--json", "-"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert f"the Dask cluster at {dask_scheduler}" in r.stderr
    inline = C.run_case(C.Case("cascade", C.Task.CIRCLE, C.Condition.NOMINAL, 1.0, 0))
    assert doc["runs"][0]["rmse_position_m"] == inline.rmse_position_m
    r = CliRunner().invoke(main, ["compare", "--inline", "--scheduler", dask_scheduler])
    assert r.exit_code == 2 and "exclude each other" in r.output


def test_presets_add_arms_labelled_by_preset():
    cases = C.cases_for(["cascade"], [C.Task.CIRCLE], [C.Condition.WIND_5], 1.0, 0,
                        presets=["4step-sampled+force", "2step-sampled+force"])
    assert [(c.controller, c.preset, c.label) for c in cases] == [
        ("cascade", None, "cascade"),
        ("four-step", "4step-sampled+force", "four-step [4step-sampled+force]"),
        ("two-step", "2step-sampled+force", "two-step [2step-sampled+force]")]
    assert C.sim_config(cases[1]).preset == "4step-sampled+force"
    assert C.sim_config(cases[0]).preset is None  # the controller's default


def test_ratio_table_is_over_the_best_baseline_that_kept_control():
    rows = [C.CaseResult("cascade", "circle", "wind-5", 1.0, rmse_position_m=0.10, max_tilt_deg=10.0),
            C.CaseResult("se3", "circle", "wind-5", 1.0, rmse_position_m=0.05, max_tilt_deg=120.0),  # inverted
            C.CaseResult("two-step [x]", "circle", "wind-5", 1.0, rmse_position_m=0.03, max_tilt_deg=10.0),
            C.CaseResult("four-step", "circle", "wind-5", 1.0, rmse_position_m=0.2, diverged=True)]
    table = C.baseline_ratio_table(rows, ["cascade", "se3", "two-step [x]", "four-step"], [C.Task.CIRCLE],
                                   [C.Condition.WIND_5])
    assert "| circle | two-step [x] | 0.30 |" in table  # over cascade's 0.10: se3 lost control
    assert "| circle | four-step | lost |" in table
    assert "cascade |" not in table.split("\n", 2)[2]  # baselines get no row of their own
    assert C.baseline_ratio_table(rows[2:], ["two-step [x]", "four-step"], [C.Task.CIRCLE],
                                  [C.Condition.WIND_5]) == ""


def test_a_preset_through_the_command():
    r = CliRunner().invoke(main, ["compare", "--duration", "1", "--inline", "--controller", "cascade",
                                  "--preset", "2step-sampled+force", "--task", "hover-gusts",
                                  "--condition", "wind-5"])
    assert r.exit_code == 0, r.output
    assert "| hover + gusts | two-step [2step-sampled+force] |" in r.stdout
    assert "over the best baseline's" in r.stdout
    r = CliRunner().invoke(main, ["compare", "--preset", "no-such-preset"])
    assert r.exit_code == 2 and "no-such-preset" in r.output
