"""The kernels compiled and interpreted: the same bits, and the choice made before import.

``sitl_ctl._jit.choose`` lets a short job (``replay --jit auto`` on a small log) skip loading
numba; that is only sound because the interpreted kernels give the compiled kernels' bits.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, **env) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k != "SITL_CTL_NO_JIT"}
    e.update(env)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests"), e.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, timeout=900)


def test_no_kernel_record_field_is_shadowed_by_a_scalar_attribute():
    """FieldRecord reads fields before np.void's own attributes: a field named like one of
    those would read differently from np.record."""
    import sitl_ctl.control.cascade  # noqa: F401 - each controller defines its records
    import sitl_ctl.control.four_step  # noqa: F401
    import sitl_ctl.control.se3  # noqa: F401
    import sitl_ctl.control.two_step  # noqa: F401
    from sitl_ctl.control.common import RECORD_DTYPES

    assert len(RECORD_DTYPES) >= 10
    attrs = set(dir(np.void)) | set(dir(np.record))
    clash = sorted({n for dt in RECORD_DTYPES for n in dt.names if n in attrs})
    assert not clash, clash


def test_the_choice_is_made_before_the_kernels_and_interpreted_never_imports_numba():
    r = _python("import sys; from sitl_ctl import _jit; assert _jit.choose(False) is False\n"
                "import sitl_ctl.control.two_step, sitl_ctl.replay.engine\n"
                "assert 'numba' not in sys.modules\n"
                "assert sitl_ctl.control.two_step.two_step_kernel.__class__.__name__ == 'function'\n"
                "print('later:', _jit.choose(True))\n")  # too late: the process keeps what it has
    assert r.returncode == 0, r.stderr
    assert "later: False" in r.stdout


def test_no_jit_in_the_environment_wins():
    r = _python("from sitl_ctl import _jit; print(_jit.choose(True))", SITL_CTL_NO_JIT="1")
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr


@pytest.mark.slow
def test_interpreted_kernels_give_the_recorded_fingerprint_bit_for_bit():
    """Every controller case of tests/control_fingerprint.py, interpreted, against the
    fingerprint the compiled kernels wrote (test_control_fingerprint.py checks them compiled)."""
    r = _python("import control_fingerprint as fp\n"
                "rec, today = fp.load(), fp.cases()\n"
                "n = bad = 0\n"
                "for case, entries in rec.items():\n"
                "    for key, (sha, head, m) in entries.items():\n"
                "        v = today[case][key]; n += 1\n"
                "        bad += v.size != m or fp.digest(v) != sha\n"
                "print(n, bad)", SITL_CTL_NO_JIT="1")
    assert r.returncode == 0, r.stderr[-2000:]
    n, bad = map(int, r.stdout.split())
    assert n > 500 and bad == 0, f"{bad} of {n} entries differ interpreted"


@pytest.mark.slow
def test_replay_compiled_and_interpreted_write_the_same_run_log(tmp_path):
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(duration_s=2.0, log_dir=tmp_path / "fly", trajectory="circle")
    tlog = d["tlog"]
    out = {}
    for mode in ("on", "off"):
        npz, js = tmp_path / f"{mode}.npz", tmp_path / f"{mode}.json"
        r = subprocess.run([sys.executable, "-m", "sitl_ctl.cli", "replay", "--jit", mode, "--save", str(npz),
                            "--json", str(js), str(tlog)], capture_output=True, text=True, timeout=900,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert r.returncode == 0, r.stderr[-2000:]
        out[mode] = (dict(np.load(npz, allow_pickle=False)), json.loads(js.read_text()))
    (a_on, j_on), (a_off, j_off) = out["on"], out["off"]
    assert j_on["kernels"] == "compiled" and j_off["kernels"] == "interpreted"
    assert j_on["commands"] > 150 and j_on["commands_equal"] == j_on["recorded_commands"] == j_off["commands_equal"]
    assert set(a_on) == set(a_off)
    differ = [k for k in a_on if a_on[k].dtype.kind == "f" and not np.array_equal(a_on[k], a_off[k], equal_nan=True)]
    assert not differ, differ
