"""Stage C on D2 with the fixed language targets (language targets monkeypatched into the stage), then held-out
retrieval per saved step (train/val/test) and the closed-loop BrainVLA rollout.
usage: stagec_exp.py OUT TARGET LAMBDA STEPS"""
import dataclasses, functools, json, sys, time
from pathlib import Path
import numpy as np, jax.numpy as jnp
from brainvla_jax.stages import encoder as encoder_stage, policy as policy_stage, rollout as rollout_stage
from brainvla_jax.config import get_pipeline
from brainvla_jax.train import checkpoint as ckmod
from vla_bridge.policy import TorchVLAPolicy

out, target, lam, steps = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
STORE, POL = "/tmp/m1/m2.h5", "/tmp/m11/m2/policy"
_orig = TorchVLAPolicy.language_targets
TorchVLAPolicy.language_targets = lambda self, ins=None, target_=target: _orig(self, ins, target=target_)

class KeepAll(ckmod.Checkpointer):  # keep every checkpoint of ckpt/ for the retrieval-vs-step curve
    def __init__(self, directory, keep=3):
        super().__init__(directory, keep=None if Path(directory).name == "ckpt" else keep)
ckmod.Checkpointer = KeepAll

cfg = dataclasses.replace(get_pipeline("tiny-d2"), stage_b_pool=512, stage_c_steps=steps, lambda_align=lam,
                          stage_c_patience=None)
t0 = time.time()
r = encoder_stage.stage_c(cfg, STORE, out / "encoder", POL, progress=False)
print("stage C", r, time.time() - t0, flush=True)

# retrieval per saved step
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data.samples import StoreSampler
from brainvla_jax.data import instructions as instr
from brainvla_jax.align import mean_over_latents
from flax import nnx
store = EpisodeStore(STORE)
policy = policy_stage.load_trained_policy(POL, store)
lang = np.array(policy.language_targets(list(instr.instructions("m2"))), np.float32)
lang /= np.linalg.norm(lang, axis=1, keepdims=True)
meta = json.loads((out / "encoder" / "encoder.json").read_text())
like, _ = encoder_stage._encoder_state(cfg, store, meta["out_dim"], 1e-3)
ck = ckmod.Checkpointer(out / "encoder" / "ckpt", keep=None)
evals = {sp: [StoreSampler(store, sp, 64, seed=s).batch(i, names=("instruction_id",)) for i in range(4)]
         for sp, s in (("train", 11), ("val", 12), ("test", 13))}
rows = []
for st in ck.all_steps():
    state, _ = ck.restore(like=like, step=st)
    model = nnx.merge(state.graphdef, state.params, state.frozen)
    row = {"step": st}
    for sp, bl in evals.items():
        h1 = h5 = n = 0
        for b in bl:
            z = np.array(mean_over_latents(model.encoder(jnp.asarray(b["unit"]), jnp.asarray(b["time"]), jnp.asarray(b["type"]), jnp.asarray(b["mask"]))))
            z /= np.linalg.norm(z, axis=1, keepdims=True) + 1e-12
            o = np.argsort(-(z @ lang.T), 1); y = b["instruction_id"]
            h1 += (o[:, 0] == y).sum(); h5 += (o[:, :5] == y[:, None]).any(1).sum(); n += len(y)
        row[f"{sp}_top1"], row[f"{sp}_top5"] = h1 / n, h5 / n
    rows.append(row); print("retrieval", row, flush=True)
json.dump(rows, open(out / "retrieval_by_step.json", "w"))
print("retrieval test (pipeline, best ckpt)", encoder_stage.instruction_retrieval(cfg, STORE, out / "encoder", POL), flush=True)
rows = rollout_stage.rollout_report(cfg, STORE, POL, out / "encoder", out / "rollout", videos=0, progress=False)
print("brainvla", rows, time.time() - t0, flush=True)
