"""Table "Component ablation": BrainVLA with one component removed, R² and SR on D1 and D2.

Rows (``brainvla_jax.stages.ablation``): BrainVLA; w/o VLA adaptation (stage B without LoRA, a stage C encoder
trained against that un-adapted policy); w/o language (stage C on the action loss only, λ_align = 0);
w/o vision (``PipelineConfig.frames = "white"``: white images in stage B and stage C training and in every
rollout observation); w/o VLA (the lightweight MLP decoder on the same spike tokens, through the sweep).
BrainVLA variants are scored by causal closed-loop rollouts on the test sessions; the MLP's SR comes from
open-loop replay of its decoded velocities (D1) or from the decoded velocities (D2). Numbers are mean ± std
over test sessions.

    python -m experiments.component_ablation --preset tiny --out runs/exp
    python -m experiments.component_ablation --preset paper --data /data/falcon --base /models/openvla-7b --out runs/paper

Writes ``component_ablation.md/.csv/.json/.png``.
"""

from __future__ import annotations

from brainvla_jax import report
from brainvla_jax.stages import ablation
from experiments import _common as C

#: The paper's "Component ablation" table rows (order).
ROWS = ablation.COMPONENTS


def parser():
    ap = C.make_parser(__doc__.split("\n")[0])
    ap.add_argument("--variants", default=",".join(ROWS), help=f"comma-separated subset of {', '.join(ROWS)}")
    return ap


def run(args) -> list[dict]:
    ctx = C.context_from_args(args)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        if v not in ROWS:
            from brainvla_jax.config import did_you_mean

            raise ValueError(f"unknown --variants entry {v!r}: expected {', '.join(ROWS)}.{did_you_mean(v, ROWS)}")
    ablation.preflight(ctx, variants)
    rows = [ablation.variant_result(ctx, ds, v) for ds in ctx.datasets for v in variants]
    md, _ = report.write_method_table(rows, ctx.out, "component_ablation",
                                      f"Component ablation ({ctx.family} preset; mean ± std over test sessions)",
                                      ctx.datasets, notes="w/o vision: white frames in stage B, stage C and rollouts.")
    report.method_figure(rows, ctx.datasets, ctx.out / "component_ablation.png", "Component ablation (test sessions)")
    C.finish(ctx, md, dict(rows=rows), "component_ablation")
    return rows


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
