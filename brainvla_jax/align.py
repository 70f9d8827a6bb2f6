"""Neural-language alignment: the symmetric multi-positive contrastive loss (paper, "Neural-Language
Alignment"; table "Neural-language alignment configuration").

- ``z^N`` = mean of the encoder's M latent outputs (:func:`mean_over_latents`), ``z^L`` = masked mean of
  the frozen LLM token embeddings over valid instruction tokens (:func:`masked_mean_tokens`). Pooling
  is the caller's job; the loss takes the pooled vectors.
- Both are l2-normalised; ``S_ij = zhat^N_i . zhat^L_j``; positives ``P_ij = 1[id_i = id_j]`` (same
  instruction = positive, so duplicates in a batch are never negatives).
- ``L = (L_{N->L} + L_{L->N}) / 2``; row i of N->L: ``-mean_{j in P_i} log softmax_j(s S_ij)``, the
  L->N direction is the same on the columns; each direction is the mean over its B rows.
- ``s = min(exp(alpha), 100)``, alpha learnable, initialised to ``log(1/0.07)``. Like CLIP's clamp,
  once ``exp(alpha) > 100`` the scale is the constant 100 and **no gradient reaches alpha**: alpha
  stays frozen where it is (``train.make_optimizer`` applies no weight decay to scalars).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

#: alpha initialisation, log(1/0.07) (s = 14.29).
LOG_SCALE_INIT = math.log(1.0 / 0.07)
#: Maximum logit scale.
MAX_SCALE = 100.0


def mean_over_latents(z: jax.Array) -> jax.Array:
    """``[B, M, D] -> [B, D]``: mean over the M latent slots (the neural pooled representation)."""
    if z.ndim != 3:
        raise ValueError(f"expected encoder output [B, M, D], got shape {z.shape}.")
    return jnp.mean(z.astype(jnp.float32), axis=1)


def masked_mean_tokens(t: jax.Array, mask: jax.Array) -> jax.Array:
    """``[B, L, D], bool [B, L] -> [B, D]``: mean over valid tokens.

    A row with no valid token gives zeros (ours: finite inside jit; such rows should not occur).
    """
    if t.ndim != 3 or mask.shape != t.shape[:2]:
        raise ValueError(f"expected tokens [B, L, D] and mask [B, L], got {t.shape} and {mask.shape}.")
    m = mask.astype(jnp.float32)[..., None]
    return jnp.sum(t.astype(jnp.float32) * m, axis=1) / jnp.maximum(jnp.sum(m, axis=1), 1.0)


def l2_normalize(x: jax.Array, eps: float = 1e-8) -> jax.Array:
    """``x / max(||x||, eps)`` along the last axis (eps is ours: keeps a zero vector finite)."""
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), eps * eps))


def logit_scale(log_scale: jax.Array) -> jax.Array:
    """``s = min(exp(alpha), 100)`` (gradient w.r.t. alpha is zero above the cap)."""
    return jnp.minimum(jnp.exp(log_scale), MAX_SCALE)


def _multi_positive_ce(logits: jax.Array, pos: jax.Array) -> jax.Array:
    """Mean over rows of ``-mean_{j in P_i} log softmax_j(logits_ij)``."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    npos = jnp.sum(pos, axis=-1)
    row = -jnp.sum(jnp.where(pos, logp, 0.0), axis=-1) / jnp.maximum(npos, 1.0)
    return jnp.mean(row)


def multi_positive_contrastive_loss(
    z_neural: jax.Array, z_lang: jax.Array, instruction_ids: jax.Array, log_scale: jax.Array
) -> jax.Array:
    """Symmetric multi-positive contrastive loss (scalar float32).

    Args:
      z_neural: float ``[B, D]`` pooled neural representations (not yet normalised).
      z_lang: float ``[B, D]`` pooled language representations (not yet normalised).
      instruction_ids: int ``[B]``; equal ids are positives.
      log_scale: scalar alpha; the logit scale is ``min(exp(alpha), 100)``.
    """
    if z_neural.ndim != 2 or z_neural.shape != z_lang.shape:
        raise ValueError(
            f"expected pooled z_neural and z_lang of one shape [B, D], got {z_neural.shape} and {z_lang.shape}; "
            "pool with mean_over_latents / masked_mean_tokens first."
        )
    if instruction_ids.shape != z_neural.shape[:1]:
        raise ValueError(f"instruction_ids must be [B] = [{z_neural.shape[0]}], got {instruction_ids.shape}.")
    zn = l2_normalize(z_neural.astype(jnp.float32))
    zl = l2_normalize(z_lang.astype(jnp.float32))
    logits = logit_scale(jnp.asarray(log_scale, jnp.float32)) * (zn @ zl.T)  # [B(neural), B(lang)]
    pos = instruction_ids[:, None] == instruction_ids[None, :]
    return 0.5 * (_multi_positive_ce(logits, pos) + _multi_positive_ce(logits.T, pos.T))


def whiten_targets(t: jax.Array, rel_eps: float = 1e-4) -> jax.Array:
    """(ours, tiny presets) ZCA-whiten a table of N language targets ``[N, D] -> [N, D]`` over its rows.

    Centre the rows, then rescale every principal direction of the table to the same variance (directions
    with singular value below ``rel_eps`` × the largest are dropped). For a table of full rank N−1 (after
    centring) the result is an equiangular simplex — every pair of rows has cosine −1/(N−1) — rotated into the
    table's own span: it keeps which instruction is which and discards how close the table put them. Rows that
    were identical stay identical (whitening cannot separate them).

    Why: a random tiny VLA's instruction vectors share most of their words, so they sit in a narrow cone
    (nearest-other cosine 0.98 for D2's 17 instructions); at the initial logit scale 14.3 a *perfect* encoder
    then gets almost no more alignment signal than a poor one (docs/method.md). The pretrained 4096-d
    Llama table of the ``paper-*`` presets is not whitened.
    """
    t = jnp.asarray(t, jnp.float32)
    if t.ndim != 2 or t.shape[0] < 2:
        raise ValueError(f"whiten_targets: expected a table [N >= 2, D], got shape {t.shape}.")
    x = t - jnp.mean(t, axis=0, keepdims=True)
    u, s, vt = jnp.linalg.svd(x, full_matrices=False)
    keep = (s > rel_eps * s[0]).astype(jnp.float32)
    return (u * keep[None]) @ vt * jnp.sqrt(jnp.float32(t.shape[0]))


class LogitScale(nnx.Module):
    """The learnable alpha of the alignment loss (``log_scale``), initialised to log(1/0.07)."""

    def __init__(self, init: float = LOG_SCALE_INIT):
        self.log_scale = nnx.Param(jnp.asarray(init, jnp.float32))

    def __call__(self) -> jax.Array:
        return self.log_scale[...]
