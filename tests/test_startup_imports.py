"""What a short replay imports and how the interpreted kernels read their records.

A whole ``sitl-ctl replay`` of a short log is mostly imports and interpreted kernels: the
replay path must not pull in what it never uses, and the record views that make the
interpreted kernels cheap must read and write exactly what np.record would.
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

# Modules a replay of a two-step session never needs (asyncio: the live loop's waits;
# importlib.resources: the packaged data is read from the folder; the other controllers).
NOT_FOR_A_REPLAY = ("numba", "asyncio", "importlib.resources", "sitl_ctl.control.four_step",
                    "sitl_ctl.control.cascade", "sitl_ctl.control.se3")


def test_the_replay_path_imports_only_what_it_uses():
    code = ("import sys\n"
            "from sitl_ctl import _jit\n"
            "_jit.choose(False)\n"
            "import sitl_ctl.cli, sitl_ctl.replay.cli, sitl_ctl.replay.engine, sitl_ctl.runtime.pipeline\n"
            "from sitl_ctl.runtime.loop import check_rate\n"
            "from sitl_ctl.control.registry import build_controller\n"
            "from sitl_ctl.model.params import load_vehicle\n"
            "check_rate(100.0)\n"
            "ctl = build_controller('two-step', load_vehicle())\n"
            "assert type(ctl).__name__ == 'TwoStepController'\n"
            f"print([m for m in {NOT_FOR_A_REPLAY!r} if m in sys.modules])\n")
    env = {k: v for k, v in os.environ.items() if k != "SITL_CTL_NO_JIT"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]", r.stdout


def test_packaged_presets_are_found_and_read():
    from sitl_ctl.control.registry import load_preset, packaged_presets

    names = packaged_presets()
    assert "2step-sampled" in names
    kind, gains, _ = load_preset("2step-sampled")
    assert kind.value == "two-step" and gains


_DT = np.dtype([("a", "f8"), ("v", "f8", 3), ("n", "i8"), ("flag", "?")])


def test_record_view_reads_what_np_record_reads_and_writes_the_storage():
    from sitl_ctl.control.common import _record_view

    arr = np.zeros(1, dtype=np.dtype((np.record, _DT)))
    arr[0]["a"], arr[0]["v"], arr[0]["n"], arr[0]["flag"] = 1.5, (1.0, 2.0, 3.0), 4, True
    rec, view = arr[0], _record_view(arr)
    for name in _DT.names:  # the same values, of the same types
        a, b = getattr(rec, name), getattr(view, name)
        assert type(a) is type(b), name
        assert np.array_equal(a, b), name
    view.a, view.n, view.flag = -2.25, 9, False
    view.v[2] = 7.0  # an element of a sub-array field, as the kernels write it
    assert (arr[0]["a"], arr[0]["n"], bool(arr[0]["flag"]), arr[0]["v"][2]) == (-2.25, 9, False, 7.0)
    arr["a"][0], arr["v"][0, 0] = 3.0, 5.0  # written behind the view's back: never stale
    assert view.a == 3.0 and view.v[0] == 5.0


def test_record_view_refuses_a_field_the_record_lacks():
    from sitl_ctl.control.common import _record_view

    with pytest.raises(AttributeError, match="no field 'nope'"):
        _record_view(np.zeros(1, dtype=_DT)).nope
