"""The ArduCopter stand-in flies without its MAVLink endpoint; the endpoint adds only the link side."""
from __future__ import annotations

import pytest

from sitl_ctl.sim import vehicle
from sitl_ctl.sim.arducopter_standin import ALT_HOLD, GUIDED_NOGPS, STABILIZE, ArduCopterStandin
from sitl_ctl.sim.vehicle_config import VehicleConfig
from sitl_ctl.sim.vehicle_endpoint import VehicleSim


def test_standin_alone_holds_altitude_and_takes_plain_calls():
    s = ArduCopterStandin(VehicleConfig(sensor_noise=False, start_mode="ALT_HOLD"))
    assert not hasattr(s, "handle") and not hasattr(s, "take_outbox")  # no MAVLink in it
    assert s.mode == ALT_HOLD and s.armed
    for _ in range(500):  # 0.5 s at 1 kHz, sticks centred: hold
        s.step(0.001)
    assert -s.plant.x[2] == pytest.approx(10.0, abs=0.05)
    assert s.set_mode(GUIDED_NOGPS) and s.mode_name == "GUIDED_NOGPS"
    assert not s.set_mode(4)  # GUIDED (with GPS) is not flown here
    s.override_rc([1600] + [65535] * 7 + [0, 65534] + [0] * 6)
    assert s.rc_override[:2] == [1600, 0] and s.override_active(1) and not s.override_active(2)
    s.set_armed(False)
    s.step(0.001)
    assert s.pwm_out == [1000.0] * 4


def test_public_module_reexports_the_role_modules():
    assert vehicle.VehicleSim is VehicleSim and issubclass(VehicleSim, ArduCopterStandin)
    assert vehicle.SUPPORTED_MODES == {"STABILIZE": STABILIZE, "ALT_HOLD": ALT_HOLD, "GUIDED_NOGPS": GUIDED_NOGPS}
    for name in vehicle.__all__:
        assert getattr(vehicle, name) is not None
