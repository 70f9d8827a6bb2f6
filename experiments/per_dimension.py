"""Figure "data efficiency (B)": R² per action dimension on D1 for the full model, w/o vision and w/o neural.

The variants are inference-time modality ablations of one trained model: full, w/o vision ("neural+proprio":
white image) and w/o neural ("vision+proprio": zero latents). Bars are ``EvalResult.per_dim_r2`` (variance-
weighted R² of each dimension over all test sessions' eval bins pooled); error bars (ours) are the std across
test sessions of the per-session R² of that dimension (0 with one test session).

    python -m experiments.per_dimension --preset tiny --out runs/exp          # D1 (the paper's figure)
    python -m experiments.per_dimension --preset tiny --out runs/exp --datasets h1,m2

Writes ``per_dimension.md/.csv/.json/.png``.
"""

from __future__ import annotations

import numpy as np

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

VARIANTS = (("full", "BrainVLA"), ("neural+proprio", "w/o vision"), ("vision+proprio", "w/o neural"))


def parser():
    return C.make_parser(__doc__.split("\n")[0], datasets="h1")


def summarize(res: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pooled per-dim R² [D], across-session mean [D], across-session std [D]) of one EvalResult JSON dict."""
    pooled = np.asarray(res["per_dim_r2"], np.float64)
    per_s = np.asarray(list(res.get("per_session_dim_r2", {}).values()), np.float64).reshape(-1, len(pooled))
    if len(per_s) == 0:
        nan = np.full(len(pooled), np.nan)
        return pooled, nan, nan
    with np.errstate(invalid="ignore"):
        return pooled, np.nanmean(per_s, 0), np.nanstd(per_s, 0)


def run(args) -> dict:
    ctx = C.context_from_args(args)
    cache.preflight(ctx)
    plt = report.pyplot()
    out: dict = {}
    md_rows, csv_rows = [], []
    single = len(ctx.datasets) == 1
    width = len(C.DIM_NAMES[ctx.datasets[0]]) if single else max(len(C.DIM_NAMES[d]) for d in ctx.datasets)
    md_header = ["Variant", "Dataset", *(C.DIM_NAMES[ctx.datasets[0]] if single else
                                         [f"dim {i + 1}" for i in range(width)])]
    fig, axs = plt.subplots(1, len(ctx.datasets), figsize=(7 * len(ctx.datasets), 3.2), squeeze=False)
    for ax, ds in zip(axs[0], ctx.datasets):
        res = cache.ensure_rollouts(ctx, ds, [v for v, _ in VARIANTS])
        names = C.DIM_NAMES[ds]
        vals, errs = [], []
        out[ds] = {}
        for v, label in VARIANTS:
            pooled, mean, std = summarize(res[v])
            vals.append(pooled)
            errs.append(std)
            out[ds][label] = dict(variant=v, per_dim_r2=pooled.tolist(), session_mean=mean.tolist(),
                                  session_std=std.tolist(), n_sessions=len(res[v].get("per_session_dim_r2", {})))
            md_rows.append([label, C.LABEL[ds], *[report.fmt(x) for x in pooled]] + ["–"] * (width - len(names)))
            for d, n in enumerate(names):
                csv_rows.append([label, v, C.LABEL[ds], n, pooled[d], mean[d], std[d], out[ds][label]["n_sessions"]])
        report.grouped_bars(ax, names, [lab for _, lab in VARIANTS], np.array(vals), np.array(errs), ylabel="R²",
                       title=f"{C.LABEL[ds]}: per-dimension R² (test sessions)")
    # mixed 7- and 2-dim rows: name the columns per dataset in a note
    note = "" if single else "; ".join(f"{C.LABEL[d]} dims: {', '.join(C.DIM_NAMES[d])}" for d in ctx.datasets)
    fig.tight_layout()
    fig.savefig(ctx.out / "per_dimension.png", dpi=120)
    plt.close(fig)
    md, _ = report.write_markdown_csv(ctx.out, "per_dimension",
                                 f"Per-dimension R² ({ctx.family} preset; pooled over test sessions)", md_header,
                                 md_rows, ["variant", "modality", "dataset", "dim", "r2_pooled", "r2_session_mean",
                                           "r2_session_std", "n_sessions"], csv_rows, notes=note)
    C.finish(ctx, md, dict(results=out), "per_dimension")
    return out


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
