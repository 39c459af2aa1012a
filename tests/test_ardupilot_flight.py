"""The pure parts of link/ardupilot_flight.py (the protocol itself is flown against the
real ArduCopter SITL in test_sitl_arducopter.py)."""
import asyncio
import math

import pytest

from sitl_ctl.link import ardupilot_flight as af
from sitl_ctl.link.connection import mavlink


def test_ekf_ready_needs_an_absolute_position_not_a_held_one():
    # ArduCopter SITL before its EKF uses the GPS: attitude, velocities, vertical position,
    # and "constant position mode" (0xa7); once it does, POS_HORIZ_ABS is set and CONST_POS clear.
    booting = 0xA7
    assert not af.ekf_position_ok(booting)
    flying = (booting & ~mavlink.EKF_CONST_POS_MODE) | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_HORIZ_REL
    assert af.ekf_position_ok(flying)
    assert not af.ekf_position_ok(flying | mavlink.EKF_CONST_POS_MODE)
    assert not af.ekf_position_ok(flying & ~mavlink.EKF_ATTITUDE)


def test_throttle_hold_band_is_inside_althold_dead_band():
    lo, hi = af.throttle_hold_band_us(1000.0, 2000.0, 100.0)  # RC3 1000..2000, THR_DZ 100
    assert (lo, hi) == pytest.approx((1410.0, 1590.0))
    assert lo <= 1500.0 <= hi  # mid stick holds
    lo, hi = af.throttle_hold_band_us(1100.0, 1900.0, 0.0)  # no dead band: only mid itself
    assert lo == hi == 1500.0


@pytest.mark.parametrize("alt", [0.0, -1.0, math.nan, math.inf])
def test_takeoff_altitude_must_be_positive_and_finite(alt):
    with pytest.raises(ValueError, match="takeoff altitude"):
        asyncio.run(af.takeoff(None, alt))
