"""Staged vs joint stage C: alignment first, then the joint objective, against the joint objective from step 0.

Joint: BrainVLA's stage C as trained everywhere else (L_action + λ·L_align from the first step;
``cache.ensure_encoder``, shared with the other scripts). Staged: the same budget split in two phases against
the same stage B policy — ``--align-fraction`` of the steps on L_align alone, then the rest on
L_action + λ·L_align starting from that encoder (``stages.encoder.stage_c(init_from=...)``; fresh optimizer).
Both arms get the same total number of stage C steps (the joint run's budget, read from its run record);
early stopping can end either earlier, and the table gives the steps each actually ran.

(ours: the issue's reading, "align then action vs the joint objective". The paper's appendix "Staged vs.
Joint Training" compares another thing — stage B then stage C vs training encoder, LoRA and heads together
from neural input — which this script does not reproduce.)

Per dataset and arm: R² and SR of causal closed-loop rollouts on the test sessions (mean ± std over
sessions) and held-out instruction retrieval top-1 / top-5 (``stages.encoder.instruction_retrieval``).

    python -m experiments.staged_vs_joint --preset tiny --out runs/exp
    python -m experiments.staged_vs_joint --preset paper --data /data/falcon --base /models/openvla-7b --out runs/paper

Writes ``staged_vs_joint.md/.csv/.json`` and ``staged_vs_joint_<ds>.png`` (both arms' training curves).
"""

from __future__ import annotations

import json
from pathlib import Path

from brainvla_jax import report
from brainvla_jax.stages import ablation, cache, encoder
from experiments import _common as C

ARMS = {"staged": "Staged (align → joint)", "joint": "Joint"}


def parser():
    ap = C.make_parser(__doc__.split("\n")[0])
    ap.add_argument("--align-fraction", type=float, default=0.5,
                    help="share of the stage C budget spent on the alignment objective alone (staged arm)")
    ap.add_argument("--batches", type=int, default=16, help="held-out sample batches (of 32) for retrieval")
    return ap


def _steps_run(d: Path) -> int:
    return int(json.loads((Path(d) / "encoder.json").read_text())["steps"])


def _dataset_rows(ctx, ds: str, args) -> list[dict]:
    """The two arms' rows of one dataset (rollout R²/SR, retrieval, steps) and their training-curve figure."""
    cfg = ctx.cfg(ds)
    store = cache.ensure_store(ctx, ds)
    pol = cache.ensure_policy(ctx, ds, lora=True)
    joint = cache.ensure_encoder(ctx, ds, pol)
    total = ablation.stage_c_budget(joint)
    align_steps = max(1, int(round(args.align_fraction * total)))
    staged = ablation.ensure_staged_encoder(ctx, ds, pol, total, align_steps)
    encs = {"staged": staged["joint"], "joint": joint}
    scored = {"joint": ablation.variant_result(ctx, ds, "full"),
              "staged": ablation.scored_rollout(ctx, ds, cfg, pol, staged["joint"], ARMS["staged"],
                                                ctx.dir(ds) / "staged_vs_joint" / "rollout.json")}
    n_align = _steps_run(staged["align"])
    rows = []
    for arm, enc in encs.items():
        ret = encoder.instruction_retrieval(cfg, store, enc, pol, split="test", n_batches=args.batches)
        r = scored[arm]
        rows.append(dict(method=ARMS[arm], arm=arm, dataset=ds, **{k: r[k] for k in report.ROW_KEYS},
                         top1=ret["top1"], top5=ret["top5"], chance_top1=ret["chance_top1"], n_retrieval=ret["n"],
                         budget=total, steps_align=n_align if arm == "staged" else 0, steps_joint=_steps_run(enc),
                         encoder_dir=str(enc)))
    report.training_curves({ARMS["staged"]: [(staged["align"] / "log.csv", 0), (staged["joint"] / "log.csv", n_align)],
                            ARMS["joint"]: [(Path(joint) / "log.csv", 0)]},
                           ctx.out / f"staged_vs_joint_{ds}.png",
                           title=f"{C.LABEL.get(ds, ds)}: stage C, staged vs joint ({ctx.family} preset; dashed: "
                                 "end of the align phase, whose val_loss is L_align alone)",
                           marks={ARMS["staged"]: n_align})
    return rows


def run(args) -> list[dict]:
    ctx = C.context_from_args(args)
    if not 0 < args.align_fraction < 1:
        raise ValueError(f"--align-fraction must be in (0, 1), got {args.align_fraction}.")
    if args.batches < 1:
        raise ValueError(f"--batches must be ≥ 1, got {args.batches}.")
    cache.preflight(ctx)
    rows = [r for ds in ctx.datasets for r in _dataset_rows(ctx, ds, args)]
    cols = ["dataset", "arm", "budget", "steps_align", "steps_joint", *report.ROW_KEYS, "top1", "top5",
            "chance_top1", "n_retrieval"]
    md, _ = report.write_markdown_csv(
        ctx.out, "staged_vs_joint", f"Staged vs joint stage C ({ctx.family} preset; mean ± std over test sessions)",
        ["Dataset", "Arm", "Steps (align + joint) / budget", "R²", "SR", "Top-1", "Top-5", "Chance top-1"],
        [[C.LABEL.get(r["dataset"], r["dataset"]), r["method"], f"{r['steps_align']} + {r['steps_joint']} / {r['budget']}",
          report.fmt_pm(r["r2_mean"], r["r2_std"]), report.fmt_pm(r["sr_mean"], r["sr_std"]), report.fmt(r["top1"]),
          report.fmt(r["top5"]), report.fmt(r["chance_top1"])] for r in rows],
        cols, [[r[c] for c in cols] for r in rows],
        notes="Both arms: the same stage B policy and the same stage C step budget; R²/SR from causal rollouts on "
              "the test sessions, retrieval on held-out test samples.")
    C.finish(ctx, md, dict(rows=rows, align_fraction=args.align_fraction), "staged_vs_joint")
    return rows


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
