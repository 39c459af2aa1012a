"""`sitl-ctl fly` as a script or CI sees it: exit codes by how the flight ended, logs never
overwritten, bad output paths refused before anything starts, SIGHUP handled like SIGTERM."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl.cli import main
from sitl_ctl.runtime.session import EXIT_CODES, EXIT_FAILSAFE, EXIT_INTERRUPTED, EXIT_NOT_STARTED, EndReason

pytestmark = pytest.mark.integration


def test_every_end_reason_has_one_documented_code():
    assert set(EXIT_CODES) == set(EndReason)
    assert {r for r, c in EXIT_CODES.items() if c == 0} == {EndReason.DURATION, EndReason.SWITCH}
    help_text = CliRunner().invoke(main, ["fly", "--help"]).output
    for code in (0, 2, EXIT_NOT_STARTED, EXIT_FAILSAFE, EXIT_INTERRUPTED):
        assert f"{code} " in help_text


def test_failsafe_exit_code_and_no_overwrite(tmp_path):
    log = tmp_path / "log"
    r = CliRunner().invoke(main, ["fly", "--duration", "3", "--max-error", "0.002", "--log-dir", str(log)])
    assert r.exit_code == EXIT_FAILSAFE, r.output
    assert "ended: tracking_error" in r.output
    before = {p.name: p.stat().st_mtime_ns for p in log.iterdir()}
    assert {"flight.tlog", "controller.npz", "session.json"} <= set(before)
    # a second flight into the same folder is refused before anything starts
    again = CliRunner().invoke(main, ["fly", "--duration", "1", "--log-dir", str(log)])
    assert again.exit_code == 2 and "already holds a flight" in again.output and "--overwrite" in again.output
    assert {p.name: p.stat().st_mtime_ns for p in log.iterdir()} == before
    ok = CliRunner().invoke(main, ["fly", "--duration", "1", "--log-dir", str(log), "--overwrite"])
    assert ok.exit_code == 0, ok.output
    assert json.loads((log / "session.json").read_text())["end_reason"] == "duration"


def test_default_log_dirs_are_unique_within_a_second(tmp_path, monkeypatch):
    from sitl_ctl.runtime.fly import default_log_dir as _default_log_dir
    from sitl_ctl.runtime.session import claim_log_dir

    monkeypatch.chdir(tmp_path)
    first = claim_log_dir(_default_log_dir())
    (first / "flight.tlog").write_bytes(b"")
    second = _default_log_dir()
    assert second != first and second.name.startswith(first.name)


@pytest.mark.parametrize("args, says", [
    (["--json", "{f}/fly.json"], "--json: cannot write"),
    (["--json", "."], "is a directory"),  # click's own check (dir_okay=False)
    (["--log-dir", "{f}/log"], "--log-dir: cannot write"),
    (["--log-dir", "{f}"], "is a file"),  # click's own check (file_okay=False)
])
def test_unwritable_outputs_are_refused_before_the_flight(tmp_path, args, says):
    (tmp_path / "file").write_text("")  # a path under a file cannot be made, even by root
    args = [a.format(f=tmp_path / "file") for a in args]
    r = CliRunner().invoke(main, ["fly", "--duration", "1", *args])
    assert r.exit_code == 2 and says in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("cmd", [["simulate", "--duration", "1"], ["replay", "{tmp}/x.tlog"], ["compare", "--duration", "1"],
                                 ["bench", "--quick"]])
def test_a_bad_json_path_is_refused_before_any_work(tmp_path, cmd):
    (tmp_path / "x.tlog").write_bytes(b"")
    (tmp_path / "file").write_text("")
    cmd = [c.format(tmp=tmp_path) for c in cmd]
    r = CliRunner().invoke(main, [*cmd, "--json", str(tmp_path / "file" / "under-a-file.json")])
    assert r.exit_code == 2 and "--json" in r.output and "Traceback" not in r.output


@pytest.mark.slow
def test_json_dash_means_stdout_and_stdout_only(tmp_path):
    r = subprocess.run([sys.executable, "-c", "from sitl_ctl.cli import main; main()", "simulate", "--duration", "1",
                        "--json", "-"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["duration_s"] == 1.0  # nothing but the JSON on stdout
    assert "sitl-ctl simulate:" in r.stderr


def test_compare_refuses_nan(tmp_path):
    r = CliRunner().invoke(main, ["compare", "--duration", "nan"])
    assert r.exit_code == 2 and "finite" in r.output


def _fly_until_engaged(tmp_path, *args):
    proc = subprocess.Popen([sys.executable, "-c", "from sitl_ctl.cli import main; main()", "fly", "--log-dir", "log",
                             *args], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    for line in proc.stderr:  # the status line starts once engaged
        if line.startswith("t ") or time.monotonic() > deadline:
            break
    return proc


@pytest.mark.slow
def test_sighup_releases_and_keeps_the_logs(tmp_path):
    proc = _fly_until_engaged(tmp_path, "--duration", "60")
    try:
        proc.send_signal(signal.SIGHUP)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == EXIT_INTERRUPTED, out + err
    assert "ended: sighup" in out
    s = json.loads((tmp_path / "log" / "session.json").read_text())
    assert s["end_reason"] == "sighup"
    from sitl_ctl import runlog

    arrays, meta = runlog.load(tmp_path / "log" / "controller.npz")
    assert len(arrays["t_s"]) > 0 and meta["end_reason"] == "sighup"


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8, bytes(4096),
                                     np.random.default_rng(3).bytes(8192)])
def test_replay_refuses_a_file_with_no_mavlink_frame(tmp_path, content):
    p = tmp_path / "not-a.tlog"
    p.write_bytes(content)
    r = CliRunner().invoke(main, ["replay", str(p)])
    assert r.exit_code == 1 and "no MAVLink frame" in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("args, says", [
    (["simulate", "--duration", "1e8"], "--duration"),
    (["simulate", "--gains", "{tmp}"], "is a folder, not a TOML file"),
    (["inertia", "--mass", "0.5", "--arm", "0.1", "--csv", "{tmp}/bin.csv"], "not a text CSV"),
])
def test_wrong_kinds_of_input_are_one_line_errors(tmp_path, args, says):
    (tmp_path / "bin.csv").write_bytes(np.random.default_rng(4).bytes(2048))
    r = CliRunner().invoke(main, [a.format(tmp=tmp_path) for a in args])
    assert r.exit_code != 0 and says in r.output and "Traceback" not in r.output, r.output


@pytest.mark.slow
def test_sigkill_leaves_the_configuration_and_all_but_the_last_second(tmp_path):
    from sitl_ctl import runlog

    proc = _fly_until_engaged(tmp_path, "--duration", "60")
    try:
        time.sleep(3.0)
        proc.kill()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    log = tmp_path / "log"
    s = json.loads((log / "session.json").read_text())
    assert s["end_reason"] is None and "did not finish" in s["detail"] and s["pipeline"]["controller"] == "two-step"
    assert not (log / "controller.npz").exists() and (log / "controller.npz.partial").exists()
    arrays, meta = runlog.load(log / "controller.npz")  # read from the checkpoints
    assert meta["partial"] and meta["kind"] == "fly" and len(arrays["t_s"]) >= 100
    assert np.all(np.diff(arrays["t_s"]) > 0)
    r = CliRunner().invoke(main, ["fly", "--log-dir", str(log), "--duration", "1"])
    assert r.exit_code == 2 and "already holds a flight" in r.output  # the remains are not overwritten


@pytest.mark.slow
def test_a_stalled_loop_disengages(tmp_path):
    proc = _fly_until_engaged(tmp_path, "--duration", "60", "--no-lockstep")
    try:
        time.sleep(1.0)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        proc.send_signal(signal.SIGCONT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == EXIT_FAILSAFE, out + err
    assert "ended: stalled (our loop stalled for" in out
