"""Align-only training of the tiny spike encoder (batch 32, lr 1e-3) against a random orthonormal target table
(separable by construction, docs/method.md §3.3's control), with or without the spike-rate normalisation
(``StoreSampler(spike_norm_s=H)``, docs/method.md "Session 2026-12-22 (15)"); top-1 retrieval on 256 fixed
samples per split every 100 steps.  usage: align_norm.py STORE STEPS NORM(0|1) OUT.txt [H_SECONDS]"""
import sys, time, csv, numpy as np, jax, jax.numpy as jnp
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data.samples import StoreSampler
from brainvla_jax.config import get_pipeline
from brainvla_jax.stages.encoder import _encoder_state
from brainvla_jax.train.loop import make_encoder_step
from brainvla_jax.align import mean_over_latents
path, steps, norm, outcsv = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
store = EpisodeStore(path); ds = store.dataset
cfg = get_pipeline("tiny-d1" if ds == "h1" else "tiny-d2")
n_ins = 18 if ds == "h1" else 17
T = np.linalg.qr(np.random.default_rng(0).standard_normal((64, n_ins)))[0].T.astype(np.float32)
lang = jnp.asarray(T); Tn = T
state, ecfg = _encoder_state(cfg, store, T.shape[1], 1e-3)
step_fn = jax.jit(make_encoder_step("align"))
cal = float(sys.argv[5]) if norm else 0.0
tr = StoreSampler(store, "train", 32, seed=1, spike_norm_s=cal)
evals = {}
for sp, seed in (("train", 11), ("val", 12), ("test", 13)):
    s = StoreSampler(store, sp, 64, seed=seed, spike_norm_s=cal)
    evals[sp] = [s.batch(i, names=("instruction_id",)) for i in range(4)]
def keys(b):
    d = {k: jnp.asarray(b[k]) for k in ("unit", "time", "type", "mask")}
    if "unit_bias" in b: d["unit_bias"] = jnp.asarray(b["unit_bias"])
    return d
enc = jax.jit(lambda st, d: mean_over_latents(st.model().encoder(d["unit"], d["time"], d["type"], d["mask"], unit_bias=d.get("unit_bias"))))
def retrieval(state):
    r = {}
    for sp, bl in evals.items():
        h1 = n = 0
        for b in bl:
            z = np.array(enc(state, keys(b))); z /= np.linalg.norm(z, axis=1, keepdims=True) + 1e-12
            o = np.argsort(-(z @ Tn.T), axis=1); y = b["instruction_id"]
            h1 += (o[:, 0] == y).sum(); n += len(y)
        r[sp] = h1 / n
    return r
f = open(outcsv, "w"); t0 = time.time(); la = []
for step in range(steps):
    b = tr.batch(step, names=("instruction_id",))
    ids = jnp.asarray(b["instruction_id"], jnp.int32)
    batch = dict(keys(b), instruction_ids=ids, z_lang=lang[ids])
    state, m = step_fn(state, batch); la.append(float(m["align_loss"]))
    if (step + 1) % 100 == 0:
        r = retrieval(state)
        line = f"norm={norm} step {step+1} loss {np.mean(la[-50:]):.3f} top1 train {r['train']:.3f} val {r['val']:.3f} test {r['test']:.3f} {time.time()-t0:.0f}s"
        print(line, flush=True); f.write(line + "\n"); f.flush()
