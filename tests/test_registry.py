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


def test_four_step_rates_preset_is_4step_sampled_with_a_slower_yaw_gain():
    """fly's default for four-step in rates: the same gains as the controller's default,
    except K3's yaw entry (the autopilot's yaw rate loop is slow: 4step-rates.toml)."""
    import sitl_ctl.control.four_step  # noqa: F401  (registers its DEFAULT_PRESET)
    from sitl_ctl.control.registry import DEFAULT_PRESET, ControllerKind, load_preset, output_preset

    assert output_preset("four-step", "rates") == "4step-rates"
    assert output_preset("four-step", "angles") is None and output_preset("two-step", "rates") is None
    kind, rates, _ = load_preset("4step-rates")
    _, base, _ = load_preset(DEFAULT_PRESET[ControllerKind.FOUR_STEP])
    assert kind is ControllerKind.FOUR_STEP
    assert {k for k in base if base[k] != rates.get(k)} == {"K3"} and set(rates) == set(base)
    assert rates["K3"][:2] == base["K3"][:2] and rates["K3"][2] < base["K3"][2]
