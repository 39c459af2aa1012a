"""The records' quick ``__init__`` behaves as the dataclass's own: fields in order, keywords,
defaults and default factories, frozen afterwards, ``replace`` and equality unchanged."""
import dataclasses

import numpy as np
import pytest

from sitl_ctl import records
from sitl_ctl.records import ControlOutput, ReferenceSample, VehicleState

RECORD_CLASSES = [c for c in vars(records).values()
                  if isinstance(c, type) and dataclasses.is_dataclass(c) and c.__module__ == records.__name__]


def test_every_record_class_has_the_quick_init():
    assert len(RECORD_CLASSES) >= 9
    for cls in RECORD_CLASSES:
        assert cls.__init__.__qualname__ == f"{cls.__qualname__}.__init__"
        assert cls.__dataclass_params__.frozen


@pytest.mark.parametrize("cls", RECORD_CLASSES, ids=lambda c: c.__name__)
def test_quick_init_equals_the_dataclass_init(cls):
    """Each class rebuilt by ``dataclass`` alone (the generated __init__) and ours give
    the same fields from the same positional and keyword arguments."""
    plain = dataclasses.make_dataclass(cls.__name__, [(f.name, f.type, f) for f in dataclasses.fields(cls)],
                                       frozen=True)
    args = [np.arange(3.0) + i if "float" not in str(f.type) else float(i)
            for i, f in enumerate(dataclasses.fields(cls))
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    ours, theirs = cls(*args), plain(*args)
    for f in dataclasses.fields(cls):
        a, b = getattr(ours, f.name), getattr(theirs, f.name)
        assert type(a) is type(b) and np.array_equal(np.asarray(a, dtype=object), np.asarray(b, dtype=object)), f.name
    names = [f.name for f in dataclasses.fields(cls)][:len(args)]
    kw = cls(**dict(zip(names, args)))
    assert all(getattr(kw, n) is a for n, a in zip(names, args))
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(ours, names[0], 1.0)
    with pytest.raises(TypeError):
        cls(*args, *([0.0] * (len(dataclasses.fields(cls)) + 1)))  # too many arguments


def test_defaults_and_fresh_default_factories():
    a, q = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    s1, s2 = VehicleState(0.0, a, a, q, a), VehicleState(0.0, a, a, q, a)
    assert s1.ages_s == {} and s1.ages_s is not s2.ages_s
    o = ControlOutput(0.0, 1.0, a, q, a, a)
    assert o.internals == {}
    r = ReferenceSample(1.0, a, a, a, a, a)
    assert (r.yaw_rad, r.yaw_rate_rad_s, r.yaw_acc_rad_s2) == (0.0, 0.0, 0.0)
    r2 = dataclasses.replace(r, yaw_rad=0.5)
    assert r2.yaw_rad == 0.5 and r2.p is a and r.yaw_rad == 0.0
    with pytest.raises(TypeError):
        ReferenceSample(1.0, a, a)  # missing arguments
