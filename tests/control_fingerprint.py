"""Fingerprint of the four controllers and the desired-attitude kernel: bit-for-bit outputs.

``cases()`` runs a fixed, seeded set of evaluations through the public interfaces only
(``law``, ``step``, ``desired_attitude``, the offline simulator, the four-step continuous
integrator) and returns, per case, the keys it recorded and one float64 vector per key.
``tests/data/control_fingerprint.json`` holds the SHA-256 of each vector (and its first
values, to show a difference) as written by the code before the kernel interfaces were
rewritten; ``test_control_fingerprint.py`` holds today's code to it. A change of the maths
is a reason to rewrite the file (``python tests/control_fingerprint.py --write``); a change
of how the kernels are called is not.

Internals are recorded under their names, sorted; the old flag name ``nonfinite_input`` is
read as ``invalid_input`` (the one name every controller uses).
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np

DATA = Path(__file__).parent / "data" / "control_fingerprint.json"
HEAD = 8  # leading values kept per vector, to show where a difference is

_RENAMED = {"nonfinite_input": "invalid_input"}
_DA_RECORDED = {"invalid_input": "nonfinite"}  # DesiredAttitude's flag, under its recorded name


def _vec(x) -> np.ndarray:
    return np.asarray(x, dtype=float).ravel()


def _out_record(rec: dict, co, theta_dot=None, theta=None) -> None:
    """Append one ControlOutput (and theta_dot / theta) to the per-key lists in ``rec``."""
    fields = {"thrust_n": co.thrust_n, "torque_nm": co.torque_nm, "q_d": co.q_d,
              "omega_cmd_rad_s": co.omega_cmd_rad_s, "mu_d_m_s2": co.mu_d_m_s2}
    invalid = float(co.internals.get("invalid_input", co.internals.get("nonfinite_input", 0.0)))
    fields["invalid"] = invalid
    if invalid == 0.0:  # the safe output's internals are not part of the fingerprint
        for k, v in co.internals.items():
            fields["ctl." + _RENAMED.get(k, k)] = v
    if theta_dot is not None:
        fields["theta_dot"] = theta_dot
    if theta is not None:
        fields["theta"] = theta
    for k, v in fields.items():
        rec.setdefault(k, []).append(_vec(v))


def _random_inputs(rng, n, theta0, vehicle, n_bad):
    """n in-domain (state, ref, theta, thrust) tuples near hover, then n_bad invalid ones."""
    from sitl_ctl.frames import euler_to_q
    from sitl_ctl.records import ReferenceSample, VehicleState

    out = []
    for i in range(n):
        e = rng.normal(0.0, 0.25, 3)
        q = np.asarray(euler_to_q(float(e[0]), float(e[1]), float(e[2])), dtype=float)
        q = q * rng.uniform(0.98, 1.02)  # not exactly unit: the controllers normalise
        st = VehicleState(float(rng.uniform(0, 10)), rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3), q,
                          rng.normal(0, 0.5, 3))
        ref = ReferenceSample(st.t_s, rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3),
                              rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3), float(rng.uniform(-3, 3)),
                              float(rng.normal(0, 0.3)), float(rng.normal(0, 0.3)))
        if theta0.size:
            theta = theta0 * rng.uniform(0.5, 1.5, theta0.size) + rng.normal(0, 0.05, theta0.size)
            if theta0.size == 30:  # four-step: I_hat inside its band
                theta[27:] = np.abs(theta[27:])
            if theta0.size == 6:  # two-step: I_hat > 0
                theta[3:] = np.abs(theta[3:])
        else:
            theta = theta0.copy()
        thrust = None if i % 3 else float(vehicle.weight_n * rng.uniform(0.7, 1.3))
        out.append((st, ref, theta, thrust))
    for i in range(n_bad):  # non-finite or not a quaternion
        st, ref, theta, thrust = out[i]
        p = st.p_ned_m.copy()
        q = st.q.copy()
        which = i % 4
        if which == 0:
            p[1] = math.nan
        elif which == 1:
            q = q * 0.0
        elif which == 2:
            p[0] = math.inf
        out.append((VehicleState(st.t_s, p, st.v_ned_m_s, q, st.omega_rad_s), ref, theta,
                    math.nan if which == 3 else thrust))
    return out


def _variants():
    from sitl_ctl.control.registry import ControllerOptions

    E = ControllerOptions
    return [
        ("two-step", "2step-sampled", E()), ("two-step", "thesis-2step-sim", E()),
        ("two-step", "2step-sampled", E(yaw_mode="setpoint")),
        ("two-step", "thesis-2step-flight", E(derivatives="filtered")),
        ("two-step", "2step-sampled", E(adapt=False)),
        ("four-step", "4step-sampled", E()), ("four-step", "thesis-4step-sim", E()),
        ("four-step", "4step-sampled", E(yaw_mode="setpoint")),
        ("four-step", "thesis-4step-flight", E(derivatives="filtered")),
        ("four-step", "4step-sampled", E(adapt=False)),
        ("cascade", None, E()), ("cascade", None, E(yaw_mode="setpoint")),
        ("se3", None, E()), ("se3", None, E(yaw_mode="setpoint")),
    ]


def _law_and_step_cases(out: dict, kinds=None) -> None:
    from sitl_ctl.control.registry import build_controller
    from sitl_ctl.model.params import load_vehicle

    vehicle = load_vehicle()
    for vi, (kind, preset, opts) in enumerate(_variants()):
        if kinds and kind not in kinds:
            continue
        name = f"{kind}|{preset}|{opts.yaw_mode}|{opts.derivatives}|adapt={opts.adapt}"
        rng = np.random.default_rng(1000 + vi)
        ctl = build_controller(kind, vehicle, preset, opts)
        theta0 = np.array(ctl.theta, dtype=float)
        # law: pure evaluations on random inputs (no state carried)
        rec: dict = {}
        for st, ref, theta, thrust in _random_inputs(rng, 300, theta0, vehicle, 12):
            co, thd = ctl.law(st.t_s, st, ref, theta, thrust)
            _out_record(rec, co, thd)
        out["law|" + name] = rec
        # step: a sequence on a drifting state, the shell's estimates and filters carried
        ctl = build_controller(kind, vehicle, preset, opts)
        seq = _random_inputs(rng, 200, theta0, vehicle, 6)
        ctl.reset(seq[0][0], seq[0][1])
        rec = {}
        for k, (st, ref, _, thrust) in enumerate(seq[:150] + seq[200:] + seq[150:200]):
            from sitl_ctl.records import VehicleState

            st = VehicleState(0.01 * k, st.p_ned_m, st.v_ned_m_s, st.q, st.omega_rad_s)
            thrust = None if kind in ("cascade", "se3") or k % 50 < 25 else thrust
            co = ctl.step(0.01 * k, st, ref, 0.01, thrust)
            _out_record(rec, co, theta=np.array(ctl.theta, dtype=float))
        out["step|" + name] = rec


def _attitude_cases(out: dict) -> None:
    from sitl_ctl.control.attitude import desired_attitude

    rng = np.random.default_rng(7)
    rec: dict = {}
    for i in range(600):
        mu = rng.normal(0, 4.0, 3)
        if i % 7 == 0:
            mu[2] = 9.81 + abs(mu[2])  # the Assumption-1 guard
        md, mdd = rng.normal(0, 2.0, 3), rng.normal(0, 2.0, 3)
        ug = None if i % 2 else float(rng.uniform(0.0, 14.0))
        da = desired_attitude(mu, md, mdd, 9.81, ug, float(rng.uniform(-3, 3)), float(rng.normal(0, 0.5)),
                              float(rng.normal(0, 0.5)), bool(i % 4 < 2), math.radians(float(rng.uniform(20, 80))))
        for k, v in da._asdict().items():
            rec.setdefault(_DA_RECORDED.get(k, k), []).append(_vec(v))
    out["desired_attitude"] = rec


def _sim_key(k: str) -> str:
    if k.startswith("ctl.") and k[4:] in _RENAMED:
        return "ctl." + _RENAMED[k[4:]]
    return k


def _closed_loop_cases(out: dict) -> None:
    from sitl_ctl.control.registry import ControllerOptions
    from sitl_ctl.sim.closed_loop import SimConfig, simulate

    configs = [(k, SimConfig(controller=k, reference="circle", duration_s=3.0))
               for k in ("two-step", "four-step", "cascade", "se3")]
    configs.append(("two-step-pilot-yaw", SimConfig(controller="two-step", reference="circle", duration_s=3.0,
                                                    thrust="pilot", options=ControllerOptions(yaw_mode="setpoint"))))
    configs.append(("four-step-filtered", SimConfig(controller="four-step", preset="thesis-4step-flight",
                                                    reference="circle", duration_s=3.0,
                                                    options=ControllerOptions(derivatives="filtered"))))
    for name, cfg in configs:
        res = simulate(cfg)
        rec = {}
        for k, v in res.arrays.items():
            a = np.asarray(v)
            if a.dtype.kind in "fiub":
                rec[_sim_key(k)] = [_vec(a)]
        out["sim|" + name] = rec


def _continuous_four_step(out: dict) -> None:
    from sitl_ctl.control.registry import ControllerOptions, build_controller
    from sitl_ctl.model.params import load_vehicle

    from sitl_ctl.sim.continuous import simulate_four_step_rk4 as run
    vehicle = load_vehicle()
    ctl = build_controller("four-step", vehicle, "thesis-4step-sim", ControllerOptions(mode="continuous"))
    x0 = np.zeros(13)
    x0[6] = 1.0
    x0[0:3] = [0.02, -0.01, 0.01]
    log, x, th, ok = run(ctl, x0, 0.6, 1e-4, log_every=10, step_from=[0, 0, 0], step_to=[0.3, -0.2, -0.1],
                         step_t0_s=0.1, step_duration_s=0.4, inertia_after=[0.01, 0.01, 0.02], t_jump_s=0.3)
    rec = {k: [_vec(v)] for k, v in log.items()}
    rec["x_end"] = [_vec(x)]
    rec["theta_end"] = [_vec(th)]
    rec["ok"] = [_vec(float(ok))]
    out["rk4|four-step"] = rec


def cases(include_sim: bool = True) -> dict[str, dict[str, np.ndarray]]:
    raw: dict = {}
    _law_and_step_cases(raw)
    _attitude_cases(raw)
    _continuous_four_step(raw)
    if include_sim:
        _closed_loop_cases(raw)
    return {case: {k: np.concatenate(v) for k, v in rec.items()} for case, rec in raw.items()}


def digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype=np.float64).tobytes()).hexdigest()


def write(path: Path = DATA) -> None:
    data = cases()
    doc = {case: {k: [digest(v), int(v.size), [float(x) for x in v[:HEAD]]] for k, v in sorted(rec.items())}
           for case, rec in data.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=0, sort_keys=True) + "\n")


def load(path: Path = DATA) -> dict[str, dict[str, tuple[str, np.ndarray, int]]]:
    doc = json.loads(path.read_text())
    return {c: {k: (sha, np.array(head, dtype=float), n) for k, (sha, n, head) in rec.items()}
            for c, rec in doc.items()}


if __name__ == "__main__":
    if "--write" in sys.argv:
        write()
        print(f"wrote {DATA}")
