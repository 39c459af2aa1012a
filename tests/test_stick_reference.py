"""The stick-driven set-point (thesis 4.2.2): filter derivatives, stick step and release,
dead zone, heading rotation, and a lockstep `sitl-ctl fly --trajectory sticks` flight whose
simulated pilot pushes the pitch stick, replayed to identical commands."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl.control.stick_reference import (StickError, StickParams, StickReference, filter_matrices_expm,
                                              filter_step)
from sitl_ctl.records import RcSample

Q_LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
VP = {f"RC{ch}_{k}": v for ch in (1, 2, 4) for k, v in (("MIN", 1000.0), ("TRIM", 1500.0), ("MAX", 2000.0),
                                                          ("DZ", 20.0), ("REVERSED", 0.0))}


def _rc(t, roll=1500, pitch=1500, yaw=1500):
    return RcSample(t, (roll, pitch, 1500, yaw, 1000, 1000, 1000, 1000))


def _q_yaw(psi):
    return np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])


def _fly(ref, profile, dt=0.01, q=Q_LEVEL, t0=0.0):
    """Advance at ``dt`` from ``t0``; profile(t) -> RcSample or None. Returns the samples."""
    out = []
    n = int(round(profile.duration / dt))
    for k in range(1, n + 1):
        t = t0 + k * dt
        out.append(ref.advance(t, profile(t - dt), q, t - dt))
    return out


class Profile:
    def __init__(self, duration, fn):
        self.duration, self.fn = duration, fn

    def __call__(self, t):
        return self.fn(t)


def test_filter_derivatives_match_finite_differences():
    """Each state is the derivative of the one before (checked by central differences), and
    the last obeys (s + w)^4: x5' = w^4 (u - V) - 4w^3 V' - 6w^2 V'' - 4w V'''."""
    w, h = 4.0, 1e-4
    u = np.array([1.7])
    x = np.zeros((1, 5))
    xs = [x[0]]
    for _ in range(int(1.5 / h)):
        x = filter_step(x, u, w, h)
        xs.append(x[0])
    xs = np.array(xs)
    d = (xs[2:] - xs[:-2]) / (2 * h)  # d/dt of every state, at the middle samples
    mid = xs[1:-1]
    for i in range(4):
        scale = np.max(np.abs(mid[:, i + 1]))
        assert np.max(np.abs(d[:, i] - mid[:, i + 1])) < 1e-5 * scale, i
    x5dot = w ** 4 * (u[0] - mid[:, 1]) - 4 * w ** 3 * mid[:, 2] - 6 * w ** 2 * mid[:, 3] - 4 * w * mid[:, 4]
    assert np.max(np.abs(d[:, 4] - x5dot)) < 1e-3 * np.max(np.abs(x5dot))
    # exact discretisation: one step of 2h equals two steps of h
    x0 = np.array([[0.3, -0.2, 0.5, 1.0, -4.0]])
    assert np.allclose(filter_step(x0, u, w, 2 * h), filter_step(filter_step(x0, u, w, h), u, w, h), rtol=0, atol=1e-12)


@pytest.mark.parametrize("w", [0.5, 4.0, 12.0, 50.0])
def test_closed_form_step_equals_the_matrix_exponential(w):
    """filter_step (closed form, compiled) against scipy's expm of the augmented system, over
    tick lengths from 100 kHz to a 1 s stall, on random states scaled as V^(k) ~ w^k."""
    rng = np.random.default_rng(1)
    scale = np.array([10.0, 1.0, w, w ** 2, w ** 3])
    for dt in (1e-5, 1e-4, 0.0025, 0.01, 0.0100003, 0.05, 0.3, 1.0):
        x = rng.standard_normal((3, 5)) * scale
        u = rng.standard_normal(3)
        phi, gam = filter_matrices_expm(w, dt)
        ref = x @ phi.T + np.outer(u, gam)
        assert np.abs((filter_step(x, u, w, dt) - ref) / scale).max() < 1e-12, dt
    # a held set-point (V and its derivatives 0, sticks centred) does not move, exactly
    x = np.array([[123.456, 0.0, 0.0, 0.0, 0.0]])
    assert np.array_equal(filter_step(x, np.zeros(1), w, 0.01), x)


def test_stick_step_gives_smooth_bounded_velocity_and_stops_on_release():
    ref = StickReference(max_speed_m_s=2.0, bandwidth_rad_s=4.0).anchor(np.array([1.0, 2.0, -10.0]), 0.0, 0.0, VP)
    # full stick forward (pitch 1000 us) for 2 s, then released
    prof = Profile(6.0, lambda t: _rc(t, pitch=1000 if t < 2.0 else 1500))
    s = _fly(ref, prof)
    v = np.array([x.v for x in s])
    p = np.array([x.p for x in s])
    a = np.array([x.a for x in s])
    j = np.array([x.j for x in s])
    snap = np.array([x.s for x in s])
    # bounded by the full-stick speed, never reversing (monotone step response), north only
    assert v[:, 0].max() <= 2.0 + 1e-12 and v[:, 0].min() >= -1e-12
    assert np.all(v[:, 1] == 0) and np.all(v[:, 2] == 0) and np.all(p[:, 2] == -10.0)
    assert v[:, 0].max() > 1.9  # reaches the commanded speed
    # accelerations bounded by 0.224 w dV (the 4th-order impulse response's peak, 1.79 m/s^2)
    assert np.abs(a[:, 0]).max() < 0.2241 * 4.0 * 2.0 + 1e-9
    # continuous up to P_d'''' = V_d''' (Assumption 2): the largest per-tick change halves
    # when the tick halves (a jump would not shrink). The stick command itself does jump.
    ref_half = StickReference(max_speed_m_s=2.0, bandwidth_rad_s=4.0).anchor(np.array([1.0, 2.0, -10.0]), 0.0, 0.0, VP)
    s_half = _fly(ref_half, prof, dt=0.005)
    for name in ("p", "v", "a", "j", "s"):
        big = np.abs(np.diff([getattr(x, name)[0] for x in s])).max()
        small = np.abs(np.diff([getattr(x, name)[0] for x in s_half])).max()
        assert small < 0.55 * big, (name, small, big)
    assert s_half[-1].p[0] == pytest.approx(p[-1, 0], abs=1e-9)  # exact integration: no dt dependence
    # released: stops where the integral of the command says (DC gain 1: 2 m/s x 2 s = 4 m)
    assert abs(v[-1, 0]) < 1e-3 and p[-1, 0] - 1.0 == pytest.approx(4.0, abs=5e-3)
    assert np.all(np.diff(p[:, 0]) >= -1e-12)  # no overshoot back
    # and then holds: more ticks with sticks centred do not move it
    p_end = p[-1].copy()
    more = _fly(ref, Profile(4.0, lambda t: _rc(t)), t0=6.0)
    assert np.allclose(more[-1].p, p_end, atol=2e-4)
    assert np.abs(more[-1].v).max() < 1e-5


def test_dead_zone_and_missing_or_stale_rc_hold():
    ref = StickReference().anchor(np.zeros(3), 0.0, 0.0, VP)
    # inside ArduCopter's 20 us dead zone: nothing
    for us in (1481, 1500, 1519, 1520, 1480):
        assert ref.sticks(_rc(0.0, roll=us, pitch=us, yaw=us), 0.0) == (0.0, 0.0, 0.0)
    r, p, y = ref.sticks(_rc(0.0, roll=1530, pitch=1470, yaw=2000), 0.0)
    assert r == pytest.approx(10 / 480) and p == pytest.approx(-10 / 480) and y == 1.0
    # no RC, stale RC, channel absent (0) or outside 800..2200: centred
    assert ref.sticks(None, 5.0) == (0.0, 0.0, 0.0)
    assert ref.sticks(_rc(0.0, pitch=1000), 0.6) == (0.0, 0.0, 0.0)
    assert ref.sticks(_rc(0.0, pitch=1000), 0.4)[1] == -1.0
    assert ref.sticks(RcSample(0.0, (0, 0, 0, 0)), 0.0) == (0.0, 0.0, 0.0)
    assert ref.sticks(_rc(0.0, pitch=2500), 0.0) == (0.0, 0.0, 0.0)
    # a jittering hand inside the dead zone never moves the set-point
    rng = np.random.default_rng(3)
    s = _fly(ref, Profile(2.0, lambda t: _rc(t, *(1500 + rng.integers(-19, 20, 3)))))
    assert np.all(s[-1].p == 0.0) and s[-1].yaw_rad == 0.0
    # the dead zone is configurable
    ref2 = StickReference(dead_zone_us=0.0).anchor(np.zeros(3), 0.0, 0.0, VP)
    assert ref2.sticks(_rc(0.0, roll=1510), 0.0)[0] == pytest.approx(10 / 500)


@pytest.mark.parametrize("psi_deg", [0.0, 90.0, -135.0, 180.0])
def test_body_frame_sticks_are_rotated_by_the_heading(psi_deg):
    psi = math.radians(psi_deg)
    ref = StickReference(max_speed_m_s=1.0).anchor(np.zeros(3), psi, 0.0, VP)
    s = _fly(ref, Profile(5.0, lambda t: _rc(t, pitch=1000)), q=_q_yaw(psi))  # full forward
    assert s[-1].v[:2] == pytest.approx([math.cos(psi), math.sin(psi)], abs=2e-3)
    ref = StickReference(max_speed_m_s=1.0).anchor(np.zeros(3), psi, 0.0, VP)
    s = _fly(ref, Profile(5.0, lambda t: _rc(t, roll=2000)), q=_q_yaw(psi))  # full right
    assert s[-1].v[:2] == pytest.approx([-math.sin(psi), math.cos(psi)], abs=2e-3)
    # full diagonal is no faster than full forward
    assert np.linalg.norm(ref.command(1.0, -1.0, 0.0, psi)[:2]) == pytest.approx(1.0)


def test_yaw_stick_is_a_heading_rate():
    ref = StickReference(max_yaw_rate_deg_s=30.0).anchor(np.zeros(3), 0.5, 0.0, VP)
    s = _fly(ref, Profile(6.0, lambda t: _rc(t, yaw=2000 if t < 2.0 else 1500)))
    r_max = max(x.yaw_rate_rad_s for x in s)
    # (s + w)^4 step response at w t = 8: 1 - e^-8 (1 + 8 + 32 + 256/3) = 0.958 of the rate (and
    # it still rises a little after the release: V' and V'' are continuous)
    assert 0.958 * math.radians(30.0) < r_max < math.radians(30.0)
    assert s[-1].yaw_rad - 0.5 == pytest.approx(math.radians(60.0), abs=2e-3)  # 30 deg/s x 2 s
    assert np.all(s[-1].p == 0.0)


def test_deterministic_and_bad_configuration():
    def run():
        ref = StickReference().anchor(np.zeros(3), 0.0, 0.0, VP)
        rng = np.random.default_rng(9)
        ts = np.cumsum(rng.uniform(0.008, 0.012, 300))  # a wall-clock tick grid
        return np.array([ref.advance(t, _rc(t, pitch=1200, roll=1600), Q_LEVEL, t).p for t in ts])

    assert np.array_equal(run(), run())
    with pytest.raises(StickError, match="unrecognized.*'speed'"):
        StickReference(speed=3)
    with pytest.raises(StickError, match="max_speed_m_s"):
        StickParams(max_speed_m_s=float("nan"))
    with pytest.raises(StickError, match="before anchor"):
        StickReference().advance(0.0, None, Q_LEVEL, 0.0)
    # the angles output overrides the stick channels: refused with the reason
    with pytest.raises(StickError, match="overrides"):
        StickReference().anchor(np.zeros(3), 0.0, 0.0, VP, driven=(1, 2, 4))
    # RCMAP is followed
    ref = StickReference().anchor(np.zeros(3), 0.0, 0.0, {"RCMAP_ROLL": 2, "RCMAP_PITCH": 1})
    assert ref.channels == (2, 1, 4)


def test_fly_cli_refuses_sticks_with_the_angles_output(tmp_path):
    from sitl_ctl.cli import main

    r = CliRunner().invoke(main, ["fly", "--trajectory", "sticks", "--duration", "1", "--log-dir", str(tmp_path)])
    assert r.exit_code != 0 and "overrides" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["fly", "--trajectory", "circle", "--stick-speed", "1"])
    assert r.exit_code != 0 and "--stick-speed" in r.output


def test_pilot_stick_profile_parses_and_refuses_bad_input():
    from sitl_ctl.cli import main
    from sitl_ctl.sim.pilot import PilotParams, SimulatedPilot, parse_stick_profile

    assert parse_stick_profile("1-2:pitch=-300; 3.5-4:roll=50,yaw=-20") == ((1.0, 2.0, 0, -300, 0),
                                                                           (3.5, 4.0, 50, 0, -20))
    assert parse_stick_profile(None) == () == parse_stick_profile("")
    for bad, says in (("2-1:pitch=10", "T0 < T1"), ("1-2:throttle=10", "throttle"), ("1-2:pitch=900", "500"),
                      ("x:pitch=1", "want")):
        with pytest.raises(ValueError, match=says):
            parse_stick_profile(bad)
    # the pilot holds the offset inside the window only (his jitter stays within +-3 us)
    pilot = SimulatedPilot(PilotParams(stick_profile=parse_stick_profile("0.1-0.2:pitch=-300")),
                           np.random.default_rng(0))
    chans = {round(t, 2): pilot.update(t, 10.0, 0.0) for t in np.arange(0.0, 0.3, 0.001)}
    assert abs(chans[0.05][1] - 1500) <= 3 and abs(chans[0.15][1] - 1200) <= 3 and abs(chans[0.25][1] - 1500) <= 3
    r = CliRunner().invoke(main, ["fly", "--output", "rates", "--trajectory", "sticks", "--pilot-sticks", "1-2:pitch=-3",
                                  "--connect", "udpin:127.0.0.1:0"])
    assert r.exit_code != 0 and "--pilot-sticks" in r.output and "Traceback" not in r.output


# ---------------------------------------------------------------------------------------
# In the loop: the embedded vehicle's pilot pushes the pitch stick
# ---------------------------------------------------------------------------------------

PUSH = (2.5, 4.5, -300)  # vehicle-time window (s) and pitch offset (us): stick forward


@pytest.mark.slow
@pytest.mark.integration
def test_fly_sticks_moves_north_by_the_integrated_distance_then_holds(tmp_path):
    from _wall_limit import wall_limit

    from sitl_ctl import runlog
    from sitl_ctl.cli import main
    from sitl_ctl.replay.engine import replay_file

    js = tmp_path / "fly.json"
    with wall_limit(120):
        r = CliRunner().invoke(main, [
            "fly", "--output", "rates", "--trajectory", "sticks", "--duration", "7",
            "--pilot-sticks", f"{PUSH[0]}-{PUSH[1]}:pitch={PUSH[2]}", "--log-dir", str(tmp_path / "log"),
            "--json", str(js)])
    assert r.exit_code == 0, r.output + str(r.exception)
    d = json.loads(js.read_text())
    assert d["end_reason"] == "duration" and not d["diverged"]
    a, meta = runlog.load(d["controller_log"])
    tv = a["t_vehicle_s"]
    assert tv[0] < PUSH[0] - 0.5, "engage came after the push: the profile window needs moving"
    # what the sticks commanded: RC2_MIN/TRIM/MAX/DZ as read from the vehicle
    vp = meta["pipeline"]["vehicle_params"]
    dz_min = vp["RC2_TRIM"] - vp["RC2_DZ"]
    pitch_in = (1500 + PUSH[2] - dz_min) / (dz_min - vp["RC2_MIN"])
    v_cmd = -pitch_in * StickParams().max_speed_m_s
    # the pilot moves his sticks at 50 Hz: the window he holds them, on his frame grid
    held = PUSH[1] - PUSH[0]
    d_cmd = v_cmd * held
    d_ref = a["p_d"][-1, 0] - a["p_d"][0, 0]
    d_flown = a["p_ned_m"][-1, 0] - a["p_ned_m"][0, 0]
    print(f"commanded {d_cmd:.3f} m, set-point moved {d_ref:.3f} m, vehicle flew {d_flown:.3f} m "
          f"(east {a['p_ned_m'][-1, 1] - a['p_ned_m'][0, 1]:+.3f} m)")
    assert d_ref == pytest.approx(d_cmd, abs=0.03)  # the RC arrives at 50 Hz: one frame is 0.023 m
    assert d_flown == pytest.approx(d_cmd, abs=0.1)
    assert abs(a["p_ned_m"][-1, 1] - a["p_ned_m"][0, 1]) < 0.1
    # the heading is not exactly north (|psi| is tiny, not 0): east moves by sin(psi) d
    assert np.abs(a["p_d"][:, 1] - a["p_d"][0, 1]).max() < 1e-6 and np.all(a["p_d"][:, 2] == a["p_d"][0, 2])
    # before the push it held, after the release it holds (set-point and vehicle)
    before = tv < PUSH[0]
    assert np.all(a["p_d"][before, 0] == a["p_d"][0, 0])
    late = tv > PUSH[1] + 2.5  # w t > 10 after the release: V_d tail < 1 % of the speed, P_d < 5 mm to go
    assert late.sum() > 20
    assert np.ptp(a["p_d"][late, 0]) < 0.005 and np.abs(a["v_d"][late, 0]).max() < 0.013
    assert np.ptp(a["p_ned_m"][late, 0]) < 0.05
    assert np.abs(a["v_d"][:, 0]).max() <= abs(v_cmd) + 1e-9
    # the tlog replays to identical commands
    out = replay_file(d["tlog"])
    assert out["ticks_mode"] == "recorded" and out["session"] is not None
    assert out["recorded_commands"] == d["ticks"] and out["tick_errors"] == 0, out["first_tick_error"]
    assert out["commands_equal"] == out["recorded_commands"], out["first_difference"]
    assert out["max_abs_command_diff"] == 0.0
