"""Helpers shared by several test files (imported as ``from helpers import ...``; pytest puts
tests/ on sys.path, as for _wall_limit.py)."""
import math

import numpy as np

from sitl_ctl.model.dynamics import Plant


def fly_sampled(vehicle, ctl, ref_traj, seconds, rate_hz=100.0, x0=None, thrust_n=None, jump=None,
                stop_on_divergence=False):
    """Fly ``ctl`` sampled (ZOH) at ``rate_hz`` on the plant, 5 RK4 substeps per tick.

    Returns (position errors, tilts in deg, ControlOutputs, plant). ``jump = (t, inertia)``
    changes the plant's inertia at t; ``stop_on_divergence`` ends the flight at the first
    non-finite state or a position error > 20 m.
    """
    plant = Plant(vehicle, x0)
    dt = 1.0 / rate_hz
    ctl.reset(plant.state(), ref_traj.sample(0.0))
    errs, tilts, outs = [], [], []
    for k in range(int(seconds * rate_hz)):
        t = k * dt
        if jump is not None and abs(t - jump[0]) < 0.5 * dt:
            plant.set_inertia(jump[1])
        s, r = plant.state(), ref_traj.sample(t)
        co = ctl.step(t, s, r, dt, thrust_n)
        outs.append(co)
        plant.step_wrench(dt / 5, co.thrust_n, co.torque_nm, n_steps=5)
        errs.append(np.linalg.norm(r.p - s.p_ned_m))
        q = plant.x[6:10]
        tilts.append(math.degrees(math.acos(min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)))))
        if stop_on_divergence and (not np.all(np.isfinite(plant.x)) or errs[-1] > 20):
            break
    return np.array(errs), np.array(tilts), outs, plant


def replay_events(pipeline, events):
    """Run recorded events through a pipeline: ("rx", t, msg) feeds it, ("tick", t, _) ticks
    it; the messages each tick produced, in order (the replay engine's recorded mode,
    written out plainly for a test to check the engine's rule against)."""
    produced = []
    for kind, t, msg in events:
        if kind == "rx":
            pipeline.on_message(t, msg)
        elif kind == "tick":
            produced.extend(pipeline.tick(t).messages)
        else:
            raise ValueError(f"unknown event kind {kind!r}")
    return produced


def assert_same_row(a: dict, b: dict) -> None:
    """Two log rows with the same keys in the same order, each value of the same type and the
    same bits (arrays: dtype, shape and values, NaN equal to NaN)."""
    assert list(a) == list(b)
    for k in a:
        va, vb = a[k], b[k]
        assert type(va) is type(vb), k
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and va.shape == vb.shape and np.array_equal(va, vb, equal_nan=True), k
        else:
            assert va == vb or (va != va and vb != vb), k
