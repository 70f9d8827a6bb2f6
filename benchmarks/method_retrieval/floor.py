"""Alignment loss of a *perfect* encoder (z^N = the target of its own instruction) vs a constant encoder, per
target table and logit scale, batch 32 drawn from the training class frequencies (D2 / D1)."""
import numpy as np, jax.numpy as jnp
from brainvla_jax.align import multi_positive_contrastive_loss
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.data.samples import StoreSampler
for ds in ("m2", "h1"):
    store = EpisodeStore(f"/tmp/m1/{ds}.h5")
    y_all = store.bins(StoreSampler(store, "train", 1).data.rows, ("instruction_id",))["instruction_id"]
    tabs = np.load(f"/tmp/m1/targets_{ds}.npz")
    rng = np.random.default_rng(0)
    ys = [rng.choice(y_all, 32) for _ in range(50)]
    for k in ("raw", "centred", "ctxc", "ortho"):
        T = tabs[k]
        out = []
        for s in (14.29, 100.0):
            perf = np.mean([float(multi_positive_contrastive_loss(jnp.asarray(T[y]), jnp.asarray(T[y]), jnp.asarray(y), jnp.log(s))) for y in ys])
            const = np.mean([float(multi_positive_contrastive_loss(jnp.ones((32, T.shape[1])), jnp.asarray(T[y]), jnp.asarray(y), jnp.log(s))) for y in ys])
            out.append(f"s={s:5.1f}: perfect {perf:.3f} constant {const:.3f}")
        print(ds, f"{k:8s}", " | ".join(out))
