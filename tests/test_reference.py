"""References: analytic derivatives against finite differences, continuity, bad arguments."""
import math

import numpy as np
import pytest

from sitl_ctl.contracts import Reference
from sitl_ctl.control import reference as R
from sitl_ctl.control.reference import ReferenceError, make_reference

KINDS = {
    "hover": {},
    "step": {},
    "circle": {},
    "circle_tangent": {"heading": "tangent", "radius_m": 2.0, "omega_rad_s": -1.2, "spin_up_s": 1.5},
    "circle_no_spinup": {"spin_up_s": 0.0, "omega_rad_s": 0.8},
    "figure8": {"omega_rad_s": 1.0, "amp_x_m": 1.5, "amp_y_m": 0.75},
    "waypoints": {},
    "waypoints_uneven": {"points_ned_m": [(0, 0, -1), (2, 0, -1.5), (2.2, 1, -1), (0, 3, -2)],
                         "durations_s": [2.0, 0.7, 3.1], "yaws_rad": [0.0, 0.5, 1.0, -0.3], "t_start_s": 0.5},
}


def build(key):
    name = key.split("_")[0]
    return make_reference(name, **KINDS[key])


def stack(s):
    """(5, 4): derivative order x [N, E, D, yaw]; yaw has only 0..2 (3, 4 set NaN)."""
    out = np.full((5, 4), np.nan)
    for k, v in enumerate((s.p, s.v, s.a, s.j, s.s)):
        out[k, :3] = v
    out[0, 3], out[1, 3], out[2, 3] = s.yaw_rad, s.yaw_rate_rad_s, s.yaw_acc_rad_s2
    return out


def sample_times(ref, n=23):
    rng = np.random.default_rng(7)
    horizon = getattr(ref, "nominal_duration_s", 10.0)
    return np.sort(rng.uniform(-0.5, horizon + 1.0, size=n))


@pytest.mark.parametrize("key", list(KINDS))
def test_is_a_reference_and_finite(key):
    ref = build(key)
    assert isinstance(ref, Reference)
    for t in sample_times(ref):
        s = ref.sample(float(t))
        assert s.t_s == t
        for v in (s.p, s.v, s.a, s.j, s.s):
            assert v.shape == (3,) and np.all(np.isfinite(v))
        assert all(math.isfinite(x) for x in (s.yaw_rad, s.yaw_rate_rad_s, s.yaw_acc_rad_s2))


@pytest.mark.parametrize("key", list(KINDS))
def test_each_derivative_is_the_central_difference_of_the_previous(key):
    ref = build(key)
    h = 1e-5
    for t in sample_times(ref):
        t = float(t)
        lo, mid, hi = stack(ref.sample(t - h)), stack(ref.sample(t)), stack(ref.sample(t + h))
        fd = (hi - lo) / (2 * h)
        # orders 1..4 of position; orders 1..2 of yaw (ReferenceSample carries yaw to yaw'')
        for k in range(1, 5):
            scale = 1.0 + np.abs(mid[k, :3]).max() + np.abs(mid[k - 1, :3]).max()
            np.testing.assert_allclose(fd[k - 1, :3], mid[k, :3], atol=1e-6 * scale,
                                       err_msg=f"{key} order {k} at t={t}")
        yaw_fd = fd[0:2, 3]
        if key == "circle_tangent":  # wrapped to [-pi, pi): skip a sample straddling the wrap
            if abs(hi[0, 3] - lo[0, 3]) > 1.0:
                continue
        np.testing.assert_allclose(yaw_fd, mid[1:3, 3], atol=1e-6 * (1 + np.abs(mid[1:3, 3]).max()),
                                   err_msg=f"{key} yaw at t={t}")


def test_blend_endpoints_and_derivatives():
    b0, b1 = R.blend9(0.0), R.blend9(1.0)
    np.testing.assert_array_equal(b0, np.zeros(6))
    np.testing.assert_allclose(b1, [0.5, 1, 0, 0, 0, 0], atol=1e-12)
    # continuity from inside: B^(k)(eps) -> 0, B^(k)(1 - eps) -> end values
    np.testing.assert_allclose(R.blend9(1e-11)[1:], 0.0, atol=1e-6)
    np.testing.assert_allclose(R.blend9(1 - 1e-11)[1:], [1, 0, 0, 0, 0], atol=1e-6)
    # peak of B' is 315/128 at tau = 1/2 (SmoothStep's docstring)
    assert R.blend9(0.5)[2] == pytest.approx(315 / 128)


def _jump(ref, t, eps=1e-9):
    return np.abs(stack(ref.sample(t + eps))[:, :3] - stack(ref.sample(t - eps))[:, :3]).max(axis=1)


@pytest.mark.parametrize("key", ["step", "circle", "circle_tangent", "figure8", "waypoints", "waypoints_uneven"])
def test_continuity_at_every_boundary(key):
    ref = build(key)
    if isinstance(ref, R.Waypoints):
        bounds = list(ref.knots_s)
    elif isinstance(ref, R.SmoothStep):
        bounds = [ref.t_start_s, ref.t_start_s + ref.duration_s]
    else:
        bounds = [0.0, ref.spin_up_s]
    for tb in bounds:
        jump = _jump(ref, float(tb))
        # a jump in the k-th derivative over 2 eps would be O(1); continuity leaves O(eps * next)
        assert np.all(jump < 1e-6), f"{key}: discontinuity {jump} at t = {tb}"


def test_no_spin_up_starts_with_a_velocity_step_as_documented():
    ref = make_reference("circle", spin_up_s=0.0, radius_m=1.0, omega_rad_s=0.5)
    assert _jump(ref, 0.0)[1] == pytest.approx(0.5, rel=1e-6)


def test_waypoints_pass_through_points_and_rest_at_ends():
    kw = KINDS["waypoints_uneven"]
    ref = make_reference("waypoints", **kw)
    for t, p in zip(ref.knots_s, kw["points_ned_m"]):
        np.testing.assert_allclose(ref.sample(float(t)).p, p, atol=1e-9)
    for t in (ref.knots_s[0], ref.knots_s[-1], ref.knots_s[0] - 1, ref.knots_s[-1] + 1):
        s = ref.sample(float(t))
        for v in (s.v, s.a, s.j, s.s):
            np.testing.assert_allclose(v, 0.0, atol=1e-8)
    assert ref.sample(float(ref.knots_s[2])).yaw_rad == pytest.approx(1.0)


def test_waypoint_durations_from_speed():
    ref = make_reference("waypoints", points_ned_m=[(0, 0, -1), (3, 4, -1), (3, 4, -1)], speed_m_s=2.5, min_segment_s=0.5)
    np.testing.assert_allclose(ref.durations_s, [2.0, 0.5])


def test_geometry_circle_and_figure8():
    c = make_reference("circle", radius_m=2.0, omega_rad_s=0.7, altitude_m=3.0, spin_up_s=1.0)
    np.testing.assert_allclose(c.sample(0.0).p, [0.0, 0.0, -3.0], atol=1e-12)  # starts at the hover point
    for t in np.linspace(1.0, 20.0, 17):
        s = c.sample(float(t))
        assert np.linalg.norm(s.p[:2] - c.center_ned_m[:2]) == pytest.approx(2.0)
        assert np.linalg.norm(s.v) == pytest.approx(2.0 * 0.7)  # full speed after the spin-up
        assert np.linalg.norm(s.a) == pytest.approx(2.0 * 0.7**2)  # centripetal R omega^2
    f = make_reference("figure8", amp_x_m=1.0, amp_y_m=0.5, omega_rad_s=1.0, spin_up_s=0.0)
    # crossing at the centre with speed omega sqrt(A^2 + 4 B^2) = sqrt(2)
    s = f.sample(math.pi)
    np.testing.assert_allclose(s.p[:2], 0.0, atol=1e-12)
    assert np.linalg.norm(s.v) == pytest.approx(math.sqrt(2.0))
    assert s.p[2] == -1.0


def test_step_end_values_and_hover():
    s = make_reference("step", start_ned_m=(0, 0, -1), end_ned_m=(2, -1, -2), t_start_s=1.0, duration_s=3.0)
    np.testing.assert_allclose(s.sample(0.5).p, [0, 0, -1])
    np.testing.assert_allclose(s.sample(4.0).p, [2, -1, -2])
    np.testing.assert_allclose(s.sample(2.5).v, np.array([2, -1, -1]) * (315 / 128) / 3.0)
    h = make_reference("hover")
    np.testing.assert_array_equal(h.sample(3.0).p, [0.0, 0.0, -1.0])


def test_samples_own_their_arrays():
    ref = make_reference("circle")
    a, b = ref.sample(3.0), ref.sample(3.0)
    assert not np.shares_memory(a.p, b.p)


@pytest.mark.parametrize("name, kw, match", [
    ("circle", {"radius_m": -1.0}, "radius_m must be > 0"),
    ("circle", {"radius_m": 0.0}, "radius_m must be > 0"),
    ("circle", {"omega_rad_s": 0.0}, "omega_rad_s must be nonzero"),
    ("circle", {"spin_up_s": -1.0}, "spin_up_s must be >= 0"),
    ("circle", {"heading": "sideways"}, "heading"),
    ("circle", {"altitude_m": float("nan")}, "altitude_m must be finite"),
    ("figure8", {"amp_y_m": -0.5}, "amp_y_m must be > 0"),
    ("step", {"duration_s": 0.0}, "duration_s must be > 0"),
    ("step", {"end_ned_m": (1, 2)}, "end_ned_m must have 3 components"),
    ("hover", {"p_ned_m": "abc"}, "p_ned_m"),
    ("waypoints", {"points_ned_m": [(0, 0, -1)]}, "at least 2 points"),
    ("waypoints", {"points_ned_m": [(0, 0), (1, 1)]}, r"shape \(2, 2\)"),
    ("waypoints", {"durations_s": [1.0, 2.0]}, "durations_s must have 4 entries"),
    ("waypoints", {"durations_s": [1.0, -2.0, 1.0, 1.0]}, "positive"),
    ("waypoints", {"speed_m_s": 0.0}, "speed_m_s must be > 0"),
    ("waypoints", {"yaws_rad": [0.0]}, "yaws_rad must have 5"),
    ("circle", {"radius": 1.0}, "unrecognized parameter.*'radius'"),
    ("spiral", {}, "unknown reference 'spiral'"),
])
def test_bad_arguments_raise_clear_errors(name, kw, match):
    with pytest.raises(ReferenceError, match=match):
        make_reference(name, **kw)
