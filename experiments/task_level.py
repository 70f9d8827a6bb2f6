"""Figure "Task-level analysis on D1": success rate per task type for the full model, w/o vision and w/o neural.

Per task (Reach, Orient, Shape, Grasp, Carry, Orient2, Release): the success rate of its segments in the test
sessions (``EvalResult.per_task_sr``), per session then mean ± std across sessions (the paper's error bars),
plus the pooled rate and the number of scored segments. Variants as in :mod:`experiments.per_dimension`
(inference-time modality ablations of one trained model). D1 only: D2 has no task segments.

    python -m experiments.task_level --preset tiny --out runs/exp

Writes ``task_level.md/.csv/.json/.png``.
"""

from __future__ import annotations

import numpy as np

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C
from experiments.per_dimension import VARIANTS


def parser():
    return C.make_parser(__doc__.split("\n")[0], datasets="h1")


def run(args) -> dict:
    ctx = C.context_from_args(args, allowed=("h1",))
    cache.preflight(ctx)
    ds = "h1"
    res = cache.ensure_rollouts(ctx, ds, [v for v, _ in VARIANTS])
    labels = [lab for _, lab in VARIANTS]
    tasks = list(C.D1_TASKS) + sorted({t for v, _ in VARIANTS for t in res[v]["per_task_sr"]} - set(C.D1_TASKS))
    mean = np.full((len(VARIANTS), len(tasks)), np.nan)
    std, pooled, n = mean.copy(), mean.copy(), np.zeros_like(mean, dtype=int)
    for i, (v, _) in enumerate(VARIANTS):
        for j, t in enumerate(tasks):
            st = res[v]["per_task_sr"].get(t)
            if st is not None:
                mean[i, j], std[i, j], pooled[i, j], n[i, j] = st["mean"], st["std"], st["pooled"], st["n"]
    md_rows = [[t, *[("–" if n[i, j] == 0 else f"{report.fmt_pm(mean[i, j], std[i, j])} (n={n[i, j]})")
                     for i in range(len(VARIANTS))]] for j, t in enumerate(tasks)]
    csv_rows = [[t, lab, v, mean[i, j], std[i, j], pooled[i, j], n[i, j]]
                for j, t in enumerate(tasks) for i, (v, lab) in enumerate(VARIANTS)]
    md, _ = report.write_markdown_csv(ctx.out, "task_level", f"Task-level success rate on D1 ({ctx.family} preset; mean ± "
                                 "std over test sessions, n = scored segments)", ["Task", *labels], md_rows,
                                 ["task", "variant", "modality", "sr_mean", "sr_std", "sr_pooled", "n_segments"],
                                 csv_rows)
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    report.grouped_bars(ax, tasks, labels, mean, std, ylabel="SR", title="D1 task-level success (test sessions)",
                   ylim=(0, 1.05))
    fig.tight_layout()
    fig.savefig(ctx.out / "task_level.png", dpi=120)
    plt.close(fig)
    out = {lab: {t: dict(mean=mean[i, j], std=std[i, j], pooled=pooled[i, j], n=int(n[i, j]))
                 for j, t in enumerate(tasks)} for i, lab in enumerate(labels)}
    C.finish(ctx, md, dict(results=out, tasks=tasks), "task_level")
    return out


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
