"""``--altitude pilot|hold|auto`` (sitl_ctl.control.altitude).

Kernels: ArduCopter's stick -> climb-rate map, the bounds on every thrust that leaves the
module (bad input included). On the embedded vehicle (lockstep, real MAVLink): rates and
motors with hold and auto keep the altitude, auto follows an altitude step of the
trajectory, and a wrong hover thrust read from the vehicle is learned.
"""
from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from sitl_ctl import runlog
from sitl_ctl.control import altitude as A


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    from _wall_limit import wall_limit

    with wall_limit(120):
        yield


# -- kernels -----------------------------------------------------------------------------


def test_climb_rate_is_arducopters_get_pilot_desired_climb_rate():
    up, dn, dz, mid = 2.5, 1.5, 100.0, 500.0
    assert A.pilot_climb_rate(500.0, mid, dz, up, dn) == 0.0
    assert A.pilot_climb_rate(599.0, mid, dz, up, dn) == 0.0 == A.pilot_climb_rate(401.0, mid, dz, up, dn)
    assert A.pilot_climb_rate(1000.0, mid, dz, up, dn) == pytest.approx(up)
    assert A.pilot_climb_rate(0.0, mid, dz, up, dn) == pytest.approx(-dn)
    # linear between the dead-zone edge and the end: half way up = half PILOT_SPEED_UP
    assert A.pilot_climb_rate(800.0, mid, dz, up, dn) == pytest.approx(up / 2)
    assert A.pilot_climb_rate(200.0, mid, dz, up, dn) == pytest.approx(-dn / 2)
    assert A.pilot_climb_rate(math.nan, mid, dz, up, dn) == 0.0  # no stick: hold
    assert A.pilot_climb_rate(5000.0, mid, dz, up, dn) == pytest.approx(up)  # clamped like control_in


def test_embedded_vehicle_alt_hold_uses_the_same_climb_map():
    from sitl_ctl.sim.vehicle import VehicleConfig, VehicleSim

    sim = VehicleSim(VehicleConfig(start_mode="ALT_HOLD"))
    for pwm in (1000, 1300, 1450, 1500, 1560, 1700, 2000):
        sim.rc_override[2] = pwm
        sim._update_rc()
        want = A.pilot_climb_rate(sim._throttle_control() * 1000.0, 500.0, 100.0, 2.5, 2.5)
        assert sim._climb_from_stick() == want


def test_hold_loop_climbs_at_the_sticks_rate_and_holds_at_mid():
    loop = A.AltitudeLoop(A.AltitudeSettings(A.AltitudeMode.HOLD, hover_frac=0.4), 1.0, 9.81)
    loop.engage(10.0)
    for _ in range(100):  # full stick for 1 s, vehicle held still: the target moves up to the leash
        loop.given_thrust_n(10.0, 0.0, 1.0, 1000.0, 500.0, math.nan, math.nan, 0.01)
    assert loop.alt_t_m == pytest.approx(10.0 + 2.0)  # 2.5 m/s for 1 s, capped by the 2 m leash
    loop.engage(10.0)
    t = loop.given_thrust_n(10.0, 0.0, 1.0, 500.0, 500.0, math.nan, math.nan, 0.01)
    assert t == pytest.approx(9.81) and loop.scale(t) == pytest.approx(1.0)
    assert loop.thrust_fraction(1.0, 1.0) == pytest.approx(0.4)
    # ArduPilot boosts by 1 / cos(tilt) itself: ours is taken out, so it is applied once
    boosted = A.AltitudeLoop(A.AltitudeSettings(A.AltitudeMode.HOLD, 0.4, autopilot_boosts=True), 1.0, 9.81)
    assert boosted.thrust_fraction(1.0 / 0.8, 0.8) == pytest.approx(0.4)


BAD = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, -5.0]


@pytest.mark.parametrize("mode", ["hold", "auto"])
def test_bad_input_gives_finite_bounded_thrust(mode):
    rng = np.random.default_rng(7)
    for boosts in (False, True):
        loop = A.AltitudeLoop(A.AltitudeSettings(A.AltitudeMode(mode), 0.39, autopilot_boosts=boosts), 0.526, 9.81)
        loop.engage(float(rng.choice(BAD)))
        for _ in range(2000):
            args = [float(rng.choice(BAD)) if rng.random() < 0.5 else float(rng.normal(0, 20)) for _ in range(8)]
            args[7] = abs(args[7]) * 1e-3 if math.isfinite(args[7]) else args[7]
            t = loop.given_thrust_n(*args)
            assert (t is None) == (mode == "auto")
            t_used = float(rng.choice(BAD)) if t is None else t
            assert t is None or math.isfinite(t)
            s = loop.scale(t_used)
            assert math.isfinite(s) and A.SCALE_MIN <= s <= A.SCALE_MAX
            f = loop.thrust_fraction(s, float(rng.choice(BAD)))
            assert math.isfinite(f) and 0.0 <= f <= 1.0
            assert abs(loop.learn) <= loop.s.gains.learn_limit


def test_settings_from_params_and_bad_values():
    s = A.AltitudeSettings.from_params("hold", {"MOT_THST_HOVER": 0.39, "PILOT_SPEED_UP": 150, "PILOT_SPEED_DN": 0,
                                                "THR_DZ": 80})
    assert (s.hover_frac, s.speed_up_m_s, s.speed_dn_m_s, s.throttle_dz, s.autopilot_boosts) == (0.39, 1.5, 1.5, 80, True)
    p = A.AltitudeSettings.from_params("auto", {"MPC_THR_HOVER": 0.5}, "px4")
    assert p.hover_frac == 0.5 and not p.autopilot_boosts
    with pytest.raises(ValueError, match="hover"):
        A.AltitudeSettings(hover_frac=1.5)
    with pytest.raises(ValueError, match="hover"):
        A.AltitudeSettings(hover_frac=math.nan)
    with pytest.raises(ValueError, match="pilot altitude mode"):
        A.AltitudeLoop(A.AltitudeSettings(A.AltitudeMode.PILOT), 1.0, 9.81)
    from sitl_ctl.runtime.pipeline import PipelineConfig

    assert PipelineConfig(output="rates").altitude == "hold" and PipelineConfig().altitude == "pilot"
    with pytest.raises(ValueError, match="angles leaves the throttle"):
        PipelineConfig(output="angles", altitude="auto")
    with pytest.raises(ValueError, match="pilot, hold or auto"):
        PipelineConfig(output="rates", altitude="up")


# -- on the embedded vehicle ---------------------------------------------------------------

# Bound on |altitude - target| for hold and auto on the embedded vehicle (no wind; sensor
# noise and the autopilot's loops): 5 cm. Measured (``print`` below) well inside it.
ALT_BOUND_M = 0.05


@pytest.mark.integration
@pytest.mark.parametrize("output", ["rates", "motors"])
@pytest.mark.parametrize("altitude", ["hold", "auto"])
def test_hold_and_auto_keep_the_altitude_on_the_embedded_vehicle(tmp_path, output, altitude):
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(output=output, altitude=altitude, duration_s=4.0, trajectory="circle", log_dir=tmp_path)
    assert d["end_reason"] == "duration" and not d["diverged"], d["end_detail"]
    a, meta = runlog.load(d["controller_log"])
    alt = -a["p_ned_m"][:, 2]
    print(f"{output} {altitude}: alt0 {alt[0]:.3f}  min {alt.min():.3f}  max {alt.max():.3f}  "
          f"rmse_alt {d['rmse_altitude_m']:.4f}  max_alt_err {d['max_altitude_error_m']:.4f}  "
          f"rmse_h {d['rmse_position_m']:.4f}")
    assert meta["pipeline"]["altitude"] == altitude
    assert d["max_altitude_error_m"] < ALT_BOUND_M
    assert np.max(np.abs(alt - alt[0])) < ALT_BOUND_M
    assert np.all(np.isfinite(a["alt.thrust_scale"]))
    if output == "rates":
        assert np.all((a["cmd.thrust"] > 0.0) & (a["cmd.thrust"] < 1.0))


@pytest.mark.integration
def test_auto_tracks_the_trajectorys_altitude(tmp_path):
    """auto is full 3-D position control: a 1 m climb in the reference is flown."""
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(output="rates", altitude="auto", duration_s=5.0, trajectory="step", log_dir=tmp_path,
                trajectory_kw={"start_ned_m": [0.0, 0.0, 0.0], "end_ned_m": [0.0, 0.0, -1.0], "t_start_s": 0.5,
                               "duration_s": 2.0})
    assert d["end_reason"] == "duration", d["end_detail"]
    a, _ = runlog.load(d["controller_log"])
    alt = -a["p_ned_m"][:, 2]
    err = a["alt.target_m"] - alt
    print(f"auto step: climbed {alt[-1] - alt[0]:.3f} m  max err {np.abs(err).max():.3f}  final {err[-1]:.4f}")
    assert alt[-1] - alt[0] == pytest.approx(1.0, abs=0.05)
    assert np.abs(err).max() < 0.2


@pytest.mark.integration
def test_a_wrong_hover_thrust_is_learned(tmp_path):
    """The vehicle reports MOT_THST_HOVER 0.30 where it hovers at 0.239 (25 % too much):
    the hover correction learns it back and the altitude stays within 0.5 m, ending within
    the hold bound."""
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import Session, SessionOptions
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0,
                                      start_mode="GUIDED_NOGPS")).start()
    try:
        true_hover = None
        with open_link(v.url) as link:
            link.wait_heartbeat(10.0)
            pc = ParamClient(link)
            true_hover = pc.read("MOT_THST_HOVER")
            pc.set("GUID_OPTIONS", 8.0)
            pc.set("MOT_THST_HOVER", 0.30)
        cfg = PipelineConfig(output="rates", altitude="hold", trajectory="hover", time_base="lockstep")
        res = asyncio.run(Session(SessionOptions(url=v.url, pipeline=cfg, log_dir=tmp_path, engage_now=True,
                                                 set_mode=True, stream_check_s=0.5, duration_s=10.0)).run())
    finally:
        v.stop()
    assert res.end_reason == "duration", res.detail
    a, _ = runlog.load(res.controller_log)
    alt = -a["p_ned_m"][:, 2]
    err = a["alt.target_m"] - alt
    learned = 0.30 * (1.0 + a["alt.hover_learn"][-1])
    print(f"wrong hover: true {true_hover:.4f}  learned {learned:.4f}  max err {np.abs(err).max():.3f}  "
          f"final err {err[-1]:.4f}")
    assert learned == pytest.approx(true_hover, rel=0.03)
    assert np.abs(err).max() < 0.5 and abs(err[-1]) < ALT_BOUND_M
