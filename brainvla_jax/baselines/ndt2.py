"""NDT2-style baseline (Table 1, "NDT2"): a compact causal spatiotemporal Transformer trained from scratch.

Not NDT2 itself (Joel Ye et al. 2023 pretrain across many sessions and subjects, then fine-tune): the paper's
appendix calls its local model an "NDT2-style" implementation and so do we. What is kept from NDT2:

- tokens: the z-scored counts of one 20 ms bin are cut into **channel patches of 32** (zero-padded), each
  patch linearly embedded, plus learned **time** (position in the window), **space** (patch index) and
  **context** (recording session) embeddings;
- a pre-norm Transformer, **causal in time** (a token at bin t attends to every patch of bins ≤ t);
- **masked Poisson spike-count reconstruction** (a random ``mask_ratio`` of the patch tokens replaced by a
  learned mask token; their counts predicted as Poisson rates) plus a **behaviour readout** (MSE on velocity,
  from the mean of each bin's patch outputs), trained jointly in one pass (ours: NDT2 pretrains then tunes).

(ours) Held-out sessions have no context embedding of their own: row 0 of the context table is an
"unknown session" context, used for every validation / test session, and learned by replacing a training
window's context by it with probability ``context_dropout``. Decoding is windowed: bin k from the window of
the last ``window_bins`` bins (zero-padded before the session start), read at the last bin.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from brainvla_jax.baselines import binned
from brainvla_jax.baselines.binned import Block, TrainBudget, patchify
from brainvla_jax.config import resolve_preset
from brainvla_jax.train.loop import History


@dataclasses.dataclass(frozen=True)
class NDT2Config:
    dim: int = 256
    layers: int = 6
    heads: int = 4
    mlp_ratio: int = 4
    patch: int = 32
    window_bins: int = 50
    mask_ratio: float = 0.25
    recon_weight: float = 1.0
    context_dropout: float = 0.5

    def __post_init__(self):
        for f in ("dim", "layers", "heads", "mlp_ratio", "patch", "window_bins"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"NDT2Config.{f} must be >= 1; got {getattr(self, f)}.")
        for f in ("mask_ratio", "context_dropout"):
            if not 0 <= getattr(self, f) < 1:
                raise ValueError(f"NDT2Config.{f} must be in [0, 1); got {getattr(self, f)}.")


#: "paper": the spec's ~6 layers × 256, 4 heads, 1 s windows; "tiny": the 2-core CPU budget (ours).
PRESETS = {"paper": NDT2Config(),
           "tiny": NDT2Config(dim=64, layers=2, heads=4, mlp_ratio=2, window_bins=16)}


def ndt2_config(name: str = "paper", **overrides) -> NDT2Config:
    cfg = resolve_preset(name, PRESETS, kind="NDT2-style preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


class NDT2(nnx.Module):
    """z [B, W, N] (+ context [B], token mask [B, W, P]) → velocity [B, W, D], log-rates [B, W, P, patch]."""

    def __init__(self, cfg: NDT2Config, n_units: int, n_out: int, n_contexts: int, rngs: nnx.Rngs):
        self.cfg = cfg
        P, d = binned.n_patches(n_units, cfg.patch), cfg.dim
        init = jax.nn.initializers.normal(0.02)
        self.embed = nnx.Linear(cfg.patch, d, rngs=rngs)
        self.time_emb = nnx.Param(init(rngs.params(), (cfg.window_bins, d)))
        self.space_emb = nnx.Param(init(rngs.params(), (P, d)))
        self.ctx_emb = nnx.Param(init(rngs.params(), (n_contexts + 1, d)))  # row 0: unknown session
        self.mask_emb = nnx.Param(init(rngs.params(), (d,)))
        self.blocks = nnx.List([Block(d, cfg.heads, cfg.mlp_ratio, rngs) for _ in range(cfg.layers)])
        self.ln = nnx.LayerNorm(d, rngs=rngs)
        self.behaviour = nnx.Linear(d, n_out, rngs=rngs)
        self.recon = nnx.Linear(d, cfg.patch, rngs=rngs)

    def __call__(self, z, context=None, token_mask=None):
        B, W, _ = z.shape
        h = self.embed(patchify(z, self.cfg.patch))  # [B, W, P, d]
        P, d = h.shape[2], h.shape[3]
        if token_mask is not None:
            h = jnp.where(token_mask[..., None], self.mask_emb[...], h)
        ctx = jnp.zeros((B,), jnp.int32) if context is None else context
        h = h + self.time_emb[...][-W:][None, :, None] + self.space_emb[...][None, None] \
            + self.ctx_emb[...][ctx][:, None, None]
        t = jnp.repeat(jnp.arange(W), P)
        mask = (t[:, None] >= t[None, :])[None]  # causal in time, full across the patches of a bin
        h = h.reshape(B, W * P, d)
        for blk in self.blocks:
            h = blk(h, mask)
        h = self.ln(h).reshape(B, W, P, d)
        return self.behaviour(h.mean(2)), self.recon(h)


def ndt2_loss(model: NDT2, b: dict, key) -> tuple[jax.Array, dict]:
    cfg = model.cfg
    B, W, N = b["z"].shape
    P = binned.n_patches(N, cfg.patch)
    k1, k2 = jax.random.split(key)
    tmask = jax.random.uniform(k1, (B, W, P)) < cfg.mask_ratio
    ctx = jnp.where(jax.random.uniform(k2, (B,)) < cfg.context_dropout, 0, b["session"] + 1)
    vel, log_rate = model(b["z"], ctx, tmask)
    l_vel = binned.mse_loss(vel, b)
    counts = patchify(b["counts"], cfg.patch)
    real = (jnp.arange(P * cfg.patch) < N).reshape(P, cfg.patch)
    l_rec = binned.masked_mean(binned.poisson_nll(log_rate, counts), tmask[..., None] & real)
    return l_vel + cfg.recon_weight * l_rec, {"mse": l_vel, "poisson": l_rec}


def _apply_last(model: NDT2, b: dict) -> jax.Array:
    return model(b["z"])[0][:, -1]


@dataclasses.dataclass(frozen=True)
class NDT2Decoder:
    model: Any
    y_mean: np.ndarray
    y_scale: np.float32
    cfg: NDT2Config


def train_ndt2(train: Sequence[tuple], val: Sequence[tuple], cfg: NDT2Config | str = "paper",
               budget: TrainBudget = TrainBudget(), stats=None) -> tuple[NDT2Decoder, History]:
    """Train on the training sessions (context = session), early-stop on the validation sessions' MSE
    (unknown context, as the test sessions).

    Args:
      train, val: lists of (counts [T, N], velocity [T, D], mask [T]) per session.
    """
    cfg = ndt2_config(cfg) if isinstance(cfg, str) else cfg
    tr, va = binned.check_sessions(train, "train"), binned.check_sessions(val, "val")
    y_mean, y_scale = binned.target_scaling(tr)
    W = cfg.window_bins
    # stats: one (mean, std) for every session (the causal protocol); None: each session's own
    dtr = binned.prepare(tr, W, y_mean, y_scale, None if stats is None else [stats] * len(tr))
    dva = binned.prepare(va, W, y_mean, y_scale, None if stats is None else [stats] * len(va))
    model = NDT2(cfg, dtr.z.shape[1], dtr.y.shape[1], len(tr), nnx.Rngs(budget.seed))
    model, hist = binned.train(model, ndt2_loss, binned.batch_source(dtr, budget.batch_size, budget.seed),
                               binned.make_mse_eval(dva, _apply_last, budget), budget, dtr.rows.size, "ndt2")
    return NDT2Decoder(model, y_mean, y_scale, cfg), hist


def predict_ndt2(dec: NDT2Decoder, counts, stats=None, eval_batch: int = 256) -> np.ndarray:
    """Causal predictions [T, D] (float32, velocity units) of one session (unknown-session context)."""
    return binned.predict_windows(_apply_last, dec.model, counts, dec.cfg.window_bins, dec.y_mean, dec.y_scale,
                                  stats, eval_batch)
