"""Figure "neural–language similarity": the instruction × instruction cosine-similarity matrix of held-out
neural embeddings (stage C encoder output mean-pooled over latents, averaged per instruction) beside the same
matrix of the frozen policy's language embeddings, with held-out instruction retrieval (top-1 / top-5).

    python -m experiments.alignment_matrix --preset tiny --out runs/exp
    python -m experiments.alignment_matrix --preset paper --data /data/falcon --base /models/openvla-7b --out runs/paper

Writes ``alignment_matrix.md/.csv`` (per dataset: retrieval, chance, the off-diagonal correlation of the two
matrices), ``alignment_matrix_<ds>.png`` (two heatmaps) and ``alignment_matrix.json`` (the matrices).
"""

from __future__ import annotations

from brainvla_jax import report
from brainvla_jax.stages import alignment, cache, encoder
from experiments import _common as C


def parser():
    ap = C.make_parser(__doc__.split("\n")[0])
    ap.add_argument("--split", default="test", help="held-out split whose samples are embedded")
    ap.add_argument("--batches", type=int, default=16, help="sample batches (of 32) embedded per dataset")
    return ap


def run(args) -> list[dict]:
    ctx = C.context_from_args(args)
    if args.batches < 1:
        raise ValueError(f"--batches must be ≥ 1, got {args.batches}.")
    cache.preflight(ctx)
    rows, mats = [], {}
    for ds in ctx.datasets:
        cfg = ctx.cfg(ds)
        store = cache.ensure_store(ctx, ds)
        pol = cache.ensure_policy(ctx, ds, lora=True)
        enc = cache.ensure_encoder(ctx, ds, pol)
        emb = alignment.instruction_embeddings(cfg, store, enc, pol, split=args.split, n_batches=args.batches)
        neural, lang = alignment.cosine_matrix(emb["neural"]), alignment.cosine_matrix(emb["language"])
        ret = encoder.instruction_retrieval(cfg, store, enc, pol, split=args.split, n_batches=args.batches)
        corr = alignment.offdiag_correlation(neural, lang)
        rows.append(dict(dataset=ds, top1=ret["top1"], top5=ret["top5"], chance_top1=ret["chance_top1"],
                         n=ret["n"], n_instructions=ret["n_instructions"],
                         instructions_seen=int((emb["counts"] > 0).sum()), offdiag_corr=corr))
        mats[ds] = dict(neural=neural.tolist(), language=lang.tolist(), counts=emb["counts"].tolist(),
                        instructions=emb["instructions"])
        report.similarity_heatmaps([neural, lang], ["neural (held-out, mean per instruction)", "language"],
                                   ctx.out / f"alignment_matrix_{ds}.png",
                                   f"{C.LABEL.get(ds, ds)}: cosine similarity ({ctx.family} preset)")
    cols = ["dataset", "top1", "top5", "chance_top1", "n", "n_instructions", "instructions_seen", "offdiag_corr"]
    md, _ = report.write_markdown_csv(
        ctx.out, "alignment_matrix", f"Neural–language alignment ({ctx.family} preset, {args.split} split)",
        ["Dataset", "Top-1", "Top-5", "Chance top-1", "Samples", "Instructions", "Seen", "Off-diag. corr."],
        [[C.LABEL.get(r["dataset"], r["dataset"]), report.fmt(r["top1"]), report.fmt(r["top5"]),
          report.fmt(r["chance_top1"]), r["n"], r["n_instructions"], r["instructions_seen"],
          report.fmt(r["offdiag_corr"])] for r in rows],
        cols, [[r[c] for c in cols] for r in rows],
        notes="Off-diag. corr.: Pearson correlation of the off-diagonal entries of the neural and language "
              "similarity matrices (instructions with held-out samples only).")
    C.finish(ctx, md, dict(rows=rows, matrices=mats), "alignment_matrix")
    return rows


def main(argv=None):
    return C.run_main(run, parser(), argv)


if __name__ == "__main__":
    main()
