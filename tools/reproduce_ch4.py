#!/usr/bin/env python3
"""Reproduce thesis chapter 4 in simulation, and print what holds.

Runs, through ``sitl_ctl.sim.closed_loop.simulate`` (nothing here re-implements the loop):

  a) 4.2.1 / 4.3.2 convergence: the thesis's *simulation* presets (thesis-4step-sim,
     thesis-2step-sim) from an initial position offset and on a smooth 1 m step, in
     ``continuous`` mode (controller law evaluated at every stage of the integrator and its
     adaptive states integrated with the plant, as the thesis's Matlab ODE runs did);
  b) 4.4 adaptive performance: the plant's inertia jumps from (6.47e-3, 6.47e-3, 12.75e-3)
     kg m^2 to (2, 2, 2) (four-step, 4.4.1) or (0.07, 0.07, 0.12) (two-step, 4.4.2), with and
     without adaptation (ControllerOptions(adapt=False)), in the cases the thesis leaves
     open: hovering settled, from rest while still converging from an offset, during a step,
     during a circle; in continuous mode and (the thesis presets) sampled at 100 Hz;
  c) the sampled presets (2step-sampled, 4step-sampled, 4step-sampled-wide) at 100 Hz ZOH
     through the App. G mixer on the same scenarios.

Every row prints the exact SimConfig (the fields that differ from SimConfig's defaults; all
other fields are the defaults of sitl_ctl/sim/closed_loop.py at the commit that ran it).

Columns: max and final position error (m), max position error after the jump (m), max tilt
(deg), max |omega| after the jump (rad/s), diverged (with the simulator's reason), final
I_hat (kg m^2). I_hat is the controller's adaptive *gain* in the torque law ((4.78) /
(4.122)); with these gains it is driven to tens of times the true inertia by the stiff
transient, so it is never a measurement of inertia.

    .venv/bin/python tools/reproduce_ch4.py --quick            # CI-sized
    .venv/bin/python tools/reproduce_ch4.py --out docs/chapter4.md --jobs 2

Progress goes to stderr; the Markdown goes to stdout and, with --out, to the file.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from sitl_ctl.control.registry import ControllerOptions
from sitl_ctl.metrics import tilt_deg
from sitl_ctl.sim.closed_loop import SimConfig, simulate

# Section 4.4's inertias (kg m^2)
I_NOMINAL = (6.47e-3, 6.47e-3, 12.75e-3)
I_JUMP = {"four-step": (2.0, 2.0, 2.0), "two-step": (0.07, 0.07, 0.12)}  # 4.4.1, 4.4.2
THESIS_SIM = {"four-step": "thesis-4step-sim", "two-step": "thesis-2step-sim"}
SAMPLED = {"four-step": ("4step-sampled", "4step-sampled-wide"), "two-step": ("2step-sampled",)}

# A run "converged" when it did not diverge and its final position error is below this.
CONVERGED_M = 0.01
# ... and "lost control" when it diverged (simulator: non-finite or > 50 m) or tilted past this.
LOST_TILT_DEG = 90.0

HOVER = dict(p_ned_m=(0.0, 0.0, -1.0))
STEP = dict(start_ned_m=(0.0, 0.0, -1.0), end_ned_m=(1.0, 0.0, -1.0), t_start_s=0.5, duration_s=2.0)
CIRCLE = dict(radius_m=1.0, omega_rad_s=0.5)  # 2 s spin-up (Circle default), starts at the hover point


@dataclass(frozen=True)
class Scenario:
    name: str  # table label
    reference: str
    reference_kwargs: dict = field(default_factory=dict)
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration_s: float = 2.0
    jump_s: float | None = None  # time of the inertia change; None: no change
    sampled_duration_s: float | None = None  # longer in sampled mode (cheap there); None: duration_s


def scenarios(quick: bool) -> dict[str, Scenario]:
    """Named scenarios. --quick cuts the durations (and the circle's jump time)."""
    q = quick
    return {
        "conv-offset": Scenario("hover, 5 cm initial offset", "hover", HOVER, (0.05, 0.0, 0.0), 0.5 if q else 20.0),
        "conv-step": Scenario("1 m smooth step (0.5-2.5 s), from rest", "step", STEP, duration_s=1.5 if q else 5.0,
                              sampled_duration_s=None if q else 10.0),
        "jump-settled": Scenario("hover settled (zero error), jump at 0.5 s", "hover", HOVER,
                                 duration_s=1.0 if q else 2.0, jump_s=0.5, sampled_duration_s=None if q else 10.0),
        "jump-offset": Scenario("from rest, 5 cm offset, jump at 0.05 s (converging)", "hover", HOVER,
                                (0.05, 0.0, 0.0), 0.5 if q else 10.0, 0.05, None if q else 20.0),
        "jump-step": Scenario("step in progress, jump at 1.5 s (mid-step)", "step", STEP,
                              duration_s=2.0 if q else 5.0, jump_s=1.5, sampled_duration_s=None if q else 15.0),
        "jump-circle": Scenario("circle R 1 m, 0.5 rad/s, jump at %g s" % (2.5 if q else 5.0), "circle", CIRCLE,
                                duration_s=3.0 if q else 15.0, jump_s=2.5 if q else 5.0,
                                sampled_duration_s=None if q else 20.0),
        # A further case: entering the circle at full speed (a 0.5 m/s velocity step at
        # t = 0, spin_up_s = 0) excites the stiff transient that lifts I_hat.
        "jump-circle0": Scenario("circle R 1 m, 0.5 rad/s, no spin-up (velocity step at 0), jump at %g s"
                                 % (2.5 if q else 5.0), "circle", dict(CIRCLE, spin_up_s=0.0),
                                 duration_s=3.0 if q else 8.0, jump_s=2.5 if q else 5.0,
                                 sampled_duration_s=None if q else 20.0),
    }


def make_config(controller: str, preset: str, sc: Scenario, mode: str, adapt: bool = True,
                solver: str = "LSODA", inertia_after: tuple[float, float, float] | None = None) -> SimConfig:
    """The SimConfig of one row. Continuous runs use scipy's LSODA (stiff-capable, adaptive
    step; the four-step 4.2.1 set needs RK4 at <= 5e-6 s, 13x slower here for the same
    result to 7 digits on a 0.1 s probe)."""
    duration = sc.sampled_duration_s if mode == "sampled" and sc.sampled_duration_s else sc.duration_s
    kw: dict[str, Any] = dict(controller=controller, preset=preset, reference=sc.reference,
                              reference_kwargs=dict(sc.reference_kwargs), duration_s=duration,
                              initial_offset_ned_m=sc.offset_ned_m, mode=mode,
                              options=ControllerOptions(adapt=adapt))
    if mode == "continuous":
        kw.update(continuous_solver=solver, continuous_rtol=1e-6, continuous_atol=1e-9)
    if sc.jump_s is not None:
        kw["inertia_change"] = (sc.jump_s,) + tuple(inertia_after or I_JUMP[controller])
    return SimConfig(**kw)


_DEFAULTS = SimConfig()


def config_text(cfg: SimConfig) -> str:
    """SimConfig(...) with only the fields that differ from the defaults: exact and short."""
    parts = []
    for f in fields(SimConfig):
        v = getattr(cfg, f.name)
        if v != getattr(_DEFAULTS, f.name):
            if isinstance(v, ControllerOptions):
                d = [f"{g.name}={getattr(v, g.name)!r}" for g in fields(ControllerOptions)
                     if getattr(v, g.name) != getattr(ControllerOptions(), g.name)]
                v = f"ControllerOptions({', '.join(d)})"
                parts.append(f"{f.name}={v}")
            else:
                parts.append(f"{f.name}={v!r}")
    return "SimConfig(" + ", ".join(parts) + ")"


def i_hat_series(arrays: dict[str, np.ndarray], controller: str) -> np.ndarray | None:
    a = arrays.get("ctl.I_hat")
    if a is None and "ctl.theta" in arrays:
        th = arrays["ctl.theta"]
        a = th[:, 27:30] if controller == "four-step" else th[:, 3:6]
    return a


def run_row(cfg: SimConfig) -> dict[str, Any]:
    """simulate(cfg) and the row's numbers (computed from the logged arrays)."""
    t0 = time.perf_counter()
    try:
        res = simulate(cfg)
    except Exception as exc:  # noqa: BLE001 - a failed row is reported, the rest still run
        return dict(config=cfg, error=f"{type(exc).__name__}: {exc}", wall_s=time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    a, s = res.arrays, res.summary
    t = a["t_s"]
    err = np.linalg.norm(a["p_d"] - a["true_p_ned_m"], axis=1)
    tilt = tilt_deg(a["true_q"])
    w = np.linalg.norm(a["true_omega_rad_s"], axis=1)
    after = t >= (cfg.inertia_change[0] if cfg.inertia_change else 0.0)

    def nmax(x):
        x = x[np.isfinite(x)]
        return float(x.max()) if x.size else math.nan

    ih = i_hat_series(a, cfg.controller)
    ih_final = None
    if ih is not None:
        ok = np.all(np.isfinite(ih), axis=1)
        if ok.any():
            ih_final = ih[np.nonzero(ok)[0][-1]].tolist()
    diverged = bool(s["diverged"])
    max_tilt = nmax(tilt)
    final = float(err[-1]) if len(err) and math.isfinite(err[-1]) else math.nan
    return dict(config=cfg, wall_s=wall, simulated_s=float(t[-1]) if len(t) else 0.0,
                max_err=nmax(err), final_err=final, max_err_after=nmax(err[after]) if after.any() else math.nan,
                max_tilt=max_tilt, lost=diverged or not math.isfinite(max_tilt) or max_tilt >= LOST_TILT_DEG,
                max_w_after=nmax(w[after]) if after.any() else math.nan,
                diverged=diverged, reason=s.get("diverged_reason"), i_hat=ih_final,
                converged=(not diverged) and math.isfinite(final) and final < CONVERGED_M,
                saturation=float(s.get("saturation_fraction") or 0.0))


def _fmt(x: float, nd: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    if x != 0 and (abs(x) < 10 ** -nd or abs(x) >= 1e4):
        return f"{x:.2e}"
    return f"{x:.{nd}f}".rstrip("0").rstrip(".") if "." in f"{x:.{nd}f}" else f"{x:.{nd}f}"


def table(rows: list[dict], with_jump: bool) -> str:
    head = ["#", "controller", "preset", "mode", "scenario", "adapt", "max err m", "final err m"]
    if with_jump:
        head += ["max err after jump m", "max |ω| after jump rad/s"]
    head += ["max tilt °", "sat. frac", "diverged", "lost control (diverged or tilt ≥ 90°)", "converged (final < 1 cm)", "final Î (adaptive gain) kg m²", "sim s", "wall s"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        c: SimConfig = r["config"]
        base = [str(r["id"]), c.controller, c.preset, c.mode, r["scenario"], "yes" if c.options.adapt else "**no**"]
        if "error" in r:
            out.append("| " + " | ".join(base + [f"error: {r['error']}"] + [""] * (len(head) - len(base) - 1)) + " |")
            continue
        vals = [_fmt(r["max_err"], 4), _fmt(r["final_err"], 4)]
        if with_jump:
            vals += [_fmt(r["max_err_after"], 4), _fmt(r["max_w_after"], 2)]
        div = "**yes**: " + str(r["reason"]) if r["diverged"] else "no"
        ih = "(" + ", ".join(f"{v:.3g}" for v in r["i_hat"]) + ")" if r["i_hat"] else "–"
        vals += [_fmt(r["max_tilt"], 2), _fmt(r["saturation"], 3), div, "**yes**" if r["lost"] else "no",
                 "yes" if r["converged"] else "no", ih,
                 _fmt(r["simulated_s"], 2), _fmt(r["wall_s"], 1)]
        out.append("| " + " | ".join(base + vals) + " |")
    return "\n".join(out)


def config_list(rows: list[dict]) -> str:
    return "\n".join(f"{r['id']}. `{config_text(r['config'])}`" for r in rows)


JUMP_KEYS = ("jump-settled", "jump-offset", "jump-step", "jump-circle", "jump-circle0")
# Too slow in continuous mode for the budget (measured: see docs/chapter4.md); --quick also
# skips the two-step one (391 s of wall time in the full run, 151 s even at 3 s).
CONTINUOUS_SKIP = {"four-step": ("jump-circle0",)}


def plan(quick: bool) -> list[tuple[str, str, str, dict]]:
    """(section, scenario key, label, SimConfig kwargs) for every row, in table order."""
    sc = scenarios(quick)
    rows: list[tuple[str, Any, str]] = []
    for ctl in ("two-step", "four-step"):
        for key in ("conv-offset", "conv-step"):
            rows.append(("a", sc[key], make_config(ctl, THESIS_SIM[ctl], sc[key], "continuous")))
    for mode in ("continuous", "sampled"):
        for ctl in ("two-step", "four-step"):
            for key in JUMP_KEYS:
                skip = CONTINUOUS_SKIP.get(ctl, ()) + (("jump-circle0",) if quick else ())
                if key in skip and mode == "continuous":
                    continue
                for adapt in (True, False):
                    rows.append(("b", sc[key], make_config(ctl, THESIS_SIM[ctl], sc[key], mode, adapt)))
    for ctl in ("two-step", "four-step"):
        for preset in SAMPLED[ctl]:
            for key in ("conv-offset", "conv-step") + JUMP_KEYS:
                for adapt in ((True, False) if sc[key].jump_s is not None else (True,)):
                    rows.append(("c", sc[key], make_config(ctl, preset, sc[key], "sampled", adapt)))
    # 4step-sampled-wide was tuned for the two-step's 10x jump; (2, 2, 2) is beyond the mixer
    for key in ("jump-step", "jump-circle"):
        s10 = replace(sc[key], name=sc[key].name + ", jump to (0.07, 0.07, 0.12)")
        for adapt in (True, False):
            rows.append(("c", s10, make_config("four-step", "4step-sampled-wide", s10, "sampled", adapt,
                                                inertia_after=I_JUMP["two-step"])))
    # d) seed sweep of the step-in-progress case: seeded initial offset and jump time
    for ctl, preset, mode in (("two-step", THESIS_SIM["two-step"], "continuous"),
                              ("four-step", THESIS_SIM["four-step"], "continuous"),
                              ("two-step", "2step-sampled", "sampled"),
                              ("four-step", "4step-sampled", "sampled"),
                              ("four-step", "4step-sampled-wide", "sampled")):
        for seed in range((1 if mode == "continuous" else 2) if quick else 4):
            sp = perturbed(sc["jump-step"], seed, quick)
            for adapt in (True, False):
                rows.append(("d", sp, make_config(ctl, preset, sp, mode, adapt)))
    # ... and the wide preset on the jump it was tuned for (10x, the two-step's of 4.4.2)
    for seed in range(2 if quick else 4):
        sp = perturbed(sc["jump-step"], seed, quick)
        sp = replace(sp, name=sp.name + ", jump to (0.07, 0.07, 0.12)")
        for adapt in (True, False):
            rows.append(("d", sp, make_config("four-step", "4step-sampled-wide", sp, "sampled", adapt,
                                              inertia_after=I_JUMP["two-step"])))
    return rows


def perturbed(sc: Scenario, seed: int, quick: bool = False) -> Scenario:
    """``sc`` with a seeded initial offset (uniform direction, 1-3 cm) and jump time (+-0.5 s)."""
    rng = np.random.default_rng(seed)
    d = rng.standard_normal(3)
    off = tuple(float(v) for v in d / np.linalg.norm(d) * rng.uniform(0.01, 0.03))
    jump = float(sc.jump_s + rng.uniform(-0.5, 0.5))
    return replace(sc, name=f"step in progress, seed {seed}: offset {np.linalg.norm(off) * 100:.1f} cm, "
                            f"jump at {jump:.2f} s", offset_ned_m=off, jump_s=jump,
                   duration_s=2.0 if quick else 6.0)


BEGIN, END = "<!-- BEGIN GENERATED (tools/reproduce_ch4.py) -->", "<!-- END GENERATED -->"


def write_generated(path: str, text: str) -> None:
    """Write ``text`` into ``path`` between the BEGIN/END markers if the file has them (the
    hand-written discussion around them is kept), else the whole file."""
    old = ""
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            old = f.read()
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        new = head + BEGIN + "\n" + text + END + tail
    else:
        new = text
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(new)
    os.replace(tmp, path)


def _git_head() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(os.path.abspath(__file__)), timeout=10).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs (CI-sized checks)")
    ap.add_argument("--out", metavar="FILE", help="also write the Markdown tables to FILE")
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes; default 1)")
    ap.add_argument("--only", choices=("a", "b", "c", "d"), action="append",
                    help="run only these sections (repeatable)")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error("--jobs must be >= 1")
    rows_plan = [r for r in plan(args.quick) if not args.only or r[0] in args.only]
    t_start = time.perf_counter()
    results: list[dict] = []
    n = len(rows_plan)
    cfgs = [c for _, _, c in rows_plan]
    if args.jobs == 1:
        it = map(run_row, cfgs)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=args.jobs)
        it = pool.map(run_row, cfgs)
    try:
        for i, ((sect, sc, cfg), r) in enumerate(zip(rows_plan, it), 1):
            r.update(id=i, section=sect, scenario=sc.name)
            results.append(r)
            state = r.get("error") or (f"diverged ({r['reason']})" if r["diverged"] else
                                       f"final err {r['final_err']:.2e} m")
            print(f"[{i}/{n}] {sect} {cfg.controller} {cfg.preset} {cfg.mode} {sc.name} adapt={cfg.options.adapt}: "
                  f"{state}, wall {r['wall_s']:.1f} s (total {time.perf_counter() - t_start:.0f} s)",
                  file=sys.stderr, flush=True)
    finally:
        if pool is not None:
            pool.shutdown()
    total = time.perf_counter() - t_start
    cmd = "tools/reproduce_ch4.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = [f"<!-- generated by: python {cmd} (commit {_git_head()}, "
          f"{platform.node()}, total wall {total:.0f} s, jobs {args.jobs}) -->", ""]
    titles = {"a": "a) 4.2.1 / 4.3.2: the thesis's simulation presets converge (continuous mode)",
              "b": "b) 4.4: inertia jump, thesis simulation presets, with and without adaptation",
              "c": "c) the sampled presets at 100 Hz (ZOH, App. G mixer) on the same scenarios",
              "d": "d) seed sweep: step in progress with a seeded initial offset and jump time"}
    for sect in ("a", "b", "c", "d"):
        rs = [r for r in results if r["section"] == sect]
        if not rs:
            continue
        md += [f"### {titles[sect]}", "", table(rs, with_jump=sect != "a"), "", "SimConfig of each row "
               "(fields that differ from `SimConfig()`'s defaults):", "", config_list(rs), ""]
    md.append(f"Total wall time {total:.0f} s ({'--quick' if args.quick else 'full'} run, --jobs {args.jobs}).")
    text = "\n".join(md) + "\n"
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        write_generated(args.out, text)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
