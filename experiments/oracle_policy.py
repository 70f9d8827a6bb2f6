"""Table "VLA adaptation with language and vision (oracle policy)": the language-conditioned closed-loop rollout.

The stage B policy gets the segment's/trial's language instruction and the evolving rendered observation (no
neural input; what ``stages.rollout.rollout_report(encoder_dir=None)`` evaluates) on the test sessions. Two rows, as in
the paper: "OpenVLA + task heads" (frozen backbone, learnable action head + proprio projector; stage B with
``lora=False``) and "OpenVLA + LoRA + task heads" (``lora=True``, the policy BrainVLA's stage C uses).

    python -m experiments.oracle_policy --preset tiny --out runs/exp

Writes ``oracle.md/.csv/.json/.png``.
"""

from __future__ import annotations

from brainvla_jax import report
from brainvla_jax.stages import cache
from experiments import _common as C

ROWS = (("heads", "OpenVLA + task heads"), ("lora", "OpenVLA + LoRA + task heads"))
#: The paper's Table "VLA adaptation" (mean R², SR on D1, D2; OpenVLA-7B).
PAPER = {"OpenVLA + task heads": (0.86, 0.85, 0.39, 0.99), "OpenVLA + LoRA + task heads": (0.89, 0.97, 0.49, 1.00)}


def parser():
    ap = C.make_parser(__doc__.split("\n")[0], stages=("store", "policy"))
    ap.add_argument("--rows", default="heads,lora", help="which policies: heads (no LoRA), lora")
    return ap


def run(args) -> list[dict]:
    ctx = C.context_from_args(args)
    want = [w.strip() for w in args.rows.split(",") if w.strip()]
    names = dict(ROWS)
    bad = [w for w in want if w not in names]
    if bad or not want:
        raise ValueError(f"--rows {args.rows!r}: expected a comma-separated subset of heads, lora.")
    cache.preflight(ctx, [w == "lora" for w in want])
    rows = []
    for ds in ctx.datasets:
        for tag, label in ROWS:
            if tag in want:
                res = cache.ensure_rollouts(ctx, ds, ["full"], oracle=tag)["full"]
                rows.append(C.row_of(res, label, lora="yes" if tag == "lora" else "no"))
    md, _ = report.write_method_table(rows, ctx.out, "oracle", f"VLA adaptation with language and vision (oracle policy; "
                                 f"{ctx.family} preset; mean ± std over test sessions)", ctx.datasets,
                                 extra_cols=("lora",), first_col="Policy",
                                 notes="Language-conditioned causal closed-loop rollouts of the stage B policy.")
    report.method_figure(rows, ctx.datasets, ctx.out / "oracle.png", "Oracle (language-conditioned) policy")
    C.finish(ctx, md, dict(rows=rows, paper=PAPER), "oracle")
    return rows


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
