"""Table "Decoding performance comparison": BrainVLA vs. the baselines, R² and SR on D1 and D2.

BrainVLA = stage B (LoRA-adapted policy) + stage C (spike encoder) evaluated by causal closed-loop rollouts on
the held-out test sessions; the baselines (``stages.baselines.run_baselines``; default Wiener filter, LSTM, POYO,
``--baselines all`` adds CycleGAN+WF, NDT2-style, NoMAD-inspired, SPINT and NDT3-style) decode the same sessions
causally and get their SR from open-loop replay of the decoded velocities. Rows marked "transductive" use
unlabelled held-out neural data; the NDT3-style row's previous-behaviour inputs are its own predictions.
Numbers are mean ± std over test sessions.

    python -m experiments.table1_decoding --preset tiny --out runs/exp
    python -m experiments.table1_decoding --preset tiny --out runs/exp --baselines all
    python -m experiments.table1_decoding --preset paper --data /data/falcon --base /models/openvla-7b --out runs/paper

Writes ``table1.md`` (paper layout), ``table1.csv`` (one line per method × dataset), ``table1.json``,
``table1.png`` (grouped bars).
"""

from __future__ import annotations

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

#: The paper's Table "Decoding performance comparison" (mean R², SR), for reference in the JSON.
PAPER = {"Wiener filter": (0.15, 0.13, 0.14, 0.19), "RNN (LSTM)": (0.32, 0.21, 0.18, 0.26),
         "CycleGAN+WF (transductive)": (-0.09, 0.07, -0.09, 0.12), "POYO": (0.14, 0.34, 0.12, 0.24),
         "NDT2-style": (0.21, 0.16, 0.23, 0.24), "NoMAD-inspired (transductive)": (0.18, 0.30, 0.23, 0.36),
         "SPINT (transductive)": (0.19, 0.06, 0.05, 0.15),
         "NDT3-style (prev. behaviour: own predictions)": (0.25, 0.18, 0.29, 0.27),
         "BrainVLA": (0.65, 0.77, 0.46, 1.00)}


def parser():
    ap = C.make_parser(__doc__.split("\n")[0])
    ap.add_argument("--baselines", default="default",
                    help="comma-separated: wiener, lstm, cyclegan, poyo, ndt2, nomad, spint, ndt3, or the groups "
                         "default (wiener, lstm, poyo) | extra | all | none")
    return ap


def run(args) -> list[dict]:
    ctx = C.context_from_args(args)
    cache.preflight(ctx)
    from brainvla_jax.baselines import resolve_baselines

    which = resolve_baselines(args.baselines)  # before any store is built: a typo fails at once
    rows = []
    for ds in ctx.datasets:
        for res in cache.ensure_baselines(ctx, ds, which):
            rows.append(C.row_of(res, res["method"]))
        full = cache.ensure_rollouts(ctx, ds, ["full"])["full"]
        rows.append(C.row_of(full, "BrainVLA"))
    md, _ = report.write_method_table(rows, ctx.out, "table1", f"Decoding performance comparison ({ctx.family} preset; "
                                 "mean ± std over test sessions)", ctx.datasets,
                                 notes="BrainVLA: causal closed-loop rollouts; baselines: causal decoding, SR from "
                                       "open-loop replay of the decoded velocities.")
    report.method_figure(rows, ctx.datasets, ctx.out / "table1.png", "Decoding performance (test sessions)")
    C.finish(ctx, md, dict(rows=rows, paper=PAPER), "table1")
    return rows


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
