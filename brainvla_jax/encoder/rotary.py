"""Rotary time embeddings and rotary attention (POYO / torch_brain math), pure JAX.

Conventions (match ``torch_brain.nn.RotaryTimeEmbedding`` and ``rotary_attn_pytorch_func``):

- ``F = rotate_dim // 2`` periods log-spaced between ``t_min`` and ``t_max`` (both ends included),
  ``omega_i = 2 pi / period_i``. Only the first ``rotate_dim`` channels of a head rotate; the rest
  are left as they are (omega = 0).
- Pairs are **interleaved**: channels ``(2i, 2i+1)`` rotate together by the angle ``omega_i * t``:
  ``(x0, x1) -> (x0 cos - x1 sin, x1 cos + x0 sin)``.
- Scores ``(R(t_i) q_i) . (R(t_j) k_j) / sqrt(d_h) = q_i^T R(t_j - t_i) k_j`` depend only on time
  differences.
- With ``rotate_value=True`` the values are rotated by their key time and the attention output is
  de-rotated by the query time: ``out_i = sum_j a_ij R(t_j - t_i) v_j`` (so outputs are invariant
  to a common time shift too).

Precision: angles, cos/sin, rotations and the softmax are always computed in float32; the two
attention matmuls run in ``matmul_dtype`` (float32 by default, bfloat16 behind a flag) with float32
accumulation. A float32 time of ~1 s carries ~6e-8 s of rounding, i.e. ``omega_max * 6e-8`` rad
(~4e-3 rad for ``t_min = 1e-4``) in the fastest pair: shift invariance holds to that tolerance there.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def rotary_omega(rotate_dim: int, t_min: float, t_max: float) -> np.ndarray:
    """Angular frequencies ``2 pi / period`` of the rotated pairs, float32 ``[rotate_dim // 2]``.

    Periods are log-spaced between ``t_min`` and ``t_max``, both included (as torch_brain's
    ``generate_logspace_timeperiods``).

    >>> w = rotary_omega(4, 0.5, 2.0)
    >>> [round(float(2 * math.pi / x), 6) for x in w]
    [0.5, 2.0]
    """
    if rotate_dim <= 0 or rotate_dim % 2:
        raise ValueError(f"rotate_dim must be a positive even integer, got {rotate_dim}; use e.g. 32.")
    if not 0.0 < t_min < t_max:
        raise ValueError(f"expected 0 < t_min < t_max, got t_min={t_min}, t_max={t_max}.")
    n = rotate_dim // 2
    expo = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    periods = np.exp(np.log(t_min) + (np.log(t_max) - np.log(t_min)) * expo)
    return (2.0 * np.pi / periods).astype(np.float32)


def rotary_cos_sin(time: jax.Array, omega: np.ndarray | jax.Array) -> tuple[jax.Array, jax.Array]:
    """cos/sin of the rotation angles, float32 ``[..., F]`` for ``time`` float ``[...]`` (seconds)."""
    ang = jnp.asarray(time, jnp.float32)[..., None] * jnp.asarray(omega, jnp.float32)
    return jnp.cos(ang), jnp.sin(ang)


def rotate(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate the first ``2F`` channels of ``x`` in interleaved pairs; the rest pass through.

    Args:
      x: float ``[..., N, H, Dh]`` (heads on axis -2).
      cos, sin: float32 ``[..., N, F]`` with ``2F <= Dh`` (broadcast over heads).
    Returns:
      float32 ``[..., N, H, Dh]``.
    """
    x = x.astype(jnp.float32)
    f = cos.shape[-1]
    xr, xp = x[..., : 2 * f], x[..., 2 * f :]
    pairs = xr.reshape(*xr.shape[:-1], f, 2)
    x0, x1 = pairs[..., 0], pairs[..., 1]
    c, s = cos[..., None, :], sin[..., None, :]  # broadcast over heads
    rot = jnp.stack([x0 * c - x1 * s, x1 * c + x0 * s], axis=-1).reshape(xr.shape)
    return jnp.concatenate([rot, xp], axis=-1) if xp.shape[-1] else rot


def rotary_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    q_cos_sin: tuple[jax.Array, jax.Array],
    k_cos_sin: tuple[jax.Array, jax.Array],
    mask: jax.Array | None = None,
    *,
    rotate_value: bool,
    matmul_dtype=jnp.float32,
    dropout_rate: float = 0.0,
    dropout_key: jax.Array | None = None,
    bias: jax.Array | None = None,
) -> jax.Array:
    """Multi-head attention with rotary time embeddings (einsum; softmax in float32).

    Args:
      q: ``[B, Nq, H, Dh]`` queries (unrotated).
      k, v: ``[B, Nk, H, Dh]`` keys and values (unrotated).
      q_cos_sin: cos/sin ``[B or 1, Nq, F]`` (or ``[Nq, F]``) at the query times.
      k_cos_sin: cos/sin ``[B or 1, Nk, F]`` (or ``[Nk, F]``) at the key times.
      mask: optional bool ``[B, Nk]``, True = attend. A row whose keys are all masked gets uniform
        weights (finite, never NaN); callers keep at least one valid key (START/END tokens do).
      rotate_value: rotate values by key time and de-rotate the output by query time.
      matmul_dtype: dtype of the score and value matmuls (accumulation in float32).
      dropout_rate, dropout_key: dropout on the attention weights (training only; key=None = off).
      bias: optional float ``[B, Nk]`` added to every head's and query's score of key k (a log-weight:
        key k's attention weight is multiplied by ``exp(bias)`` before the softmax normalises).
    Returns:
      float32 ``[B, Nq, H, Dh]``.
    """
    qc, qs = q_cos_sin
    kc, ks = k_cos_sin
    qr = rotate(q, qc, qs)
    kr = rotate(k, kc, ks)
    vr = rotate(v, kc, ks) if rotate_value else v.astype(jnp.float32)
    scale = 1.0 / math.sqrt(q.shape[-1])
    scores = jnp.einsum(
        "bqhd,bkhd->bhqk",
        (qr * scale).astype(matmul_dtype),
        kr.astype(matmul_dtype),
        preferred_element_type=jnp.float32,
    )
    if bias is not None:
        scores = scores + jnp.asarray(bias, jnp.float32)[:, None, None, :]
    if mask is not None:
        scores = jnp.where(mask[:, None, None, :], scores, jnp.finfo(jnp.float32).min)
    w = jax.nn.softmax(scores, axis=-1)
    if dropout_key is not None and dropout_rate > 0.0:
        keep = jax.random.bernoulli(dropout_key, 1.0 - dropout_rate, w.shape)
        w = jnp.where(keep, w / (1.0 - dropout_rate), 0.0)
    out = jnp.einsum(
        "bhqk,bkhd->bqhd", w.astype(matmul_dtype), vr.astype(matmul_dtype), preferred_element_type=jnp.float32
    )
    if rotate_value:
        out = rotate(out, qc, -qs)  # R(-t_q): inverse rotation
    return out
