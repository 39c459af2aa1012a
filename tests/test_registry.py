"""The registry's named choices: ControllerOptions checks them once, against their Enums."""
import json
from dataclasses import asdict

import pytest

from sitl_ctl.control.registry import ControllerOptions, Derivatives, LoopMode, YawMode, choices
from sitl_ctl.params import ParamError


@pytest.mark.parametrize("field, bad, says", [
    ("yaw_mode", "heading", "yaw_mode must be one of thesis, setpoint, got 'heading'"),
    ("mode", "discrete", "mode must be one of sampled, continuous, got 'discrete'"),
    ("derivatives", "magic", "derivatives must be one of exact, filtered, got 'magic'"),
    ("yaw_mode", None, "yaw_mode must be one of"),
])
def test_bad_option_names_the_field_and_the_choices(field, bad, says):
    with pytest.raises(ParamError) as e:
        ControllerOptions(**{field: bad})
    assert says in str(e.value)


def test_options_take_enum_members_and_keep_plain_strings():
    o = ControllerOptions(yaw_mode=YawMode.SETPOINT, mode="continuous", derivatives=Derivatives.FILTERED)
    assert (o.yaw_mode, o.mode, o.derivatives) == ("setpoint", "continuous", "filtered")
    assert type(o.yaw_mode) is str and type(o.derivatives) is str
    assert json.loads(json.dumps(asdict(o)))["yaw_mode"] == "setpoint"
    assert choices(LoopMode) == ("sampled", "continuous")
