"""The controllers' outputs are bit-identical to the recorded fingerprint (control_fingerprint.py).

The fingerprint was written by the code before the kernels got named interfaces; refactors of
how the kernels are called must not change a bit. Exact float equality holds on the machine
and library versions that wrote it; the kernels interpreted give the same bits
(tests/test_jit_modes.py), but this file checks the compiled ones, so it runs with the JIT on.
"""
import numpy as np
import pytest

import control_fingerprint as fp
from sitl_ctl._jit import JIT_ENABLED

pytestmark = pytest.mark.skipif(not JIT_ENABLED, reason="bit patterns are those of the compiled kernels")


@pytest.fixture(scope="module")
def recorded():
    return fp.load()


@pytest.fixture(scope="module")
def today():
    return fp.cases()


def test_every_recorded_case_is_still_produced(recorded, today):
    assert set(recorded) <= set(today)
    for case, rec in recorded.items():
        missing = set(rec) - set(today[case])
        assert not missing, f"{case}: no longer produces {sorted(missing)}"


def test_outputs_are_bit_identical(recorded, today):
    bad = []
    for case, rec in recorded.items():
        for key, (sha, head, n) in rec.items():
            v = today[case].get(key)
            if v is None:
                continue  # reported by the test above
            if v.size != n or fp.digest(v) != sha:
                diff = "" if v.size != n else f", first values differ by {np.max(np.abs(v[:fp.HEAD] - head)):.3g}"
                bad.append(f"{case} :: {key} (n {v.size} vs {n}{diff})")
    assert not bad, "changed:\n" + "\n".join(bad[:40])


def test_the_fingerprint_can_fail(today):
    """A one-ulp change of one value changes its digest (the comparison is not vacuous)."""
    v = today["law|two-step|2step-sampled|thesis|exact|adapt=True"]["torque_nm"].copy()
    sha = fp.digest(v)
    v[3] = np.nextafter(v[3], np.inf)
    assert fp.digest(v) != sha
