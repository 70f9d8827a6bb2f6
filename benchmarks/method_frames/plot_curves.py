"""Stage-B validation curves with and without the vision probe (docs/img/stage_b_vision_probe.png).

    python benchmarks/method_frames/plot_curves.py OUT.png LABEL=EVAL_CSV [LABEL=EVAL_CSV ...]

Each EVAL_CSV is a stage-B run's ``eval.csv``; labels starting with "D1" go left, "D2" right.
"""

import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(out, *runs):
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for spec in runs:
        label, path = spec.split("=", 1)
        rows = list(csv.DictReader(open(path)))
        ax = axes[0 if label.startswith("D1") else 1]
        ax.plot([int(r["step"]) for r in rows], [float(r["val_mse"]) for r in rows], label=label)
    for ax, name in zip(axes, ("D1 (small)", "D2 (small)")):
        ax.set_title(f"{name}: stage B validation MSE", fontsize=9)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("teacher-forced MSE (normalised)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main(*sys.argv[1:])
