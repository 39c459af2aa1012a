"""sitl_ctl.link.px4 without a PX4: custom-mode encoding, the offboard-loss report, and the
neutral setpoint (finite whatever it is given). The protocol itself is flown against a real
PX4 in tests/test_px4_sitl.py."""
from __future__ import annotations

import math

import pytest

from sitl_ctl.link import px4
from sitl_ctl.link.connection import mavlink


def test_custom_modes_round_trip_and_names():
    assert px4.custom_mode("OFFBOARD") == 6 << 16
    assert px4.custom_mode("AUTO", "LOITER") == (4 << 16) | (3 << 24)
    assert px4.split_mode(px4.custom_mode("AUTO", "RTL")) == (4, 5)
    assert px4.mode_name(px4.custom_mode("AUTO", "LOITER")) == "LOITER"
    assert px4.mode_name(px4.custom_mode("POSCTL")) == "POSCTL"
    assert px4.mode_name(9 << 16) == "MAIN(9)" and px4.mode_name((4 << 16) | (77 << 24)) == "AUTO(77)"
    with pytest.raises(KeyError):
        px4.custom_mode("LOITER")  # a sub mode of AUTO, not a main mode


def test_offboard_report_says_what_px4_will_do():
    r = px4.offboard_report({"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 5})
    assert r.loss_timeout_s == 1.0 and r.loss_action == 5 and "after 1 s" in r.text and "Hold (LOITER)" in r.text
    assert "needs a pilot's sticks" in px4.offboard_report({"COM_OF_LOSS_T": 0.5, "COM_OBL_RC_ACT": 0}).text
    assert "unreadable" in px4.offboard_report({}).text


@pytest.mark.parametrize("yaw, thrust", [(0.3, 0.5), (math.nan, math.nan), (math.inf, 2.0), (-7.0, -1.0)])
def test_neutral_setpoint_is_level_finite_and_bounded(yaw, thrust):
    m = px4.neutral_setpoint(2, 1, yaw, thrust)
    assert m.type_mask == 7  # body rates ignored: attitude + thrust
    assert all(math.isfinite(v) for v in (*m.q, m.thrust)) and 0.0 <= m.thrust <= 1.0
    assert abs(sum(v * v for v in m.q) - 1.0) < 1e-9 and m.q[1] == m.q[2] == 0.0  # level
    m.pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=191))  # a valid frame on the wire
