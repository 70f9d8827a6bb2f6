"""Closed-loop oracle R² and SR of a GPU grid's runs, one dot per seed, grouped into arms (issue 11).

    python benchmarks/method_stage_b/plot_seeds.py docs/img/small_tree_oracle.png \\
        "tiny tree, no holds (s19, H200)=docs/gpu/2026-12-24-s19/call1/results.jsonl:^sm:tiny-d1" \\
        "small tree (s20, H200)=docs/gpu/2026-12-24-s20/call1/results.jsonl:^b"

Each arm is ``label=results.jsonl[,more.jsonl]:name-regex[:preset]`` (the rows of ``grid.py`` whose ``name``
matches the regex, and ``preset`` if given); the figure shows each run's R² and SR and the arm's mean, and the
script prints mean ± std per arm.
"""

from __future__ import annotations

import json
import re
import sys

import numpy as np


def arm_rows(spec: str) -> tuple[str, list[dict]]:
    label, rest = spec.split("=", 1)
    files, pattern, *preset = rest.split(":")
    rows = [json.loads(line) for f in files.split(",") for line in open(f) if line.strip()]
    rows = [r for r in rows if re.search(pattern, r["name"]) and (not preset or r["preset"] == preset[0])]
    if not rows:
        also = f" and preset {preset[0]!r}" if preset else ""
        raise SystemExit(f"arm {label!r}: no row of {files} matches name {pattern!r}{also}")
    return label, rows


def main(out: str, *specs: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms = [arm_rows(s) for s in specs]
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.6 * len(arms) + 2), sharey=True)
    for k, (label, rows) in enumerate(arms):
        vals = {key: np.array([r[key] for r in rows]) for key in ("r2", "sr")}
        for ax, v in zip(axes, vals.values()):
            ax.plot(v, np.full(len(v), k) + np.linspace(-0.12, 0.12, len(v)), "o", ms=5, alpha=0.7, color=f"C{k}")
            ax.plot([v.mean()] * 2, [k - 0.3, k + 0.3], color=f"C{k}", lw=2)
        sd = {key: v.std(ddof=1) if len(v) > 1 else 0.0 for key, v in vals.items()}
        print(f"{label}: n={len(rows)} R² {vals['r2'].mean():.3f} ± {sd['r2']:.3f}, "
              f"SR {vals['sr'].mean():.3f} ± {sd['sr']:.3f}")
    axes[0].set_yticks(range(len(arms)), [a[0] for a in arms])
    axes[0].set_xlabel("oracle R² (held-out test, closed loop)")
    axes[1].set_xlabel("oracle SR (held-out test, closed loop)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.invert_yaxis()
    axes[1].invert_yaxis()  # shared y: undo the second flip
    fig.tight_layout()
    fig.savefig(out, dpi=80)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], *sys.argv[2:])
