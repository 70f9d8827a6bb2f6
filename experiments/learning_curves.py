"""Learning curves of a pipeline run (docs/method.md): stage B teacher-forced R² / L1 per split, POYO validation,
stage C losses, from the CSV logs the stages write.

    python -m experiments.learning_curves --run runs/quickstart/m2 --out docs/img --tag d2

reads ``policy/eval.csv`` (stage B, :func:`vla_bridge.stages.stage_b_eval_fn`), ``baselines/poyo/log.csv``
(POYO: train MSE per step, validation MSE per evaluation, both in units of the training std) and
``encoder/log.csv`` (stage C), whichever exist, and writes ``{tag}_stage_b.png``, ``{tag}_poyo.png``,
``{tag}_stage_c.png``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f)]


def _f(r, k):
    try:
        return float(r[k])
    except (KeyError, TypeError, ValueError):
        return float("nan")


def plot_run(run: Path, out: Path, tag: str) -> list[Path]:
    from brainvla_jax.report import pyplot

    plt = pyplot()

    out.mkdir(parents=True, exist_ok=True)
    written = []
    ev = run / "policy" / "eval.csv"
    if ev.is_file():
        rows = _rows(ev)
        steps = [_f(r, "step") for r in rows]
        fig, axs = plt.subplots(1, 2, figsize=(8, 3))
        for split in ("train", "val", "test"):
            if f"{split}_r2" in rows[0]:
                axs[0].plot(steps, [_f(r, f"{split}_r2") for r in rows], marker="o", ms=3, label=split)
                axs[1].plot(steps, [_f(r, f"{split}_l1") for r in rows], marker="o", ms=3, label=split)
        axs[0].set_title(f"{tag} stage B oracle (teacher-forced) R²")
        axs[1].set_title("normalised L1")
        for a in axs:
            a.set_xlabel("step")
            a.legend(fontsize=7)
        axs[0].axhline(0, color="k", lw=0.5)
        fig.tight_layout()
        p = out / f"{tag}_stage_b.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    pl = run / "baselines" / "poyo" / "log.csv"
    if pl.is_file():
        rows = _rows(pl)
        fig, ax = plt.subplots(figsize=(5, 3))
        st = [_f(r, "step") for r in rows]
        ax.plot(st, [_f(r, "loss") for r in rows], lw=0.5, alpha=0.6, label="train MSE (batch)")
        vr = [(s, _f(r, "val_mse")) for s, r in zip(st, rows) if r.get("val_mse")]
        ax.plot([s for s, _ in vr], [v for _, v in vr], "o-", ms=3, label="val MSE")
        ax.axhline(1.0, color="k", lw=0.5, ls="--", label="constant predictor ≈ 1")
        ax.set_ylim(0, 2)
        ax.set_xlabel("step")
        ax.set_title(f"{tag} POYO (targets in training-std units)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"{tag}_poyo.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    cl = run / "encoder" / "log.csv"
    if cl.is_file():
        rows = _rows(cl)
        fig, ax = plt.subplots(figsize=(5, 3))
        st = [_f(r, "step") for r in rows]
        ax.plot(st, [_f(r, "action_loss") for r in rows], lw=0.5, label="train action loss")
        vr = [(s, _f(r, "val_loss")) for s, r in zip(st, rows) if r.get("val_loss")]
        ax.plot([s for s, _ in vr], [v for _, v in vr], "o-", ms=3, label="val loss")
        ax.set_xlabel("step")
        ax.set_title(f"{tag} stage C")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"{tag}_stage_c.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="a dataset folder of a pipeline run (policy/, ...)")
    ap.add_argument("--out", default=Path("docs/img"), type=Path)
    ap.add_argument("--tag", default="run")
    a = ap.parse_args(argv)
    for p in plot_run(a.run, a.out, a.tag):
        print(f"wrote {p}")


if __name__ == "__main__":
    main()
