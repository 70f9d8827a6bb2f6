"""The "w/o VLA" ablation's lightweight decoder on the same neural inputs: the spike encoder's latents,
mean-pooled, through a two-layer MLP to the current bin's velocity (ours: the paper gives no sizes; hidden
width = the encoder's). Trained like the POYO baseline (same batches, targets, budget, early stopping),
K cells in one vmapped program (:func:`brainvla_jax.sweep.trainers.poyo_fit_group`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from brainvla_jax.encoder.model import SpikeEncoder


class MLPDecoder(nnx.Module):
    """Spike tokens ``[B, L] x 4`` -> velocity ``float32 [B, 1, out_dim]`` (POYOReadout's signature)."""

    def __init__(self, cfg, rngs: nnx.Rngs):
        e = cfg.encoder
        self.cfg = cfg
        self.encoder = SpikeEncoder(e, rngs)
        self.l1 = nnx.Linear(e.dim, e.dim, rngs=rngs)
        self.l2 = nnx.Linear(e.dim, cfg.out_dim, rngs=rngs)

    def __call__(self, unit, time, type_, mask, *, query_time=None, dropout_key=None, unit_bias=None) -> jax.Array:
        del query_time
        lat = self.encoder.encode_latents(unit, time, type_, mask, dropout_key=dropout_key, unit_bias=unit_bias)
        h = jax.nn.gelu(self.l1(jnp.mean(lat.astype(jnp.float32), axis=1)))
        return self.l2(h)[:, None, :].astype(jnp.float32)


def fit_decode_group(store, cfg, cells, eps, mesh=None, progress: bool = False) -> list[dict]:
    """Train K ``mlp`` cells in one program and decode the test episodes: per cell {session: [T, D]}."""
    import numpy as np

    from brainvla_jax.sweep import engine, trainers

    mesh = mesh or engine.cell_mesh()
    L = trainers.poyo_token_len(store, cfg)
    states, data = trainers.poyo_fit_group(store, cfg, cells, mesh=mesh, token_len=L, make_model=MLPDecoder,
                                           progress=progress)
    k = int(jax.tree.leaves(states)[0].shape[0])
    scales = np.stack([d.scale for d in data] + [data[0].scale] * (k - len(data)))
    return trainers.poyo_decode(store, eps, trainers.poyo_forward(states, mesh), scales, spike_norm_s=cfg.spike_norm_s)
