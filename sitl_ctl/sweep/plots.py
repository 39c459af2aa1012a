"""Heat-maps of a sweep: position RMSE and loss of control over two parameters, per arm.

``heatmap_cells`` reduces the results to cells (pure, tested without matplotlib): a
parameter with at most ``max(bins, 12)`` distinct values (a grid axis) keeps them as its
cells; one with more (a Monte-Carlo parameter) is cut into ``bins`` equal-width bins. In a
cell, over every other parameter (seeds, tasks, the rest): the median RMSE of the runs that
kept control, and the fraction of runs that lost it. ``draw_heatmaps`` writes one PNG per
metric with one panel per arm on a shared colour scale, so the arms compare at a glance.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from sitl_ctl.sweep.engine import RunResult, arm_labels

MAX_CATEGORIES = 12


@dataclass(frozen=True)
class Axis:
    name: str
    labels: tuple[str, ...]
    edges: tuple[float, ...] | None  # bin edges (numeric bins), None for categories
    values: tuple[Any, ...] | None  # the category values, None for bins

    def index(self, v: Any) -> int:
        if self.values is not None:
            return self.values.index(v)
        e = self.edges
        return int(min(max(np.searchsorted(e, float(v), side="right") - 1, 0), len(e) - 2))


def make_axis(name: str, values: Sequence[Any], bins: int) -> Axis:
    distinct = sorted(set(values), key=lambda v: (isinstance(v, str), v))
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in distinct)
    if not numeric or len(distinct) <= max(bins, MAX_CATEGORIES):
        return Axis(name, tuple(_label(v) for v in distinct), None, tuple(distinct))
    lo, hi = float(distinct[0]), float(distinct[-1])
    edges = tuple(np.linspace(lo, hi, bins + 1).tolist())
    return Axis(name, tuple(f"{a:.3g}–{b:.3g}" for a, b in zip(edges[:-1], edges[1:])), edges, None)


def _label(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v).lower() if isinstance(v, bool) else str(v)


@dataclass(frozen=True)
class Cells:
    x: Axis
    y: Axis
    arms: tuple[str, ...]
    rmse_median_m: np.ndarray  # (arms, ny, nx), NaN where no run kept control
    lost_fraction: np.ndarray  # (arms, ny, nx), NaN where there was no run
    runs: np.ndarray  # (arms, ny, nx) counts


def heatmap_cells(results: Sequence[RunResult], x: str, y: str, bins: int = 6) -> Cells:
    ax = make_axis(x, [getattr(r.run.scenario, x) for r in results], bins)
    ay = make_axis(y, [getattr(r.run.scenario, y) for r in results], bins)
    arms = tuple(arm_labels(results))
    shape = (len(arms), len(ay.labels), len(ax.labels))
    rmse_lists: dict[tuple[int, int, int], list[float]] = {}
    runs = np.zeros(shape, dtype=int)
    lost = np.zeros(shape, dtype=int)
    for r in results:
        k = (arms.index(r.run.arm.label), ay.index(getattr(r.run.scenario, y)), ax.index(getattr(r.run.scenario, x)))
        runs[k] += 1
        if r.lost:
            lost[k] += 1
        elif r.rmse_position_m is not None:
            rmse_lists.setdefault(k, []).append(r.rmse_position_m)
    rmse = np.full(shape, np.nan)
    for k, vals in rmse_lists.items():
        rmse[k] = float(np.median(vals))
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(runs > 0, lost / np.maximum(runs, 1), np.nan)
    return Cells(ax, ay, arms, rmse, frac, runs)


def draw_heatmaps(cells: Cells, folder: str | Path) -> list[Path]:
    """heatmap-rmse.png and heatmap-lost.png in ``folder``; returns their paths."""
    from sitl_ctl.extras import load

    load("matplotlib", "the sweep's heat-maps")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    # (file, values, title, colour map, fixed limits, is the map dark at its low end)
    specs = (("rmse", cells.rmse_median_m, "median position RMSE (m), runs that kept control", "viridis", None, True),
             ("lost", cells.lost_fraction, "fraction of runs that lost control", "Reds", (0.0, 1.0), False))
    for name, data, title, cmap, lim, dark_low in specs:
        n = len(cells.arms)
        cols = n if n <= 3 else math.ceil(math.sqrt(n))
        rows = (n + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols + 0.8, 3.6 * rows + 0.6), squeeze=False,
                                 layout="constrained")
        finite = data[np.isfinite(data)]
        vmin, vmax = lim if lim else ((float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0))
        if vmax <= vmin:
            vmax = vmin + 1e-9
        im = None
        for i, arm in enumerate(cells.arms):
            a = axes[i // cols][i % cols]
            masked = np.ma.masked_invalid(data[i])
            im = a.imshow(masked, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax)
            a.set_facecolor("0.85")  # grey: no value (no run kept control / no run)
            for (yy, xx), v in np.ndenumerate(data[i]):
                txt = "—" if not np.isfinite(v) else (f"{v:.2f}" if name == "rmse" else f"{100 * v:.0f}%")
                high = np.isfinite(v) and (v - vmin) / (vmax - vmin) > 0.5
                a.text(xx, yy, txt, ha="center", va="center", fontsize=7,
                       color="white" if np.isfinite(v) and high != dark_low else "black")
            a.set_xticks(range(len(cells.x.labels)), cells.x.labels, rotation=30 if cells.x.edges else 0, fontsize=7)
            a.set_yticks(range(len(cells.y.labels)), cells.y.labels, fontsize=7)
            a.set_xlabel(cells.x.name)
            a.set_ylabel(cells.y.name)
            a.set_title(arm, fontsize=9)
        for j in range(n, rows * cols):
            axes[j // cols][j % cols].axis("off")
        fig.suptitle(title, fontsize=10)
        if im is not None:
            fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8)
        p = folder / f"heatmap-{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        out.append(p)
    return out
