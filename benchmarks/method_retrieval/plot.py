import csv, matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
fig, axes = plt.subplots(1, 2, figsize=(11, 4))
for ax, ds, runs in ((axes[0], "m2", ("raw", "centred", "ortho")), (axes[1], "h1", ("raw", "ctxw"))):
    for run, c in zip(runs, ("C0", "C1", "C2")):
        rows = list(csv.DictReader(open(f"/tmp/m1/al_{ds}_{run}.csv")))
        st = [int(r["step"]) for r in rows]
        lab = {"raw": "token mean (paper)", "centred": "centred", "ortho": "orthonormal (control)", "ctxw": "contextual whitened (ours)"}[run]
        for sp, ls in (("train", "-"), ("val", "--"), ("test", ":")):
            ax.plot(st, [float(r[f"{sp}_top1"]) for r in rows], ls, color=c, label=f"{lab} {sp}")
    ax.axhline(0.8, color="k", lw=0.5); ax.set_xlabel("align-only step (batch 32)"); ax.set_ylabel("retrieval top-1")
    ax.set_title({"m2": "D2 (17 instructions)", "h1": "D1 (18 instructions)"}[ds]); ax.legend(fontsize=6); ax.set_ylim(0, 1)
fig.tight_layout(); fig.savefig("/work/wt-m1/docs/img/retrieval_align_only.png", dpi=110)
