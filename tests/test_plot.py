"""sitl_ctl.plot: the figure set from RunLog arrays, skipping what a log lacks."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl import frames
from sitl_ctl.cli import main
from sitl_ctl.plot import _euler_from_q, plot_run, run_title
from sitl_ctl.runlog import RunLog

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
META = {"name": "unit", "controller": "two-step", "preset": "two-step-sim", "trajectory": "circle",
        "gains": {"K1": 1.0, "K2": 8.0}}


def _full_log(n: int = 150, seed: int = 0) -> RunLog:
    rng = np.random.default_rng(seed)
    log = RunLog(META)
    for k in range(n):
        t = 0.01 * k
        p_d = np.array([np.cos(t), np.sin(t), -1.0])
        q = frames.euler_to_q(0.1 * np.sin(t), 0.05, 0.2)
        log.append({
            "t_s": t, "p_d": p_d, "true_p_ned_m": p_d + 0.05, "p_ned_m": p_d + rng.normal(0, 0.01, 3),
            "v_d": np.zeros(3), "v_ned_m_s": rng.normal(0, 0.1, 3), "a_d": np.zeros(3),
            "mu_d_m_s2": np.zeros(3), "q": q, "q_d": q, "omega_rad_s": np.zeros(3),
            "omega_cmd_rad_s": np.zeros(3), "thrust_n": 5.16, "torque_nm": np.zeros(3),
            "pwm_us": np.full(4, 1290.0), "saturated": float(k < 10),
            "ctl.I_hat": np.array([6.47e-3, 6.47e-3, 12.75e-3]), "ctl.delta_hat": np.zeros(3),
            "ctl.rho_hat": rng.normal(0, 1, 27), "ctl.V": np.exp(-t),
            "loop.period_s": 0.01, "loop.jitter_s": 1e-4, "est.gyro_bias_rad_s": np.zeros(3),
        })
    return log


def test_missing_keys_skip_their_figures(tmp_path):
    log = RunLog()
    for k in range(50):
        log.append({"t_s": 0.01 * k, "p_d": np.zeros(3), "p_ned_m": np.full(3, 0.1)})
    names = {p.name for p in plot_run(log.arrays(), {}, tmp_path)}
    assert names == {"tracking.png", "tracking_error.png", "positions.png"}


def test_all_nan_key_counts_as_missing(tmp_path):
    log = RunLog()
    for k in range(20):
        log.append({"t_s": 0.01 * k, "p_ned_m": np.zeros(3), "ctl.I_hat": np.full(3, np.nan)})
    names = {p.name for p in plot_run(log.arrays(), {}, tmp_path)}
    assert names == {"positions.png"}


def test_replay_keys_give_attitude_comparison_and_recorded_commands(tmp_path):
    log = RunLog()
    for k in range(40):
        q = frames.euler_to_q(0.1, 0.0, 0.01 * k)
        log.append({"t_s": 0.01 * k, "q": q, "ap.q": q, "omega_cmd_rad_s": np.ones(3),
                    "rec.omega_cmd_rad_s": np.ones(3)})
    names = {p.name for p in plot_run(log.arrays(), {}, tmp_path)}
    assert {"attitude_compare.png", "commands.png", "euler.png"} <= names


def test_empty_log_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="empty"):
        plot_run({"t_s": np.zeros(0)}, {}, tmp_path)
    with pytest.raises(ValueError, match="empty"):
        plot_run({}, {}, tmp_path)


def test_vectorised_euler_equals_frames_q_to_euler():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ours = _euler_from_q(q)
    for i in range(len(q)):
        np.testing.assert_allclose(ours[i], frames.q_to_euler(q[i]), atol=1e-12)


def test_title_names_controller_gains_and_trajectory():
    title = run_title(META)
    assert "unit" in title and "two-step" in title and "K2=8" in title and "circle" in title


def test_cli_plots_a_saved_full_log_as_every_figure(tmp_path):
    """`sitl-ctl plot` of a saved log with every key: each figure, a real PNG, in --out."""
    path = _full_log(60).save(tmp_path / "run.npz")
    res = CliRunner().invoke(main, ["plot", str(path), "--out", str(tmp_path / "figs")])
    assert res.exit_code == 0, res.output
    written = [Path(p) for p in res.output.split()]
    assert {p.name for p in written} >= {
        "tracking.png", "tracking_error.png", "positions.png", "velocities.png", "accelerations.png",
        "euler.png", "angular_velocities.png", "commands.png", "adaptive.png", "nn_weights.png",
        "lyapunov.png", "estimator.png", "loop_timing.png"}
    for p in written:
        p = tmp_path / "figs" / p.name
        assert p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 10_000


def test_cli_bad_inputs_are_clear_errors(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    res = CliRunner().invoke(main, ["plot", str(junk)])
    assert res.exit_code != 0 and "cannot read run log" in res.output
    assert not isinstance(res.exception, Exception) or isinstance(res.exception, SystemExit)

    empty = RunLog().save(tmp_path / "empty.npz")
    res = CliRunner().invoke(main, ["plot", str(empty)])
    assert res.exit_code != 0 and "empty" in res.output
    assert isinstance(res.exception, SystemExit)


def test_fly_log_keys_give_period_from_stamps_and_command_figure(tmp_path):
    """Session logs: loop.* clock readings become a period panel (not a flat 1e12 line), and
    the output mode's cmd.* get their own figure; nested meta still names the run."""
    log = RunLog({"kind": "fly", "pipeline": {"controller": "four-step", "trajectory": "circle", "gains": None}})
    for k in range(100):
        rc = [1500.0 + k, 1500.0, 65535.0, 1480.0] + [65535.0] * 14
        log.append({"t_s": 0.01 * k, "loop.tick_wall_s": 1.7e9 + 0.01 * k, "loop.deadline_s": 5000.0 + 0.01 * k,
                    "loop.jitter_s": 1e-4 if k else 1.5, "cmd.roll_rad": 0.01 * k, "cmd.rc_us": np.array(rc)})
    names = {p.name for p in plot_run(log.arrays(), log.meta, tmp_path)}
    assert {"loop_timing.png", "stick_commands.png"} <= names
    assert "four-step" in run_title(log.meta) and "circle" in run_title(log.meta)
