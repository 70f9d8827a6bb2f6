"""Stage B's teacher-forced learning curves of session 11's GPU grid (docs/method.md, "Stage B's recipe").

    python benchmarks/method_stage_b/plot_curves.py docs/gpu/2026-12-21-s11/curves docs/img/stage_b_recipe.png

Reads ``<call>_<dataset>_<name>.csv`` (each run's ``eval.csv``) and plots validation and training R² (first action
of the chunk, normalised units, 4 fixed batches per split) against the number of training samples seen.
"""

import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RUNS = {  # file stem -> (label, batch size)
    "c1_{ds}_b8": ("batch 8, constant lr (the old tiny recipe)", 8),
    "c1_{ds}_b32c": ("batch 32, cosine, 1,500 steps (tiny)", 32),
    "c2_{ds}_b32cf3k": ("batch 32, cosine, 3,000 steps, every sample pooled (small)", 32),
}


def main(src: str, out: str):
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex="col")
    for j, ds in enumerate(("h1", "m2")):
        for stem, (label, bs) in RUNS.items():
            rows = list(csv.DictReader(open(Path(src) / f"{stem.format(ds=ds)}.csv")))
            x = [int(r["step"]) * bs / 1000 for r in rows]
            for i, key in enumerate(("val_r2", "train_r2")):
                axes[i, j].plot(x, [float(r[key]) for r in rows], marker=".", label=label)
        axes[0, j].set_title({"h1": "D1", "m2": "D2"}[ds])
        axes[1, j].set_xlabel("training samples seen (thousands)")
    axes[0, 0].set_ylabel("validation R² (teacher-forced)")
    axes[1, 0].set_ylabel("training R² (teacher-forced)")
    for ax in axes.flat:
        ax.set_ylim(-0.3, 0.8)
        ax.grid(alpha=0.3)
    axes[0, 1].legend(fontsize=8, loc="lower right")
    fig.suptitle("Stage B of the tiny policy: batch 8 vs batch 32 + cosine (GPU, float32, session 11)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main(*sys.argv[1:3])
