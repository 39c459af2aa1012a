"""sitl-ctl bench --quick runs and writes every section; figures are never asserted on."""
from __future__ import annotations

import json

import pytest

from click.testing import CliRunner

from sitl_ctl.bench import check_goals, format_table
from sitl_ctl.cli import main

SECTIONS = ("machine", "controllers", "estimator", "tick", "sim", "replay", "loop", "goals")


@pytest.mark.slow
def test_quick_bench_runs_and_writes_the_json(tmp_path):
    out = tmp_path / "bench.json"
    r = CliRunner().invoke(main, ["bench", "--quick", "--loop-seconds", "1", "--json", str(out)])
    assert r.exit_code == 0, r.output
    assert "goal" in r.output and "machine:" in r.output
    data = json.loads(out.read_text())
    for key in SECTIONS:
        assert key in data, key
    for key in ("cpu", "cores", "python", "numpy", "numba"):
        assert key in data["machine"]
    for goal in ("two-step", "four-step", "cascade", "se3", "estimator", "sim", "replay_rt", "replay_ratio", "loop_rate",
                 "loop_jitter", "loop_overruns"):
        assert set(data["goals"][goal]) == {"value", "goal", "met"}
    # every section either measured something or says why not
    for key in ("tick", "sim", "replay", "loop"):
        sec = data[key]
        assert sec.get("available") is True or "reason" in sec
    rp = data["replay"]
    if rp.get("available"):
        for key in ("msgs_per_s", "pymavlink_msgs_per_s", "ratio_to_pymavlink", "realtime_factor"):
            assert key in rp


def test_missing_pieces_are_reported_not_raised():
    r = {"machine": {"cpu": "x", "cores": 1, "python": "3", "numpy": "2"},
         "controllers": {"available": False, "reason": "ImportError: nothing here"},
         "estimator": {"available": False, "reason": "ImportError"}, "tick": {"available": False, "reason": "?"},
         "sim": {"available": False, "reason": "?"}, "replay": {"available": False, "reason": "?"},
         "loop": {"available": False, "reason": "?"}}
    r["goals"] = check_goals(r)
    assert all(g["met"] is None for g in r["goals"].values())
    text = format_table(r)
    assert "not available" in text and "not measured" in text


@pytest.mark.slow
def test_only_runs_the_sections_asked_for(tmp_path):
    out = tmp_path / "bench.json"
    r = CliRunner().invoke(main, ["bench", "--only", "replay_sitl", "--json", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert "replay_sitl" in data and "tick" not in data and "loop" not in data
    rs = data["replay_sitl"]
    assert rs["ticks"] > 6000 and rs["realtime_factor"] > 0 and data["goals"]["replay_sitl"]["value"] > 0
    assert data["goals"]["tick"]["met"] is None  # not measured in this run
    assert "ArduCopter SITL tlog" in r.output


def test_only_refuses_unknown_sections_before_any_work():
    r = CliRunner().invoke(main, ["bench", "--only", "tick,nonsense"])
    assert r.exit_code == 2 and "nonsense" in r.output and "replay_sitl" in r.output
