"""The sweep's plot: a metric against a numeric axis, one line per value of the other axes, the spread over
test sessions and seeds shaded (mean ± std). matplotlib is imported inside the function."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from brainvla_jax import outputs

#: Axes never used as the x axis or to split lines (the spread is taken over them).
SPREAD = ("seed", "session")


def _numeric(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def plot_sweep(rows: Sequence[dict], axes: Sequence[str], out: str | Path, metrics=("r2", "sr"),
               x: str | None = None) -> list[Path]:
    """``<metric>_vs_<x>.png`` for each metric with a finite value: mean over the rows of each (line, x) with
    the std across test sessions and seeds shaded. ``x``: default the first numeric axis with ≥ 2 values
    other than ``seed`` (``fraction`` first); lines: the remaining axes' value combinations. Returns the paths
    (none when no axis is numeric with two values)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    cand = ["fraction"] + [a for a in axes if a != "fraction"]
    if x is None:
        for a in cand:
            vals = {r.get(a) for r in rows}
            if a in axes and a not in SPREAD and len(vals) >= 2 and all(_numeric(v) for v in vals):
                x = a
                break
    if x is None:
        return []
    line_axes = [a for a in axes if a not in (x,) + SPREAD]
    paths = []
    for m in metrics:
        if not any(_numeric(r.get(m)) and math.isfinite(r[m]) for r in rows):
            continue
        fig, ax = plt.subplots(figsize=(5, 3.2))
        lines = sorted({tuple(r.get(a) for a in line_axes) for r in rows}, key=repr)
        for i, lk in enumerate(lines):
            sel = [r for r in rows if tuple(r.get(a) for a in line_axes) == lk]
            xs = sorted({r[x] for r in sel})
            vals = [np.array([r[m] for r in sel if r[x] == xv and _numeric(r.get(m))], float) for xv in xs]
            mu = np.array([np.nanmean(v) if v.size else np.nan for v in vals])
            sd = np.array([np.nanstd(v) if v.size else np.nan for v in vals])
            label = ", ".join(f"{a}={v}" for a, v in zip(line_axes, lk)) or m
            ax.plot(xs, mu, "o-", color=f"C{i}", label=label, lw=1.2, ms=3)
            ax.fill_between(xs, mu - sd, mu + sd, color=f"C{i}", alpha=0.2, lw=0)
        ax.set_xlabel(x)
        ax.set_ylabel(m.upper() if m == "sr" else "R²" if m == "r2" else m)
        if x == "fraction":
            ax.set_xscale("log")
        ax.legend(fontsize=7)
        ax.set_title(f"{m} vs {x} (mean ± std over test sessions and seeds)", fontsize=8)
        fig.tight_layout()
        paths.append(outputs.save_figure(fig, out / f"{m}_vs_{x}.png", dpi=120))
        plt.close(fig)
    return paths
