"""Figure "data efficiency" (A): R² and SR against the fraction of D1 training episodes, BrainVLA vs POYO vs
LSTM, the spread across test sessions (and seeds) shaded.

POYO and LSTM cells run K at a time through the sweep's vmapped trainers (fraction × seed grid); BrainVLA cells
(stage B + stage C on the fraction, causal rollouts) run one at a time through the registered runner
``brainvla_jax.sweep.brainvla`` over one seed (stage B/C take no seed). Each sweep's cells are cached in
``OUT/<ds>/data_efficiency/{baselines,brainvla}/``.

    python -m experiments.data_efficiency --preset tiny --out runs/exp
    python -m experiments.data_efficiency --preset debug --out /tmp/de --fractions 0.5,1.0 --seeds 0,1

Writes ``data_efficiency.csv`` (one row per cell × test session), ``data_efficiency.md`` (mean ± std per
method and fraction), ``r2_vs_fraction.png`` / ``sr_vs_fraction.png`` and ``data_efficiency.json``.
"""

from __future__ import annotations

import numpy as np

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

LABELS = {"brainvla": "BrainVLA", "poyo": "POYO", "lstm": "RNN (LSTM)"}


def _floats(text: str, what: str, cast=float) -> list:
    try:
        vals = [cast(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--{what} {text!r}: expected comma-separated numbers, e.g. 0.1,0.5,1.0.") from None
    if not vals:
        raise ValueError(f"--{what} {text!r} names no value.")
    return vals


def parser():
    ap = C.make_parser(__doc__.split("\n")[0], datasets="h1", stages=("store",), steps=False)
    ap.add_argument("--fractions", default="0.05,0.1,0.25,0.5,1.0", help="fractions of the training episodes")
    ap.add_argument("--seeds", default="0,1,2", help="POYO/LSTM seeds (BrainVLA: the first one)")
    ap.add_argument("--methods", default="brainvla,poyo,lstm", help="comma-separated subset of brainvla,poyo,lstm")
    return ap


def run(args) -> list[dict]:
    from brainvla_jax.sweep import Sweep, register_runner, run_sweep
    from brainvla_jax.sweep import brainvla as bv
    from brainvla_jax.sweep import plots

    ctx = C.context_from_args(args)
    fractions = _floats(args.fractions, "fractions")
    seeds = _floats(args.seeds, "seeds", int)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in LABELS:
            raise ValueError(f"unknown --methods entry {m!r}: expected brainvla, poyo, lstm.")
    cache.preflight(ctx, policies=(True,) if "brainvla" in methods else ())
    register_runner(bv.VARIANT, bv.make_runner(ctx.base, progress=ctx.progress))
    rows = []
    for ds in ctx.datasets:
        cfg = ctx.cfg(ds)
        store = str(cache.ensure_store(ctx, ds))
        fixed = {"max_test_episodes": cfg.max_test_episodes}
        base = [m for m in methods if m != "brainvla"]
        sweeps = []
        if base:
            sweeps.append(("baselines", Sweep(store=store, dataset=ds, preset=cfg.name, fixed=fixed,
                                               axes={"variant": base, "fraction": fractions, "seed": seeds})))
        if "brainvla" in methods:
            sweeps.append(("brainvla", Sweep(store=store, dataset=ds, preset=cfg.name, fixed=fixed,
                                              variants=("brainvla",),
                                              axes={"variant": ["brainvla"], "fraction": fractions,
                                                    "seed": seeds[:1]})))
        for name, sw in sweeps:
            for r in run_sweep(sw, ctx.dir(ds) / "data_efficiency" / name, quiet=not ctx.progress, plot=False):
                rows.append(dict(r, dataset=ds, method=LABELS[r["variant"]]))
    from brainvla_jax.sweep.run import write_table

    (ctx.out / "data_efficiency").mkdir(parents=True, exist_ok=True)
    write_table(rows, ctx.out / "data_efficiency")
    figs = plots.plot_sweep(rows, ["dataset", "method", "fraction", "seed"], ctx.out, x="fraction")
    summary = []
    for ds in ctx.datasets:
        for m in methods:
            for f in fractions:
                sel = [r for r in rows if r["dataset"] == ds and r["variant"] == m and r["fraction"] == f]
                r2, sr = (np.array([r[k] for r in sel], float) for k in ("r2", "sr"))
                summary.append(dict(dataset=ds, method=LABELS[m], fraction=f, n=len(sel),
                                    r2_mean=float(np.nanmean(r2)), r2_std=float(np.nanstd(r2)),
                                    sr_mean=float(np.nanmean(sr)), sr_std=float(np.nanstd(sr))))
    cols = ["dataset", "method", "fraction", "n", "r2_mean", "r2_std", "sr_mean", "sr_std"]
    md, _ = report.write_markdown_csv(
        ctx.out, "data_efficiency", f"Data efficiency ({ctx.family} preset; mean ± std over test sessions × seeds)",
        ["Dataset", "Method", "Fraction", "Rows", "R²", "SR"],
        [[C.LABEL.get(s["dataset"], s["dataset"]), s["method"], s["fraction"], s["n"],
          report.fmt_pm(s["r2_mean"], s["r2_std"]), report.fmt_pm(s["sr_mean"], s["sr_std"])] for s in summary],
        cols, [[s[c] for c in cols] for s in summary],
        notes="Rows: cells × test sessions. BrainVLA: one seed (stage B/C take none); POYO/LSTM: every --seeds.")
    C.finish(ctx, md, dict(summary=summary, rows=rows, figures=[str(p) for p in figs]), "data_efficiency")
    return summary


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
