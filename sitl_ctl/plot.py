"""The thesis's figure set as PNG files, from any run log (simulation, flight or replay).

``plot_run(arrays, meta, out_dir)`` reads RunLog arrays (key names in ``sitl_ctl.runlog``)
and writes one PNG per figure it has data for:

    tracking.png            desired beside actual position, per axis      Figs 4.10, 4.13, 4.18
    tracking_error.png      P_d - P per axis and its norm                 Figs 4.11, 4.19
    positions.png           position (truth and estimate) per axis        Fig 4.5
    velocities.png          V, V_d                                        Fig 4.6
    accelerations.png       V', V_d', mu_d                                Fig 4.7
    euler.png               roll, pitch, yaw of Q (2.29) and of Q_d       Fig 4.8
    angular_velocities.png  omega and the rate command omega_alpha        Fig 4.9
    attitude_compare.png    our attitude beside the autopilot's (replay)  --
    attitude_accuracy.png   replay --estimator ecf: our attitude's error against the
                            autopilot's and SIMSTATE, the autopilot's against SIMSTATE
                            (plot_attitude_accuracy, from replay/accuracy.py) --
    commands.png            thrust, torque, PWM (replayed beside recorded)--
    stick_commands.png      what the output mode sent (cmd.*: sticks, rates) --
    replayed_vs_recorded.png a replay's commands beside the session's        --
    adaptive.png            I_hat (4.119), delta_hat (4.115)              4.4
    nn_weights.png          NN weights rho_hat, one panel per network     Figs 4.1-4.3
    lyapunov.png            V (4.124) when the controller logs it         --
    estimator.png           est.* internals                               --
    loop_timing.png         loop.* (period, jitter, latency) in ms        --

A figure whose keys are missing (or all NaN) is skipped; a log with no rows is an error.
Matplotlib is driven through its object API and the Agg canvas (no pyplot, no global
backend switch), so plotting is safe from any thread and never opens a window.

Extra keys used here besides the RunLog docstring's (written by the replay):
``ap.q``/``ap.euler_rad``/``ap.omega_rad_s`` the autopilot's own attitude estimate
(ATTITUDE / ATTITUDE_QUATERNION), ``rec.<key>`` what the log recorded as commanded.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

# Longest series drawn per line; longer ones are strided (a 10-min log at 400 Hz is 240k rows).
MAX_POINTS = 40_000

AXES_NED = ("x north", "y east", "z down")
AXES_BODY = ("x (roll axis)", "y (pitch axis)", "z (yaw axis)")
EULER = ("roll φ", "pitch θ", "yaw ψ")
MOTORS = ("1 FR", "2 BL", "3 FL", "4 BR")  # ArduCopter QUAD/X numbering (mixer.py)
NETWORKS = ("roll network (Fig 4.1)", "pitch network (Fig 4.2)", "yaw network (Fig 4.3)")

# meta keys named in the title, in this order (whatever of them the run has)
_TITLE_KEYS = ("kind", "source", "controller", "preset", "gains", "trajectory", "reference", "estimator",
               "output", "mode", "time_base", "world", "vehicle", "rate_hz", "seed", "end_reason")


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


def _present(arrays: Mapping[str, np.ndarray], key: str) -> np.ndarray | None:
    """The array under ``key`` as float64 with rows on axis 0, or None if absent/all NaN."""
    if key not in arrays:
        return None
    a = np.asarray(arrays[key], dtype=float)
    if a.size == 0 or not np.isfinite(a).any():
        return None
    return a


def _cols(a: np.ndarray, n: int) -> np.ndarray:
    """Rows x n columns view (a 1-D array is one column)."""
    a = a.reshape(len(a), -1)
    return a[:, :n]


def _euler_from_q(q: np.ndarray) -> np.ndarray:
    """(2.29), vectorised: roll, pitch, yaw (rad) of scalar-first unit quaternions."""
    from sitl_ctl.frames import q_to_euler_rows  # here, as runlog below: importing plot stays light

    return q_to_euler_rows(q)


def _euler(arrays: Mapping[str, np.ndarray], prefix: str = "") -> np.ndarray | None:
    e = _present(arrays, prefix + "euler_rad")
    if e is not None:
        return _cols(e, 3)
    q = _present(arrays, prefix + "q")
    return _euler_from_q(_cols(q, 4)) if q is not None else None


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, Mapping):
        items = [f"{k}={_fmt_value(x)}" for k, x in list(v.items())[:6]]
        return "{" + ", ".join(items) + (", …" if len(v) > 6 else "") + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt_value(x) for x in list(v)[:6]) + (", …" if len(v) > 6 else "") + "]"
    return str(v)


def run_title(meta: Mapping[str, Any]) -> str:
    """One or two lines naming the run from its metadata (controller, gains, trajectory ...)."""
    # fly sessions keep their configuration under "pipeline", the simulator under "config"
    flat = dict(meta)
    for sub in ("pipeline", "config"):
        if isinstance(meta.get(sub), Mapping):
            for k, v in meta[sub].items():
                flat.setdefault(k, v)
    meta = flat
    if meta.get("gains") is None and meta.get("controller"):
        meta["gains"] = "default"
    name = meta.get("name") or meta.get("run") or meta.get("log") or "run"
    parts = [f"{k}: {_fmt_value(meta[k])}" for k in _TITLE_KEYS if k in meta and meta[k] not in (None, "")]
    line = "   ".join(parts)
    if len(line) > 110:  # wrap once at a separator so a long gains table stays inside the figure
        cut = line.rfind("   ", 0, 110)
        if cut > 0:
            line = line[:cut] + "\n" + line[cut + 3:]
        if len(line) > 230:
            line = line[:229] + "…"
    return f"{name}\n{line}" if line else str(name)


# Smallest y-span drawn per unit: a flat trace shows as flat at a readable scale instead
# of matplotlib zooming into rounding noise with an offset label ("1e-8+5.764e-1").
_MIN_SPAN = {"m": 0.05, "m/s": 0.05, "m/s²": 0.1, "deg": 0.5, "deg/s": 1.0, "µs": 5.0, "N": 0.1,
             "N·m": 0.002, "ms": 0.05, "rad/s": 0.02, "m)": 0.05}


def _readable_limits(ax) -> None:
    if ax.get_yscale() != "linear":
        return
    ax.ticklabel_format(axis="y", useOffset=False)
    label = ax.get_ylabel()
    unit = label[label.rfind("(") + 1:label.rfind(")")] if "(" in label else ""
    span = _MIN_SPAN.get(unit)
    lo, hi = ax.get_ylim()
    if span is None:
        span = max(abs(lo), abs(hi), 1e-12) * 1e-3  # unitless: at least 0.1 % of the level
    if hi - lo < span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - 0.5 * span, mid + 0.5 * span)


class _Figure:
    """A column of subplots sharing the time axis, saved through the Agg canvas."""

    def __init__(self, title: str, rows: int, height_per_row: float = 2.1):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.fig = Figure(figsize=(10.0, 1.3 + height_per_row * rows), dpi=110)
        FigureCanvasAgg(self.fig)
        self.axes = self.fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
        self.fig.suptitle(title, fontsize=10)

    def save(self, path: Path, xlabel: str = "time since start (s)") -> Path:
        self.axes[-1].set_xlabel(xlabel)
        for ax in self.axes:
            ax.grid(True, alpha=0.35)
            _readable_limits(ax)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="upper right", fontsize=7, framealpha=0.8,
                          ncol=min(5, len(ax.get_legend_handles_labels()[0])))
        self.fig.tight_layout()
        self.fig.savefig(path)
        return path


class _Plotter:
    def __init__(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], out_dir: Path):
        t = _present(arrays, "t_s")
        if t is None or len(t) == 0:
            raise ValueError("run log is empty: no rows under 't_s' (nothing was logged, or not a run log)")
        self.arrays = arrays
        self.meta = meta
        self.out_dir = out_dir
        self.n = len(t)
        stride = max(1, math.ceil(self.n / MAX_POINTS))
        self.idx = np.arange(0, self.n, stride)
        self.t = (t - t[np.isfinite(t)][0])[self.idx]
        self.title = run_title(meta)
        self.written: list[Path] = []

    def get(self, key: str, ncol: int | None = None) -> np.ndarray | None:
        a = _present(self.arrays, key)
        if a is None or len(a) != self.n:
            return None
        a = a.reshape(self.n, -1)
        return (a[:, :ncol] if ncol else a)[self.idx]

    def line(self, ax, y, label, style="-", **kw) -> None:
        if y is not None:
            ax.plot(self.t, y, style, label=label, linewidth=kw.pop("lw", 1.1), **kw)

    def figure(self, name: str, what: str, rows: int, draw: Callable[[Sequence], bool],
               xlabel: str = "time since start (s)", height_per_row: float = 2.1) -> None:
        fig = _Figure(f"{what} — {self.title}", rows, height_per_row)
        if draw(fig.axes):
            self.written.append(fig.save(self.out_dir / name, xlabel))

    # --- per-axis "actual vs desired" family (Figs 4.5-4.10) -----------------------------

    def per_axis(self, name: str, what: str, series: list[tuple[str, np.ndarray | None, str]],
                 axis_names: Sequence[str], unit: str, scale: float = 1.0) -> None:
        series = [(lbl, y, st) for lbl, y, st in series if y is not None]
        if not series:
            return

        def draw(axes):
            for i, ax in enumerate(axes):
                for lbl, y, st in series:
                    if y.shape[1] > i:
                        self.line(ax, y[:, i] * scale, lbl, st)
                ax.set_ylabel(f"{axis_names[i]} ({unit})")
            return True

        self.figure(name, what, len(axis_names), draw)


def plot_run(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None, out_dir: str | Path) -> list[Path]:
    """Write the figure set for one run log; return the PNG paths written (skipped ones absent).

    Raises ValueError when the log has no rows.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    P = _Plotter(arrays, dict(meta or {}), out_dir)
    g = P.get
    deg = 180.0 / math.pi

    # The "actual" position: truth in simulation, the estimate in flight (as metrics.py).
    p_true, p_est, p_d = g("true_p_ned_m", 3), g("p_ned_m", 3), g("p_d", 3)
    p_act = p_true if p_true is not None else p_est
    act_label = "actual P (truth)" if p_true is not None else "actual P (estimate)"

    # Figs 4.10 / 4.13 / 4.18: position tracking, desired beside actual.
    if p_act is not None and p_d is not None:
        P.per_axis("tracking.png", "Position tracking (Figs 4.10, 4.18)",
                   [("desired P_d", p_d, "--"), (act_label, p_act, "-")], AXES_NED, "m")

        # Figs 4.11 / 4.19: tracking errors, plus their norm.
        e = p_d - p_act

        def draw_err(axes):
            for i in range(3):
                P.line(axes[i], e[:, i], f"e = P_d - P, {AXES_NED[i].split()[0]}")
                axes[i].axhline(0.0, color="k", linewidth=0.6)
                axes[i].set_ylabel(f"{AXES_NED[i]} error (m)")
            P.line(axes[3], np.linalg.norm(e, axis=1), "‖P_d - P‖", color="C3")
            P.line(axes[3], np.linalg.norm(e[:, :2], axis=1), "horizontal ‖·‖", "--", color="C2")
            axes[3].set_ylabel("norm (m)")
            return True

        P.figure("tracking_error.png", "Position tracking errors (Figs 4.11, 4.19)", 4, draw_err)

    # Fig 4.5: positions (truth, estimate, desired).
    P.per_axis("positions.png", "Positions (Fig 4.5)",
               [("desired P_d", p_d, "--"), ("truth", p_true, "-"), ("estimate", p_est, ":")], AXES_NED, "m")
    # Fig 4.6
    P.per_axis("velocities.png", "Velocities (Fig 4.6)",
               [("desired V_d", g("v_d", 3), "--"), ("truth", g("true_v_ned_m_s", 3), "-"),
                ("estimate", g("v_ned_m_s", 3), ":")], AXES_NED, "m/s")
    # Fig 4.7 (mu_d of (4.23)/(4.93) is the virtual acceleration command)
    P.per_axis("accelerations.png", "Accelerations (Fig 4.7)",
               [("desired V_d'", g("a_d", 3), "--"), ("truth", g("true_a_ned_m_s2", 3), "-"),
                ("logged V'", g("a_ned_m_s2", 3), ":"), ("virtual μ_d", g("mu_d_m_s2", 3), "-.")],
               AXES_NED, "m/s²")

    # Fig 4.8: Euler angles (2.29) of Q (truth and estimate) and of Q_d (App. C).
    def eul(prefix=""):
        e = _euler(P.arrays, prefix)
        return e[P.idx] if e is not None and len(e) == P.n else None

    e_true, e_est, e_d = eul("true_"), eul(""), None
    qd = _present(P.arrays, "q_d")
    if qd is not None and len(qd) == P.n:
        e_d = _euler_from_q(_cols(qd, 4))[P.idx]
    P.per_axis("euler.png", "Euler angles (Fig 4.8)",
               [("desired (Q_d)", e_d, "--"), ("truth", e_true, "-"), ("estimate", e_est, ":")],
               EULER, "deg", deg)
    # Fig 4.9: body rates and the rate command omega_alpha (4.44)/(4.106).
    P.per_axis("angular_velocities.png", "Angular velocities (Fig 4.9)",
               [("command ω_α", g("omega_cmd_rad_s", 3), "--"), ("truth", g("true_omega_rad_s", 3), "-"),
                ("estimate", g("omega_rad_s", 3), ":")], AXES_BODY, "deg/s", deg)

    # Replay: our attitude estimate beside the autopilot's own.
    e_ap = eul("ap.")
    if e_ap is not None and e_est is not None:
        P.per_axis("attitude_compare.png", "Attitude: sitl_ctl estimate vs autopilot's own",
                   [("autopilot (ATTITUDE)", e_ap, "-"), ("sitl_ctl estimate", e_est, "--")], EULER, "deg", deg)

    _commands(P)
    _stick_commands(P)
    _replayed_vs_recorded(P)
    _adaptive(P)
    _prefixed(P, "est.", "estimator.png", "Estimator internals", 1.0, "")
    _prefixed(P, "loop.", "loop_timing.png", "Loop timing", 1e3, "ms")
    return P.written


def plot_attitude_accuracy(series: Mapping[str, Any], out_dir: str | Path, title: str = "") -> list[Path]:
    """attitude_accuracy.png: roll, pitch, yaw differences (deg, wrapped to +-180) of our
    estimate against the autopilot's own and, when the log has SIMSTATE, of ours and the
    autopilot's against the simulator's truth; ``series`` as AttitudeJudge.report(series=True)
    gives it (``_series``). Returns the path written, or [] with nothing to draw."""
    ap, sim = series.get("autopilot"), series.get("simstate")
    lines = []  # (label, t, difference rad (n, 3), style)
    t0 = math.inf
    if ap is not None and len(ap["t_s"]):
        lines.append((f"ours - autopilot ({ap.get('source', 'ATTITUDE')})", ap["t_s"],
                      ap["ours_rpy_rad"] - ap["other_rpy_rad"], "-"))
    if sim is not None and len(sim["t_s"]):
        lines.append(("ours - SIMSTATE (truth)", sim["t_s"], sim["ours_rpy_rad"] - sim["other_rpy_rad"], "-"))
        lines.append(("autopilot - SIMSTATE", sim["t_s"], sim["autopilot_rpy_rad"] - sim["other_rpy_rad"], ":"))
    if not lines:
        return []
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = min(float(np.min(t)) for _, t, _, _ in lines)
    fig = _Figure(f"Attitude error of the estimate — {title}" if title else "Attitude error of the estimate", 3)
    for i, ax in enumerate(fig.axes):
        for label, t, d, style in lines:
            stride = max(1, math.ceil(len(t) / MAX_POINTS))
            err = (np.degrees(np.asarray(d)[::stride, i]) + 180.0) % 360.0 - 180.0
            rms = float(np.sqrt(np.mean(err ** 2)))
            ax.plot(np.asarray(t)[::stride] - t0, err, style, label=f"{label}, rms {rms:.2f}°", linewidth=1.0)
        ax.axhline(0.0, color="k", linewidth=0.6)
        ax.set_ylabel(f"{EULER[i]} error (deg)")
    return [fig.save(out_dir / "attitude_accuracy.png", "vehicle time since the first compared sample (s)")]


def _commands(P: _Plotter) -> None:
    """Thrust, torque, PWM; the recorded command beside the replayed one when a replay logs both."""
    rows = [(k, lbl, unit) for k, lbl, unit in
            (("thrust_n", "thrust T", "N"), ("torque_nm", "torque τ", "N·m"), ("pwm_us", "PWM", "µs"),
             ("omega_cmd_rad_s", "rate command ω_α", "rad/s"), ("q_d", "desired attitude Q_d", "—"))
            if P.get(k) is not None or P.get("rec." + k) is not None]
    # Rate command and Q_d have their own figures; here only when compared against a recording.
    rows = [r for r in rows if r[0] in ("thrust_n", "torque_nm", "pwm_us") or P.get("rec." + r[0]) is not None]
    if not rows:
        return

    def draw(axes):
        for ax, (k, lbl, unit) in zip(axes, rows):
            ours, rec = P.get(k), P.get("rec." + k)
            names = MOTORS if k == "pwm_us" else ("q0", "q1", "q2", "q3") if k == "q_d" else ("x", "y", "z")
            for y, tag, st in ((rec, "recorded", "-"), (ours, "ours" if rec is not None else "", "--" if rec is not None else "-")):
                if y is None:
                    continue
                for i in range(y.shape[1]):
                    name = names[i] if y.shape[1] > 1 else lbl
                    P.line(ax, y[:, i], f"{name} {tag}".strip(), st, color=f"C{i}")
            ax.set_ylabel(f"{lbl} ({unit})")
        sat = P.get("saturated", 1)
        if sat is not None and np.nanmax(sat) > 0:
            ax = axes[0]
            ax.fill_between(P.t, 0, 1, where=sat[:, 0] > 0.5, transform=ax.get_xaxis_transform(),
                            color="red", alpha=0.12, label="mixer saturated")
        return True

    P.figure("commands.png", "Commands", len(rows), draw)


def _replayed_vs_recorded(P: _Plotter) -> None:
    """A replay's command beside the one the session sent (``rec.command``/``command``):
    each component that varies, then |replayed - recorded| (zero for an exact replay)."""
    rec, ours = P.get("rec.command"), P.get("command")
    if rec is None:
        return
    names = list(P.meta.get("command_fields") or [f"[{i}]" for i in range(rec.shape[1])])
    ignore = (65535.0, 65534.0, 0.0)
    cols = [i for i in range(rec.shape[1])
            if np.nanmax(rec[:, i]) != np.nanmin(rec[:, i]) or not np.isin(rec[0, i], ignore)]
    cols = [i for i in cols if not names[i].startswith("type_mask")][:8]
    if not cols:
        return
    units = {}
    for i in cols:
        u = names[i][names[i].find("(") + 1:names[i].find(")")] if "(" in names[i] else ""
        units.setdefault(u, []).append(i)

    def draw(axes):
        for ax, (u, idx) in zip(axes, units.items()):
            for j, i in enumerate(idx):
                base = names[i].split(" (")[0]
                P.line(ax, rec[:, i], f"{base} recorded", "-", color=f"C{j}", lw=1.6)
                if ours is not None:
                    P.line(ax, ours[:, i], f"{base} replayed", "--", color="k" if len(idx) == 1 else f"C{j}", lw=0.9)
            ax.set_ylabel(f"command ({u})" if u else "command")
        ax = axes[-1]
        if ours is not None:
            d = np.nanmax(np.abs(ours[:, cols] - rec[:, cols]), axis=1)
            P.line(ax, d, "max |replayed - recorded|", color="C3")
            ax.set_title(f"largest difference {np.nanmax(d):.6g}" + ("  (the replay is exact)" if np.nanmax(d) == 0 else ""),
                         fontsize=8, loc="left")
        ax.set_ylabel("|difference|")
        return True

    P.figure("replayed_vs_recorded.png", "Replayed vs recorded commands", len(units) + 1, draw)


def _stick_commands(P: _Plotter) -> None:
    """What the output mode sent (runtime ``cmd.*``): lean and yaw-rate set-points, and the
    RC override channels it drove (65535 = ignore and 0 = released are left out)."""
    deg = 180.0 / math.pi
    rows = []
    for key, lbl, sc, unit in (("cmd.roll_rad", "roll set-point", deg, "deg"), ("cmd.pitch_rad", "pitch set-point", deg, "deg"),
                               ("cmd.yaw_rate_rad_s", "yaw-rate set-point", deg, "deg/s"),
                               ("cmd.body_rates_rad_s", "body-rate set-point", deg, "deg/s"),
                               ("cmd.thrust", "thrust set-point", 1.0, "0..1")):
        y = P.get(key)
        if y is not None:
            rows.append((key, lbl, sc, unit, y, None))
    rc = P.get("cmd.rc_us")
    if rc is not None:
        driven = [i for i in range(rc.shape[1])
                  if np.any(np.isfinite(rc[:, i]) & (rc[:, i] != 65535) & (rc[:, i] != 0) & (rc[:, i] != 65534))]
        if driven:
            rows.append(("cmd.rc_us", "RC override", 1.0, "µs", rc, driven))
    if not rows:
        return

    def draw(axes):
        for ax, (key, lbl, sc, unit, y, chans) in zip(axes, rows):
            cols = chans if chans is not None else range(y.shape[1])
            for j, i in enumerate(cols):
                name = f"ch {i + 1}" if chans is not None else (lbl if y.shape[1] == 1 else f"{lbl} {'xyz'[i]}")
                vals = np.where(np.isin(y[:, i], (65535.0, 65534.0)), np.nan, y[:, i]) if chans is not None else y[:, i]
                P.line(ax, vals * sc, name, color=f"C{j}")
            ax.set_ylabel(f"{lbl} ({unit})")
        return True

    P.figure("stick_commands.png", "Commands sent (output mode)", len(rows), draw)


def _adaptive(P: _Plotter) -> None:
    """I_hat (4.119) / delta_hat (4.115) / rho_hat (NN weights, Figs 4.1-4.3) / V (4.124)."""
    rows = [(k, lbl) for k, lbl in (("ctl.I_hat", "Î (kg·m²)"), ("ctl.delta_hat", "δ̂"),
                                    ("ctl.rho_hat_norm", "‖ϱ̂‖ per network"))
            if P.get(k) is not None]
    if rows:
        def draw(axes):
            for ax, (k, lbl) in zip(axes, rows):
                y = P.get(k)
                for i in range(y.shape[1]):
                    sub = ("roll", "pitch", "yaw")[i] if k == "ctl.rho_hat_norm" and y.shape[1] == 3 else \
                        ("xyz"[i] if y.shape[1] == 3 else str(i))
                    P.line(ax, y[:, i], f"{lbl.split()[0]}_{sub}", color=f"C{i}")
                ax.set_ylabel(lbl)
            return True

        P.figure("adaptive.png", "Adaptive estimates", len(rows), draw)

    rho = P.get("ctl.rho_hat")
    if rho is not None:
        nets = 3 if rho.shape[1] % 3 == 0 and rho.shape[1] >= 3 else 1
        per = rho.shape[1] // nets

        def draw_rho(axes):
            for j, ax in enumerate(axes):
                for i in range(per):
                    P.line(ax, rho[:, j * per + i], f"cell {i + 1}", lw=0.9,
                           color=f"C{i % 10}")
                ax.set_ylabel(f"ϱ̂ weights\n{NETWORKS[j] if nets == 3 else ''}".strip())
            return True

        P.figure("nn_weights.png", "Neural-network weights ϱ̂", nets, draw_rho)

    V = P.get("ctl.V", 1)
    if V is not None:
        def draw_v(axes):
            ax = axes[0]
            P.line(ax, V[:, 0], "V")
            if np.nanmin(V) > 0 and np.nanmax(V) / max(np.nanmin(V), 1e-300) > 1e3:
                ax.set_yscale("log")
            ax.set_ylabel("Lyapunov V (4.124)")
            return True

        P.figure("lyapunov.png", "Lyapunov function", 1, draw_v, height_per_row=3.0)


# unit from a key's suffix (the project's naming convention), longest first
_SUFFIX_UNITS = (("_rad_s2", "rad/s²"), ("_rad_s", "rad/s"), ("_m_s2", "m/s²"), ("_m_s", "m/s"), ("_deg", "deg"),
                 ("_rad", "rad"), ("_us", "µs"), ("_nm", "N·m"), ("_n", "N"), ("_m", "m"), ("_s", "s"))
_STAMP_NAMES = ("deadline_s", "tick_wall_s", "wake_s", "end_s", "t_wall_s")


def _is_stamp(key: str, full: np.ndarray) -> bool:
    """An absolute time (a clock reading), not a duration: plotted as its differences."""
    if key.rsplit(".", 1)[-1] in _STAMP_NAMES:
        return True
    f = full[np.isfinite(full)]
    return key.endswith("_s") and f.size > 0 and float(np.median(np.abs(f))) > 1e3


def _prefixed(P: _Plotter, prefix: str, name: str, what: str, scale: float, unit: str) -> None:
    """One panel per ``prefix*`` key; ``_s`` keys scaled to ``unit``. Clock readings
    (deadlines, wall stamps) become one "period" panel from their differences. A few
    outliers (the first tick loading compiled kernels) do not set the scale: above 2 x p99
    they are counted in the panel's title instead."""
    keys = sorted(k for k in P.arrays if k.startswith(prefix) and P.get(k) is not None)
    stamps = [k for k in keys if unit and _is_stamp(k, np.asarray(P.arrays[k], dtype=float))]
    keys = [k for k in keys if k not in stamps]
    period = None
    if stamps and not any(k.endswith("period_s") for k in keys):
        pick = next((k for k in (prefix + "tick_wall_s", prefix + "deadline_s") if k in stamps), stamps[0])
        full = np.asarray(P.arrays[pick], dtype=float).reshape(P.n, -1)[:, 0]
        period = (pick, np.concatenate([[np.nan], np.diff(full)]))
    panels = [(k, np.asarray(P.arrays[k], dtype=float).reshape(P.n, -1)) for k in keys]
    if period is not None:
        panels.append((f"{prefix}period_s (from {period[0]})", period[1].reshape(-1, 1)))
    if not panels:
        return

    def draw(axes):
        for ax, (k, full) in zip(axes, panels):
            y = full[P.idx]
            timing = k.split(" ")[0].endswith("_s") and unit
            s, u = (scale, unit) if timing else (1.0, "")
            for i in range(min(y.shape[1], 10)):
                P.line(ax, y[:, i] * s, k if y.shape[1] == 1 else f"{k}[{i}]", lw=0.8, color=f"C{i}")
            short = k[len(prefix):].split(" ")[0]
            if u:
                short = (short[:-2] if short.endswith("_s") else short) + f" ({u})"
                finite = full[np.isfinite(full)] * s
                if finite.size:
                    p99 = float(np.percentile(finite, 99))
                    title = (f"{k}: median {np.median(finite):.3g} {u}, p99 {p99:.3g} {u}, "
                             f"max {finite.max():.3g} {u}")
                    top = 2.0 * p99 if p99 > 0 else None
                    if top is not None and finite.max() > top:
                        above = int((finite > top).sum())
                        lo = min(0.0, float(finite.min()))
                        ax.set_ylim(lo, top)
                        title += f"  ({above} above the scale)"
                    ax.set_title(title, fontsize=8, loc="left")
            else:
                for suffix, unit_name in _SUFFIX_UNITS:
                    if short.endswith(suffix):
                        short = f"{short[: -len(suffix)]} ({unit_name})"
                        break
            ax.set_ylabel(short)
        return True

    P.figure(name, what, len(panels), draw)


# ---------------------------------------------------------------------------------------
# sitl-ctl plot
# ---------------------------------------------------------------------------------------

import click  # noqa: E402  (kept below the library code: plot_run itself does not need click)


@click.command("plot")
@click.argument("log", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for the PNG files (default: LOG's name with '_plots', beside it).")
def plot_cmd(log: Path, out_dir: Path | None) -> None:
    """Draw the thesis's figure set (Figs 4.5-4.11, 4.18/4.19) from a run log (.npz).

    LOG is any log written by `sitl-ctl simulate`, `fly` or `replay` (--save). Figures whose
    data the log lacks are skipped; the PNG paths written are printed, one per line.
    Needs matplotlib (the analysis extra).

    Examples:

    \b
      sitl-ctl fly --duration 10 --log-dir logs/demo
      sitl-ctl plot logs/demo/controller.npz --out figs
      sitl-ctl simulate --trajectory figure8 --duration 20 --save run.npz && sitl-ctl plot run.npz
    """
    from sitl_ctl import runlog
    from sitl_ctl.extras import require

    require("matplotlib", "sitl-ctl plot")
    try:
        arrays, meta = runlog.load(log)
    except Exception as exc:  # not an npz, or not ours: a clear message, not a traceback
        raise click.ClickException(f"cannot read run log {log}: {exc}") from None
    meta.setdefault("name", f"{log.parent.name}/{log.name}" if log.parent.name else log.name)
    out_dir = out_dir if out_dir is not None else log.with_name(log.stem + "_plots")
    try:
        paths = plot_run(arrays, meta, out_dir)
    except ValueError as exc:
        raise click.ClickException(f"{log}: {exc}") from None
    if not paths:
        raise click.ClickException(f"{log}: none of the plotted keys are in this log (keys: {', '.join(sorted(arrays))})")
    for p in paths:
        click.echo(str(p))
