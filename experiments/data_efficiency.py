"""Figure "data efficiency" (A): R² and SR against the fraction of D1 training episodes, BrainVLA vs POYO vs
LSTM, the spread across test sessions (and seeds) shaded.

Every cell trains on a fraction of the training episodes of every session; for fractions < 1 each seed draws its
own subset (``Sweep(subset="seeded")``, ``data.samples.keep_episodes``), the same one for the three methods.
POYO and LSTM cells run through the sweep's vmapped trainers (fractions × seeds of one method in one program);
BrainVLA cells (stage B + stage C on the cell's episodes, causal closed-loop rollouts) one after another through
the registered runner :mod:`brainvla_jax.sweep.brainvla` (stage B/C fix their own initialisation, so at
fraction 1 the seeds share one model). Every cell is scored on the same test episodes. Cells are cached in
``OUT/<ds>/data_efficiency/{baselines,brainvla}/``.

    python -m experiments.data_efficiency --preset tiny --out runs/exp
    python -m experiments.data_efficiency --preset debug --out /tmp/de --fractions 0.5,1.0 --seeds 0,1

Writes ``data_efficiency.md/.csv`` (mean ± std per method and fraction), ``data_efficiency.json``,
``data_efficiency/table.csv`` (one row per cell × test session) and ``data_efficiency/{r2,sr}_vs_fraction.png``.
"""

from __future__ import annotations

import numpy as np

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

LABELS = {"brainvla": "BrainVLA", "poyo": "POYO", "lstm": "RNN (LSTM)"}


def _values(text: str, what: str, cast=float) -> list:
    try:
        vals = [cast(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--{what} {text!r}: expected comma-separated numbers, e.g. 0.1,0.5,1.0.") from None
    if not vals:
        raise ValueError(f"--{what} {text!r} names no value.")
    return vals


def parse_fixed(text: str | None) -> dict:
    """``--fixed poyo_steps=200,lstm_hidden=32`` -> {field: value} (ints, floats, ``true`` / ``false``, ``none``;
    the sweep validates).

    >>> parse_fixed("poyo_steps=200,stage_c_lr=0.001,stage_b_holds=false")
    {'poyo_steps': 200, 'stage_c_lr': 0.001, 'stage_b_holds': False}
    """
    out: dict = {}
    for part in (p.strip() for p in (text or "").split(",") if p.strip()):
        k, sep, v = part.partition("=")
        if not sep or not k.strip():
            raise ValueError(f"--fixed {text!r}: expected FIELD=VALUE pairs like poyo_steps=200, got {part!r}.")
        v = v.strip()
        for cast in (int, float):
            try:
                v = cast(v)
                break
            except ValueError:
                pass
        out[k.strip()] = {"none": None, "true": True, "false": False}.get(v.lower(), v) if isinstance(v, str) else v
    return out


def parser():
    ap = C.make_parser(__doc__.split("\n")[0], datasets="h1", stages=("store",))
    ap.add_argument("--fractions", default="0.05,0.1,0.25,0.5,1.0", help="fractions of the training episodes")
    ap.add_argument("--seeds", default="0,1,2", help="seeds (each draws its own subset of episodes)")
    ap.add_argument("--brainvla-seeds", default=None,
                    help="seeds of the BrainVLA cells (each trains stage B + C; default: --seeds)")
    ap.add_argument("--methods", default="brainvla,poyo,lstm", help="comma-separated subset of brainvla,poyo,lstm")
    ap.add_argument("--fixed", default=None, help="PipelineConfig fields for every cell, e.g. poyo_steps=300")
    return ap


def _sweeps(ctx, ds: str, methods, fractions, seeds, fixed: dict, bv_seeds=None) -> list:
    """(name, Sweep) of the dataset: the baselines (one vmapped program per method) and BrainVLA."""
    from brainvla_jax.sweep import VARIANTS, Sweep

    cfg = ctx.cfg(ds)
    store = str(cache.ensure_store(ctx, ds))
    fixed = {"max_test_episodes": cfg.max_test_episodes, **fixed}
    if ctx.steps_b:
        fixed["stage_b_steps"] = ctx.steps_b
    if ctx.steps_c:
        fixed["stage_c_steps"] = ctx.steps_c
    axes = {"fraction": fractions, "seed": seeds}
    out = []
    base = [m for m in methods if m != "brainvla"]
    if base:
        out.append(("baselines", Sweep(store=store, dataset=ds, preset=cfg.name, subset="seeded", name="data_efficiency",
                                       fixed=fixed, axes={"variant": base, **axes})))
    if "brainvla" in methods:
        out.append(("brainvla", Sweep(store=store, dataset=ds, preset=cfg.name, subset="seeded", name="data_efficiency",
                                      fixed=fixed, variants=VARIANTS + ("brainvla",),
                                      axes={"variant": ["brainvla"], **axes, "seed": bv_seeds or seeds})))
    return out


def summarise(rows: list[dict], datasets, methods, fractions) -> list[dict]:
    """Mean ± std over test sessions × seeds per (dataset, method, fraction)."""
    out = []
    for ds in datasets:
        for m in methods:
            for f in fractions:
                sel = [r for r in rows if r["dataset"] == ds and r["variant"] == m and r["fraction"] == f]
                r2, sr = (np.array([r[k] for r in sel], float) for k in ("r2", "sr"))
                nan = float("nan")
                out.append(dict(dataset=ds, method=LABELS[m], fraction=f, n=len(sel),
                                seeds=len({r["seed"] for r in sel}), sessions=len({r["session"] for r in sel}),
                                r2_mean=float(np.nanmean(r2)) if len(sel) else nan, r2_std=float(np.nanstd(r2)) if len(sel) else nan,
                                sr_mean=float(np.nanmean(sr)) if len(sel) else nan, sr_std=float(np.nanstd(sr)) if len(sel) else nan))
    return out


def run(args) -> list[dict]:
    from brainvla_jax.sweep import register_runner, run_sweep
    from brainvla_jax.sweep import brainvla as bv
    from brainvla_jax.sweep.run import write_table

    ctx = C.context_from_args(args)
    fractions = _values(args.fractions, "fractions")
    seeds = _values(args.seeds, "seeds", int)
    bv_seeds = None if args.brainvla_seeds is None else _values(args.brainvla_seeds, "brainvla-seeds", int)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in LABELS:
            from brainvla_jax.config import did_you_mean

            raise ValueError(f"unknown --methods entry {m!r}: expected brainvla, poyo, lstm.{did_you_mean(m, list(LABELS))}")
    fixed = parse_fixed(args.fixed)
    cache.preflight(ctx, policies=())  # the data; no cached policy is used: each BrainVLA cell trains its own
    for ds in ctx.datasets:
        if "brainvla" in methods and ctx.cfg(ds).vla == "paper" and ctx.base is None:
            raise ValueError(f"{ctx.cfg(ds).name}: the BrainVLA cells train stage B, which needs --base (a local "
                             "OpenVLA-7B HF directory); or drop brainvla from --methods.")
    rows = []
    for ds in ctx.datasets:
        d = ctx.dir(ds) / "data_efficiency"
        register_runner(bv.VARIANT, bv.make_runner(ctx.base, progress=ctx.progress, models_dir=d / "brainvla" / "models"))
        for name, sw in _sweeps(ctx, ds, methods, fractions, seeds, fixed, bv_seeds):
            for r in run_sweep(sw, d / name, quiet=not ctx.progress, plot=False):
                rows.append(dict(r, dataset=ds, method=LABELS[r["variant"]]))
    out = ctx.out / "data_efficiency"
    write_table(rows, out)
    lines = ["dataset", "method"] if len(ctx.datasets) > 1 else ["method"]
    figs = report.plot_sweep(rows, lines + ["fraction", "seed"], out, x="fraction")
    summary = summarise(rows, ctx.datasets, methods, fractions)
    cols = ["dataset", "method", "fraction", "n", "seeds", "sessions", "r2_mean", "r2_std", "sr_mean", "sr_std"]
    md, _ = report.write_markdown_csv(
        ctx.out, "data_efficiency", f"Data efficiency ({ctx.family} preset; mean ± std over test sessions × seeds)",
        ["Dataset", "Method", "Fraction", "Seeds", "Test sessions", "R²", "SR"],
        [[C.LABEL.get(s["dataset"], s["dataset"]), s["method"], s["fraction"], s["seeds"], s["sessions"],
          report.fmt_pm(s["r2_mean"], s["r2_std"]), report.fmt_pm(s["sr_mean"], s["sr_std"])] for s in summary],
        cols, [[s[c] for c in cols] for s in summary],
        notes="Fractions < 1: each seed its own subset of training episodes (the same for every method). "
              "BrainVLA: stage B/C fix their initialisation, so at fraction 1 its seeds share one model.")
    C.finish(ctx, md, dict(summary=summary, rows=rows, figures=[str(p) for p in figs]), "data_efficiency")
    return summary


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
