"""Table "Modality ablation": one trained BrainVLA model, modalities removed at inference only.

The 7 rows of the paper (full, neural+vision, neural+proprio, vision+proprio, neural, vision, proprio) run as one
batched causal-rollout pass over the test sessions (every episode replicated per variant, the modality flags in
the batch: white image, zero proprio, zero neural latents; ``brainvla_jax.policy.MODALITIES``).

    python -m experiments.ablation_modality --preset tiny --out runs/exp

Writes ``ablation_modality.md/.csv/.json/.png``.
"""

from __future__ import annotations

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

LABELS = {"full": "BrainVLA", "neural+vision": "Neural+Vision", "neural+proprio": "Neural+Proprio",
          "vision+proprio": "Vision+Proprio", "neural": "Neural", "vision": "Vision", "proprio": "Proprio"}
#: The paper's Table "Modality ablation" (R², SR on D1, D2).
PAPER = {"BrainVLA": (0.65, 0.77, 0.46, 1.00), "Neural+Vision": (0.35, 0.39, 0.45, 0.99),
         "Neural+Proprio": (0.27, 0.29, -0.04, 0.03), "Vision+Proprio": (0.24, 0.25, 0.17, 0.87),
         "Neural": (0.15, 0.11, -0.06, 0.43), "Vision": (0.11, 0.19, 0.20, 0.75), "Proprio": (-1.01, 0.03, -30.34, 0.00)}


def parser():
    return C.make_parser(__doc__.split("\n")[0])


def run(args) -> list[dict]:
    from brainvla_jax.policy import MODALITIES

    ctx = C.context_from_args(args)
    cache.preflight(ctx)
    rows = []
    for ds in ctx.datasets:
        res = cache.ensure_rollouts(ctx, ds, list(MODALITIES))
        for name, m in MODALITIES.items():
            mark = lambda on: "✓" if on else "✗"
            rows.append(C.row_of(res[name], LABELS[name], variant=name, neural=mark(m.neural), vision=mark(m.vision),
                                 proprio=mark(m.proprio)))
    md, _ = report.write_method_table(rows, ctx.out, "ablation_modality",
                                 f"Modality ablation ({ctx.family} preset; the trained model fixed, modalities removed "
                                 "at inference; mean ± std over test sessions)", ctx.datasets,
                                 extra_cols=("neural", "vision", "proprio"), first_col="Variant",
                                 notes="Removed vision = white image, removed proprio = zeros, removed neural = zero "
                                       "latents in the 38 neural slots.")
    report.method_figure(rows, ctx.datasets, ctx.out / "ablation_modality.png", "Modality ablation (test sessions)")
    C.finish(ctx, md, dict(rows=rows, paper=PAPER), "ablation_modality")
    return rows


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
