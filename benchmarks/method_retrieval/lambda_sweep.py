"""Stage C with another λ_align on a finished quickstart's store and stage-B policy (docs/method.md, session 9).

    python benchmarks/method_retrieval/lambda_sweep.py QUICKSTART_DIR {h1|m2} LAMBDA OUT

Trains stage C with ``dataclasses.replace(tiny-d1/-d2, lambda_align=LAMBDA)`` (everything else the preset's) into
OUT/encoder, rolls it out causally on the test sessions (OUT/rollout) and scores held-out and training instruction
retrieval — the quickstart's own ``stage_c``, ``rollout_report`` and ``instruction_retrieval``. Prints one JSON line
and writes OUT/result.json.
"""
import dataclasses
import json
import sys
import time
from pathlib import Path

from brainvla_jax.config import get_pipeline
from brainvla_jax.stages import encoder, rollout

qs, ds, lam, out = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3]), Path(sys.argv[4])
cfg = dataclasses.replace(get_pipeline({"h1": "tiny-d1", "m2": "tiny-d2"}[ds]), lambda_align=lam)
store, pol = qs / ds / "episodes.h5", qs / ds / "policy"
t0 = time.time()
r = encoder.stage_c(cfg, store, out / "encoder", pol, objective="both", progress=False)
t1 = time.time()
rows = rollout.rollout_report(cfg, store, pol, out / "encoder", out / "rollout", split="test", videos=0, progress=False)
ret = {s: encoder.instruction_retrieval(cfg, store, out / "encoder", pol, split=s) for s in ("test", "train")}
(out / "result.json").write_text(json.dumps(dict(ds=ds, lam=lam, stage_c=r, stage_c_s=round(t1 - t0), rows=rows,
                                                 retrieval=ret), indent=1, default=float))
print(json.dumps(dict(ds=ds, lam=lam, r2=rows[0]["r2_mean"], sr=rows[0]["sr_mean"], best=r.get("best_step"),
                      top1=ret["test"]["top1"], top5=ret["test"]["top5"], train_top1=ret["train"]["top1"],
                      stage_c_s=round(t1 - t0))))
