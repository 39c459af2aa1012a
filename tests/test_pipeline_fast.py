"""The per-tick fast paths against the plain implementations they replace.

The angles builder computes ``lean_sticks`` once and fills the 18 fields directly, the
pipeline checks finiteness in scalar code and builds no log row when none is kept. None of
that may change one bit on the wire: every builder is compared here, packed, with the
message the straightforward code makes from the same inputs (``rc_override(angle_sticks(
...))`` and friends, as encode.py computed them before), attribute for attribute.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import assert_same_row

from sitl_ctl.frames import euler_to_q
from sitl_ctl.link import encode
from sitl_ctl.link.ardupilot import input_expo_inverse
from sitl_ctl.link.connection import mavlink
from sitl_ctl.link.params import StickCal
from sitl_ctl.runtime import outputs as o
from sitl_ctl.runtime.pipeline import AutopilotEstimator, Pipeline, PipelineConfig, _all_finite
from sitl_ctl.records import AttitudeSample, LocalPositionSample

N = 3000


# -- the plain references (pymavlink constructors) -------------------------------------------


def _ref_fields(vals: dict[int, float], lo: float = 1000.0, hi: float = 2000.0) -> list[int]:
    out = [encode.RC_IGNORE] * 8 + [encode.RC_IGNORE_HIGH] * 10
    for ch, pwm in vals.items():
        out[ch - 1] = int(round(min(hi, max(lo, float(pwm)))))
    return out


def _ref_angles(ts, tc, q_d, yaw, yaw_rate, m):
    roll_in, pitch_in, _, _ = encode.lean_sticks(q_d, yaw, m.angle_max_rad)
    vals = {m.roll_channel: encode.stick_pwm(roll_in, m.roll), m.pitch_channel: encode.stick_pwm(pitch_in, m.pitch)}
    if yaw_rate is not None:
        vals[m.yaw_channel] = encode.stick_pwm(input_expo_inverse(yaw_rate / m.yaw_rate_max_rad_s, m.yaw_expo), m.yaw)
    return mavlink.MAVLink_rc_channels_override_message(ts, tc, *_ref_fields(vals))


def _ref_rates(ts, tc, omega, thrust, time_boot_ms, lim):
    w = [min(lim, max(-lim, float(v))) for v in omega]
    return mavlink.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF, ts, tc, encode.ATTITUDE_TARGET_RATES_MASK, [1.0, 0.0, 0.0, 0.0], *w,
        min(1.0, max(0.0, float(thrust))))


def _ref_motors(ts, tc, pwm, channels, lo=1100.0, hi=1900.0):
    return mavlink.MAVLink_rc_channels_override_message(ts, tc, *_ref_fields(dict(zip(channels, pwm)), lo, hi))


class _Packers:
    """Two identical MAVLink senders: ours and the reference, packed in step (same seq)."""

    def __init__(self):
        self.a = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
        self.b = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)

    def same(self, ours, ref) -> None:
        assert type(ours) is type(ref)
        da, db = dict(vars(ours)), dict(vars(ref))
        ha, hb = vars(da.pop("_header")), vars(db.pop("_header"))
        assert ha == hb
        assert list(da) == list(db)  # the same attributes, in the constructor's order
        assert da == db
        assert ours.get_type() == ref.get_type() and str(ours) == str(ref)
        assert bytes(ours.pack(self.a)) == bytes(ref.pack(self.b))


def _random_stick_map(rng: np.random.Generator) -> encode.StickMap:
    def cal():
        lo = float(rng.choice([900.0, 1000.0, 1100.0, 1050.5]))
        hi = float(rng.choice([1900.0, 2000.0, 2100.0, 1950.0]))
        trim = float(rng.uniform(lo + 60.0, hi - 60.0))
        return StickCal(lo, trim, hi, float(rng.uniform(0.0, 40.0)), bool(rng.integers(2)))

    chans = [int(c) for c in rng.permutation(8)[:4] + 1]
    return encode.StickMap(math.radians(float(rng.uniform(5.0, 85.0))), math.radians(float(rng.uniform(30, 400))),
                           float(rng.choice([0.0, 0.3, 0.9, 0.97])), cal(), cal(), cal(), *chans)


def test_angles_override_bytes_equal_the_constructor_over_random_commands():
    rng = np.random.default_rng(6)
    pk = _Packers()
    maps = [encode.StickMap()] + [_random_stick_map(rng) for _ in range(40)]
    for k in range(N):
        m = maps[k % len(maps)]
        # tilts from level to past the horizontal, any heading; some exactly level
        q_d = euler_to_q(*(rng.normal(0.0, 0.6, 2) * (k % 7 != 0)), float(rng.uniform(-4, 4)))
        if k % 11 == 0:
            q_d = q_d * float(rng.uniform(0.5, 2.0))  # not unit: normalised by the encoder
        yaw = float(rng.uniform(-7.0, 7.0))
        yaw_rate = None if k % 5 == 0 else float(rng.normal(0.0, 3.0))
        ts, tc = int(rng.integers(0, 256)), int(rng.integers(0, 256))
        ours, roll, pitch = encode.angles_override_lean(ts, tc, q_d, yaw, yaw_rate, m)
        pk.same(ours, _ref_angles(ts, tc, q_d, yaw, yaw_rate, m))
        assert (roll, pitch) == encode.lean_sticks(q_d, yaw, m.angle_max_rad)[2:]
        pk.same(encode.angles_override(ts, tc, q_d, yaw, yaw_rate, m), _ref_angles(ts, tc, q_d, yaw, yaw_rate, m))


def test_compiled_angles_encoder_equals_the_python_one_bit_for_bit():
    """``_k_sticks`` (numba) against ``AnglesEncoder._encode`` (Python) on the same inputs:
    the same message and tilt, inside ANGLE_MAX, at its edge and past it (shortened); the
    Python path taken only for what must be refused."""
    from sitl_ctl._jit import JIT_ENABLED

    rng = np.random.default_rng(61)
    pk = _Packers()
    maps = [encode.StickMap()] + [_random_stick_map(rng) for _ in range(30)]
    taken = {True: 0, False: 0}
    for k in range(20000):
        m = maps[k % len(maps)]
        fast, plain = encode.AnglesEncoder(m), encode.AnglesEncoder(m, compiled=False)
        yaw = float(rng.uniform(-7.0, 7.0))
        if k % 4 == 0:  # a tilt within a few ulp of ANGLE_MAX, in the heading frame
            a = min(m.angle_max_rad, math.radians(85.0))
            d = float(rng.uniform(-math.pi, math.pi))
            tilt = math.atan(math.tan(a) * (1.0 + float(rng.choice([-1e-9, -1e-12, -1e-15, 0.0, 1e-15, 1e-12]))))
            q_d = euler_to_q(0.0, 0.0, yaw + d)
            q_d = np.asarray(encode_tilt(q_d, tilt, d, yaw), dtype=float)
        else:
            q_d = euler_to_q(*(rng.normal(0.0, 0.5, 2) * (k % 7 != 0)), float(rng.uniform(-4, 4)))
        if k % 11 == 0:
            q_d = q_d * float(rng.uniform(0.5, 2.0))
        yaw_rate = None if k % 5 == 0 else float(rng.normal(0.0, 3.0))
        ok = encode._k_sticks(q_d, yaw, 0.0 if yaw_rate is None else yaw_rate, yaw_rate is not None, fast._P)[0]
        taken[bool(ok)] += 1
        ours, roll, pitch = fast.encode(1, 1, q_d, yaw, yaw_rate)
        ref, roll_p, pitch_p = plain.encode(1, 1, q_d, yaw, yaw_rate)
        pk.same(ours, ref)
        assert (roll, pitch) == (roll_p, pitch_p)
    assert fast.compiled == JIT_ENABLED
    assert taken[True] == 20000  # every finite input, ANGLE_MAX's edge and past it included
    for bad in ([math.nan, 0, 0, 0], [0.0, 0.0, 0.0, 0.0]):  # the Python path refuses them
        with pytest.raises(encode.CommandError):
            encode.AnglesEncoder().encode(1, 1, np.array(bad, dtype=float), 0.0, 0.1)
    huge = np.array([1e300, 1e300, 0.0, 0.0])  # |Q_d| overflows: the Python path's numbers
    ours, ref = encode.AnglesEncoder().encode(1, 1, huge, 0.0, 0.1), encode.AnglesEncoder(compiled=False).encode(
        1, 1, huge, 0.0, 0.1)
    pk.same(ours[0], ref[0])
    assert ours[1:] == ref[1:]


def test_the_stick_math_compiled_equals_it_interpreted():
    """``_unit_axis_in_heading_frame`` and ``_lean_from_axis``, shared by the compiled
    sticks and the Python path, give CPython's bits compiled: near the horizontal, at
    ANGLE_MAX's edge and past it, on random axes and limits."""
    rng = np.random.default_rng(63)
    axis, lean = encode._unit_axis_in_heading_frame, encode._lean_from_axis
    axis_py, lean_py = getattr(axis, "py_func", axis), getattr(lean, "py_func", lean)
    for k in range(20000):
        q = rng.normal(size=4)
        w, x, y, z = (q / np.linalg.norm(q)).tolist()
        yaw = float(rng.uniform(-7.0, 7.0))
        got = axis(w, x, y, z, yaw)
        assert got == axis_py(w, x, y, z, yaw)
        a = float(rng.uniform(0.05, math.radians(85.0)))
        zx, zy, zz = got
        if k % 3 == 0:  # at or past the horizontal
            zz = float(rng.choice([0.0, 1e-9, -0.5, 1e-12]))
        elif k % 3 == 1:  # a tilt within a few ulp of ANGLE_MAX
            h = math.hypot(zx, zy)
            if h > 0.0:
                zz = h / math.tan(a) * (1.0 + float(rng.choice([-1e-15, 0.0, 1e-15])))
        assert lean(zx, zy, zz, a, math.tan(a)) == lean_py(zx, zy, zz, a, math.tan(a))
    assert lean(0.0, 0.0, 0.0, 0.5, math.tan(0.5)) == lean_py(0.0, 0.0, 0.0, 0.5, math.tan(0.5))


def test_compiled_angles_from_the_attitude_equal_the_python_steps():
    """``AnglesEncoder.encode_attitude`` (heading and yaw rate from Q in ``_k_angles``)
    against ``angles_command``'s Python steps: ``euler_of``, ``euler_yaw_rate``, ``encode``
    -- the same message, tilt and yaw rate, bit for bit, near gimbal lock too."""
    from sitl_ctl._jit import JIT_ENABLED

    rng = np.random.default_rng(62)
    pk = _Packers()
    maps = [encode.StickMap()] + [_random_stick_map(rng) for _ in range(20)]
    taken = 0
    for k in range(10000):
        m = maps[k % len(maps)]
        fast, plain = encode.AnglesEncoder(m), encode.AnglesEncoder(m, compiled=False)
        pitch = float(rng.choice([rng.normal(0.0, 0.3), math.pi / 2 - 10.0 ** -rng.uniform(1, 9)]))
        q = np.asarray(euler_to_q(float(rng.normal(0.0, 0.4)), pitch, float(rng.uniform(-4, 4))), dtype=float)
        q_d = np.asarray(euler_to_q(*rng.normal(0.0, 0.6, 2), float(rng.uniform(-4, 4))), dtype=float)
        omega = rng.normal(0.0, 2.0, 3)
        yaw_control = k % 3 != 0
        got = fast.encode_attitude(1, 1, q_d, q, omega, yaw_control)
        phi, theta, psi = o.euler_of(q)
        yaw_rate = o.euler_yaw_rate(omega, phi, theta)
        if got is None:  # numba off, or a yaw rate out of the kernel's range (at gimbal lock)
            assert not JIT_ENABLED or abs(yaw_rate) > encode._K_INPUT_MAX
            continue
        taken += 1
        ref, roll, pitch_d = plain.encode(1, 1, q_d, psi, yaw_rate if yaw_control else None)
        pk.same(got[0], ref)
        assert got[1:] == (roll, pitch_d, yaw_rate)
    assert taken > (6000 if JIT_ENABLED else -1)
    assert encode.AnglesEncoder().encode_attitude(1, 1, np.array([math.nan, 0, 0, 1.0]), np.array([1.0, 0, 0, 0]),
                                                  np.zeros(3), True) is None  # left to the Python steps


def encode_tilt(q_heading, tilt, direction, yaw):
    """Q_d tilted by ``tilt`` towards ``direction`` (rad, from the heading ``yaw``)."""
    from sitl_ctl.frames import q_from_axis_angle, qmul

    axis = np.array([-math.sin(yaw + direction), math.cos(yaw + direction), 0.0])
    return qmul(q_from_axis_angle(axis, tilt), euler_to_q(0.0, 0.0, yaw))


def test_rates_and_motors_bytes_equal_the_constructor_over_random_commands():
    rng = np.random.default_rng(7)
    pk = _Packers()
    for k in range(N):
        omega = rng.normal(0.0, 4.0, 3)
        thrust = float(rng.uniform(-0.5, 1.5))
        tb = int(rng.integers(0, 2**34))
        lim = float(rng.uniform(0.5, 8.0))
        pk.same(encode.attitude_target_rates(1, 1, omega, thrust, tb, lim), _ref_rates(1, 1, omega, thrust, tb, lim))
        pwm = rng.uniform(900.0, 2100.0, 4)
        chans = tuple(int(c) for c in rng.permutation(18)[:4] + 1)
        pk.same(encode.motors_override(2, 3, pwm, chans), _ref_motors(2, 3, pwm, chans))
    # a repeated channel keeps its last PWM, as the dict of rc_override did
    pk.same(encode.motors_override(1, 1, [1200, 1300, 1400, 1500], (9, 9, 10, 11)),
            _ref_motors(1, 1, [1200, 1300, 1400, 1500], (9, 9, 10, 11)))


def test_fast_messages_do_not_share_mutable_state():
    a = encode.attitude_target_rates(1, 1, [0.1, 0.2, 0.3], 0.5)
    b = encode.attitude_target_rates(1, 1, [0.1, 0.2, 0.3], 0.5)
    assert a._header is not b._header and a._msgbuf is not b._msgbuf and a.q is not b.q
    a.q[0] = 0.5
    assert b.q == [1.0, 0.0, 0.0, 0.0]
    a.pack(mavlink.MAVLink(None))
    assert b._msgbuf == bytearray() and b._header.seq == 0


def test_fast_builders_refuse_what_they_always_refused():
    with pytest.raises(encode.CommandError):
        encode.angles_override_lean(1, 1, np.array([math.nan, 0, 0, 0]), 0.0, 0.0)
    with pytest.raises(encode.CommandError):
        encode.angles_override_lean(1, 1, euler_to_q(0.1, 0, 0), 0.0, math.inf)
    bad = encode.StickMap(roll_channel=0, pitch_channel=2, throttle_channel=3, yaw_channel=4)
    with pytest.raises(encode.CommandError, match="RC channel"):
        encode.angles_override(1, 1, euler_to_q(0.1, 0, 0), 0.0, 0.0, bad)
    with pytest.raises(encode.CommandError, match="RC channel"):
        encode.motors_override(1, 1, [1500] * 4, (1, 2, 3, 19))
    with pytest.raises(encode.CommandError):
        encode.motors_override(1, 1, [1500, math.nan, 1500, 1500], (9, 10, 11, 12))


def test_all_finite_is_np_all_isfinite():
    rng = np.random.default_rng(8)
    for _ in range(2000):
        arrs = [rng.normal(size=n) for n in (4, 3, 3)]
        for a in arrs:
            if rng.random() < 0.2:
                a[rng.integers(len(a))] = rng.choice([math.nan, math.inf, -math.inf])
        want = all(bool(np.all(np.isfinite(a))) for a in arrs)
        assert _all_finite(*arrs) is want
    assert _all_finite([1.0, 2.0], (3.0,)) and not _all_finite([1.0, math.nan])
    assert _all_finite(np.ones((2, 2))) and not _all_finite(np.array([[1.0], [math.inf]]))
    assert _all_finite(np.array([1e308, 1e308]), [1e308])  # finite values whose sum overflows
    assert not _all_finite([math.inf, -math.inf]) and not _all_finite(np.array([1e308, 1e308]), [math.nan])


def test_autopilot_estimator_q_is_the_linalg_norm_quotient_bit_for_bit():
    rng = np.random.default_rng(9)
    est = AutopilotEstimator()
    est.on_local_position(LocalPositionSample(0.0, np.zeros(3), np.zeros(3)))
    for _ in range(2000):
        q = rng.normal(size=4) * rng.uniform(0.5, 2.0)
        est.on_attitude(AttitudeSample(0.0, q, np.zeros(3)))
        assert np.array_equal(est.state(0.0).q, q / max(float(np.linalg.norm(q)), 1e-12))


def _ref_row(pipe, res, extra) -> dict:
    """The log row as Pipeline._row built it in its straightforward form."""
    t, state, ref, out, cmd = res.row["t_s"], res.state, res.ref, res.out, res.command
    row = {"t_s": t, "t_vehicle_s": pipe.t_vehicle_s, "p_ned_m": state.p_ned_m, "v_ned_m_s": state.v_ned_m_s,
           "q": state.q, "omega_rad_s": state.omega_rad_s, "euler_rad": np.array(o.euler_of(state.q)),
           "p_d": ref.p, "v_d": ref.v, "a_d": ref.a, "yaw_d_rad": ref.yaw_rad, "q_d": out.q_d,
           "mu_d_m_s2": out.mu_d_m_s2, "thrust_n": out.thrust_n, "torque_nm": out.torque_nm,
           "omega_cmd_rad_s": out.omega_cmd_rad_s, "saturated": 0.0, "pilot_throttle_us": pipe.pilot_throttle_us()}
    for k, v in state.ages_s.items():
        row[f"age.{k}_s"] = v
    for k, v in out.internals.items():
        try:
            arr = v if type(v) is float else np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            continue
        row[k if k.startswith("ctl.") else f"ctl.{k}"] = arr
    theta = getattr(pipe.controller, "theta", None)
    if theta is not None and np.size(theta):
        row["ctl.theta"] = np.asarray(theta, dtype=float)
    row["cmd.rc_us"] = np.array([getattr(cmd, f"chan{i}_raw") for i in range(1, 17)], dtype=float)
    row.update(extra)
    return row


def _stream(seconds: float, tmp_path):
    from sitl_ctl.replay.engine import synthetic_tlog
    from sitl_ctl.replay.tlog import TlogReader

    path = tmp_path / "s.tlog"
    synthetic_tlog(path, seconds)
    return list(TlogReader(path))


def test_tick_without_a_log_sends_the_same_bytes_and_each_is_the_plain_encoding(tmp_path):
    msgs = _stream(3.0, tmp_path)
    logged, bare = Pipeline(PipelineConfig()), Pipeline(PipelineConfig())
    pk = _Packers()
    t_next, n = msgs[0][0] + 0.2, 0
    for t, m in msgs:
        while t >= t_next:
            if logged.ready:
                a, b = logged.tick(t_next), bare.tick(t_next, log=False)
                assert b.row is None and isinstance(a.row, dict) and a.row["t_s"] == t_next
                assert bytes(a.command.pack(pk.a)) == bytes(b.command.pack(pk.b))
                assert a.horizontal_error_m == b.horizontal_error_m
                # the command is what the straightforward encoder makes of the same output
                phi, theta, psi = o.euler_of(a.state.q)
                yr = o.euler_yaw_rate(a.out.omega_cmd_rad_s, phi, theta)
                ref = _ref_angles(1, 1, a.out.q_d, psi, yr, logged.angles.stick_map)
                assert [getattr(a.command, f"chan{i}_raw") for i in range(1, 19)] == \
                       [getattr(ref, f"chan{i}_raw") for i in range(1, 19)]
                assert a.row["cmd.roll_rad"] == encode.lean_sticks(a.out.q_d, psi, logged.angles.angle_max_rad)[2]
                assert_same_row(a.row, _ref_row(logged, a, {k: a.row[k] for k in
                                                      ("cmd.roll_rad", "cmd.pitch_rad", "cmd.yaw_rate_rad_s")}))
                assert a.horizontal_error_m == float(math.hypot(*(a.ref.p[:2] - a.state.p_ned_m[:2])))
                n += 1
            t_next += 0.01
        logged.on_message(t, m)
        bare.on_message(t, m)
    assert n > 200
    assert logged.t_vehicle_s == bare.t_vehicle_s and logged.messages_in == bare.messages_in


def test_sensor_timing_is_settled_once_for_the_vehicles_autopilot():
    """auto -> ArduPilot's stamp meaning for an ArduPilot vehicle, as stamped for PX4; fixed
    before the first message so a replay built from the final config decodes the same."""
    from sitl_ctl.link.decode import ARDUPILOT_TIMING

    p = Pipeline(PipelineConfig(estimator="ecf", sensor_timing="auto"))
    assert p.decoder.gps_delay_s == 0.0
    p.resolve_sensor_timing("ardupilot")
    assert p.config.sensor_timing == "ardupilot"
    assert (p.decoder.gps_delay_s, p.decoder.mag_delay_s) == (ARDUPILOT_TIMING["gps_delay_s"],
                                                              ARDUPILOT_TIMING["mag_delay_s"])
    again = Pipeline(PipelineConfig.from_dict(p.config.to_dict()))  # what a replay builds
    assert again.decoder.gps_delay_s == p.decoder.gps_delay_s
    px4 = Pipeline(PipelineConfig(sensor_timing="auto"))
    px4.resolve_sensor_timing("px4")
    assert px4.config.sensor_timing == "as-stamped" and px4.decoder.gps_delay_s == 0.0
    late = Pipeline(PipelineConfig(sensor_timing="auto"))
    late.messages_in = 1
    with pytest.raises(RuntimeError):
        late.resolve_sensor_timing("ardupilot")
    with pytest.raises(ValueError, match="sensor_timing"):
        PipelineConfig(sensor_timing="gps-late")


@pytest.mark.parametrize("kind,kw", [("hover", {}), ("circle", {}), ("figure8", {}), ("step", {})])
def test_anchored_reference_is_the_shifted_base_sample(kind, kw):
    """P_d(t) = P_engage + P_ref(t - t0) - P_ref(0), psi likewise, derivatives unchanged:
    the anchored sample (one compiled shift; a steady table computed once and copied)
    equals that definition bit for bit, and no sample shares storage with another."""
    from sitl_ctl.control.reference import make_reference
    from sitl_ctl.runtime.pipeline import AnchoredReference

    base = make_reference(kind, **kw)
    p0, yaw0, t0 = np.array([3.25, -1.5, -7.75]), 0.7, 1_700_000_000.125
    anch = AnchoredReference(base, p0, yaw0, t0)
    s0 = base.sample(0.0)
    seen = []
    for t in t0 + np.array([0.0, 0.01, 0.5, 1.0, 3.37, 9.99]):
        got, b = anch.sample(t), base.sample(float(t) - t0)
        want_p = b.p + (p0 - s0.p)
        assert got.t_s == float(t)
        assert np.array_equal(got.p, want_p) and got.yaw_rad == float(b.yaw_rad) + (yaw0 - float(s0.yaw_rad))
        for name in ("v", "a", "j", "s", "yaw_rate_rad_s", "yaw_acc_rad_s2"):
            assert np.array_equal(getattr(got, name), getattr(b, name)), name
        seen.append(got)
    assert getattr(base, "steady", False) == (kind == "hover")
    seen[0].p[0] += 1.0  # a consumer writing into one sample changes no other
    assert anch.sample(t0).p[0] == p0[0] and anch.sample(t0 + 0.01).p[0] == seen[1].p[0]
