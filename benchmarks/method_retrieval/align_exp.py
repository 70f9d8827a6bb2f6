"""Align-only training of the tiny spike encoder against a chosen language-target table; retrieval top-1/top-5
on fixed train/val/test sample sets vs step.  usage: align_exp.py STORE TARGET STEPS BATCH LR OUTCSV
TARGET: raw | centred | ortho | ctx | ctxc   (table source: /tmp/m1/targets_<ds>.npz)"""
import sys, time, csv, numpy as np, jax, jax.numpy as jnp
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data.samples import StoreSampler
from brainvla_jax.config import get_pipeline
from brainvla_jax.stages.encoder import _encoder_state
from brainvla_jax.train.loop import make_encoder_step
from brainvla_jax.align import mean_over_latents

path, target, steps, bs, lr, outcsv = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), sys.argv[6]
drop, swap = (float(sys.argv[7]), float(sys.argv[8])) if len(sys.argv) > 8 else (0.0, 0.0)
from brainvla_jax.data.augment import drift_augment
store = EpisodeStore(path)
ds = store.dataset
cfg = get_pipeline("tiny-d1" if ds == "h1" else "tiny-d2")
T = np.load(f"/tmp/m1/targets_{ds}.npz")[target].astype(np.float32)
lang = jnp.asarray(T)
Tn = T / np.linalg.norm(T, axis=1, keepdims=True)
state, ecfg = _encoder_state(cfg, store, T.shape[1], lr)
step_fn = jax.jit(make_encoder_step("align"))
tr = StoreSampler(store, "train", bs, seed=1)
evals = {}
for sp, seed in (("train", 11), ("val", 12), ("test", 13)):
    s = StoreSampler(store, sp, 64, seed=seed)
    evals[sp] = [s.batch(i, names=("instruction_id",)) for i in range(4)]  # 256 samples
enc = jax.jit(lambda st, u, t, ty, m: mean_over_latents(st.model().encoder(u, t, ty, m)))
def retrieval(state):
    r = {}
    for sp, bl in evals.items():
        h1 = h5 = n = 0
        for b in bl:
            z = np.array(enc(state, jnp.asarray(b["unit"]), jnp.asarray(b["time"]), jnp.asarray(b["type"]), jnp.asarray(b["mask"])))
            z /= np.linalg.norm(z, axis=1, keepdims=True) + 1e-12
            o = np.argsort(-(z @ Tn.T), axis=1); y = b["instruction_id"]
            h1 += (o[:, 0] == y).sum(); h5 += (o[:, :5] == y[:, None]).any(1).sum(); n += len(y)
        r[sp] = (h1 / n, h5 / n)
    return r
f = open(outcsv, "w", newline=""); w = csv.writer(f)
w.writerow(["step", "align_loss", "logit_scale", "train_top1", "val_top1", "test_top1", "train_top5", "val_top5", "test_top5", "sec"])
t0 = time.time(); la = []
for step in range(steps):
    b = tr.batch(step, names=("instruction_id",))
    if drop or swap:
        b = drift_augment(b, np.random.default_rng([7, step]), tr.n_units, drop, swap)
    ids = jnp.asarray(b["instruction_id"], jnp.int32)
    batch = dict(unit=jnp.asarray(b["unit"]), time=jnp.asarray(b["time"]), type=jnp.asarray(b["type"]), mask=jnp.asarray(b["mask"]),
                 instruction_ids=ids, z_lang=lang[ids])
    state, m = step_fn(state, batch)
    la.append(float(m["align_loss"]))
    if (step + 1) % max(1, steps // 8) == 0 or step == 0:
        r = retrieval(state)
        row = [step + 1, np.mean(la[-50:]), float(m["logit_scale"])] + [r[s][0] for s in ("train", "val", "test")] + [r[s][1] for s in ("train", "val", "test")] + [time.time() - t0]
        w.writerow([f"{x:.4f}" if isinstance(x, float) else x for x in row]); f.flush()
        print(target, " ".join(f"{x:.3f}" if isinstance(x, float) else str(x) for x in row), flush=True)
