"""POYO-style spike encoder (flax.nnx): spike tokens -> 38 latent tokens -> projector.

Architecture (paper, appendix "Neural Encoder"; torch_brain POYO encoder + processor):

- token embedding ``x_i = E_unit[u_i] + E_type[c_i]`` (c: SPIKE=0, START=1, END=2); time enters only
  through rotary embeddings in attention. Unit ids are shared across sessions (no session embedding).
- ``M`` learned latent queries with timestamps on a uniform grid over the window.
- cross-attention latents -> tokens (pre-LayerNorm on both sides, rotary on Q/K/V, the token padding
  mask), then a pre-LN GEGLU feed-forward (multiplier 4); residual connections as in POYO.
- ``depth`` self-attention blocks over the latents (rotary on Q/K/V, pre-LN, GEGLU FFN, dropout on
  both residual branches as torch_brain's ``lin_dropout``).
- projector: LayerNorm + Linear ``dim -> out_dim`` (4096 for OpenVLA-7B). ``out_dim=None`` skips it
  (the POYO baseline reads the ``dim``-wide latents directly).

Speed (ours, exact): the token embedding takes only ``n_units * 3`` distinct values, so the context
LayerNorm and the K/V projection of the cross-attention are computed once on that vocabulary table
and gathered per token; per token only the gather, the rotation and the attention remain. This is
the same function (LayerNorm and Linear act per token), just cheaper for L >> n_units.

Latent times (ours): the window is cut into ``n_latent_steps`` equal cells and each cell's latents sit
at the cell **centre**, ``t_k = (k + 0.5) * window / n_latent_steps`` (torch_brain's
``create_linspace_latent_tokens``). For the paper (38 steps of 1 latent) that is
``(k + 0.5) / 38``, k = 0..37: uniform over the 1 s window, neither end included.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from brainvla_jax.config import resolve_preset
from brainvla_jax.encoder.rotary import rotary_attention, rotary_cos_sin, rotary_omega

#: Token types (docs/architecture.md).
SPIKE, START, END = 0, 1, 2
N_TOKEN_TYPES = 3

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Spike-encoder hyper-parameters (frozen; validated on construction).

    Attributes:
      n_units: unit-id vocabulary (ids shared across sessions; 176 covers H1 = 176 and M2 = 96).
      dim: model width d.
      n_latents: number of latent tokens M (the output length).
      n_latent_steps: time cells of the latent grid; ``n_latents / n_latent_steps`` latents per cell
        (paper: 38 cells of 1; torch_brain 1.3M: 8 cells of 16 over 1 s).
      latent_embedding: "per_latent" = M distinct learned queries (paper: "38 learned latent
        queries"); "shared_across_steps" = one set of ``n_latents / n_latent_steps`` embeddings
        repeated in every cell (torch_brain's ``latent_index``).
      cross_heads, cross_head_dim: latents -> tokens cross-attention (paper 1 x 64).
      depth, self_heads, self_head_dim: latent self-attention (paper 4 layers, 8 x 64).
      ffn_mult: GEGLU multiplier (4).
      ffn_dropout: dropout inside the feed-forwards (torch_brain ``ffn_dropout``).
      residual_dropout: dropout on the self-attention blocks' residual branches (``lin_dropout``).
      attn_dropout: dropout on attention weights (torch_brain default 0).
      t_min, t_max, rotate_dim: rotary periods [t_min, t_max] s, channels rotated per head.
      window: window length in seconds (token times lie in [0, window]).
      out_dim: projector output width (None = no projector).
      emb_init_scale: std of the embedding initialisations (torch_brain 0.02).
      matmul_dtype: "float32" or "bfloat16" for the linear layers and attention matmuls (params,
        residual stream, LayerNorm and softmax stay float32).
    """

    n_units: int = 176
    dim: int = 256
    n_latents: int = 38
    n_latent_steps: int = 38
    latent_embedding: Literal["per_latent", "shared_across_steps"] = "per_latent"
    cross_heads: int = 1
    cross_head_dim: int = 64
    depth: int = 4
    self_heads: int = 8
    self_head_dim: int = 64
    ffn_mult: int = 4
    ffn_dropout: float = 0.1
    residual_dropout: float = 0.1
    attn_dropout: float = 0.0
    t_min: float = 1e-4
    t_max: float = 4.0
    rotate_dim: int = 32
    window: float = 1.0
    out_dim: int | None = 4096
    emb_init_scale: float = 0.02
    matmul_dtype: Literal["float32", "bfloat16"] = "float32"

    def __post_init__(self):
        ints = ("n_units", "dim", "n_latents", "n_latent_steps", "cross_heads", "cross_head_dim",
                "self_heads", "self_head_dim", "ffn_mult", "rotate_dim")
        for name in ints:
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"EncoderConfig.{name} must be a positive int, got {v!r}.")
        if not isinstance(self.depth, (int, np.integer)) or self.depth < 0:
            raise ValueError(f"EncoderConfig.depth must be an int >= 0, got {self.depth!r}.")
        if self.out_dim is not None and (not isinstance(self.out_dim, (int, np.integer)) or self.out_dim <= 0):
            raise ValueError(f"EncoderConfig.out_dim must be a positive int or None, got {self.out_dim!r}.")
        if self.n_latents % self.n_latent_steps:
            raise ValueError(
                f"n_latents ({self.n_latents}) must be a multiple of n_latent_steps ({self.n_latent_steps}); "
                f"e.g. n_latent_steps={self.n_latents} for one latent per time cell."
            )
        if self.latent_embedding not in ("per_latent", "shared_across_steps"):
            raise ValueError(
                f"latent_embedding must be 'per_latent' or 'shared_across_steps', got {self.latent_embedding!r}."
            )
        if self.rotate_dim % 2:
            raise ValueError(f"rotate_dim must be even (pairs rotate together), got {self.rotate_dim}.")
        hd = min(self.cross_head_dim, self.self_head_dim)
        if self.rotate_dim > hd:
            raise ValueError(
                f"rotate_dim ({self.rotate_dim}) must be <= the head dims (cross {self.cross_head_dim}, "
                f"self {self.self_head_dim}); use rotate_dim <= {hd} (paper: head dim / 2)."
            )
        if not 0.0 < self.t_min < self.t_max:
            raise ValueError(f"expected 0 < t_min < t_max, got t_min={self.t_min}, t_max={self.t_max}.")
        for name in ("ffn_dropout", "residual_dropout", "attn_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"EncoderConfig.{name} must be in [0, 1), got {v!r}.")
        if not self.window > 0:
            raise ValueError(f"window must be > 0 seconds, got {self.window!r}.")
        if self.matmul_dtype not in _DTYPES:
            raise ValueError(f"matmul_dtype must be one of {sorted(_DTYPES)}, got {self.matmul_dtype!r}.")

    @property
    def latents_per_step(self) -> int:
        return self.n_latents // self.n_latent_steps

    def latent_times(self) -> np.ndarray:
        """float32 ``[n_latents]`` latent timestamps (cell centres, seconds from window start)."""
        step = self.window / self.n_latent_steps
        centres = (np.arange(self.n_latent_steps) + 0.5) * step
        return np.repeat(centres, self.latents_per_step).astype(np.float32)

    def latent_index(self) -> np.ndarray:
        """int32 ``[n_latents]`` row of the latent-embedding table used by each latent."""
        if self.latent_embedding == "per_latent":
            return np.arange(self.n_latents, dtype=np.int32)
        return np.tile(np.arange(self.latents_per_step, dtype=np.int32), self.n_latent_steps)


ENCODER_PRESETS: dict[str, EncoderConfig] = {
    # The paper's table "Neural encoder configuration".
    "paper": EncoderConfig(),
    # Runs the pipeline on CPU in minutes.
    "tiny": EncoderConfig(dim=64, n_latents=38, n_latent_steps=38, cross_heads=1, cross_head_dim=32,
                          depth=2, self_heads=4, self_head_dim=16, rotate_dim=8, out_dim=64),
    # Tests: seconds.
    "debug": EncoderConfig(n_units=16, dim=32, n_latents=8, n_latent_steps=8, cross_heads=1, cross_head_dim=16,
                           depth=1, self_heads=2, self_head_dim=8, rotate_dim=8, out_dim=16),
    # torch_brain's published "1.3M" POYO (speed peer): dim 64, depth 6, 16 latents per 0.125 s step,
    # cross/self heads 2/8 of 64, rotate dim = head dim / 2, its default dropouts and t_max.
    "poyo-1.3m": EncoderConfig(n_units=100, dim=64, n_latents=128, n_latent_steps=8,
                               latent_embedding="shared_across_steps", cross_heads=2, cross_head_dim=64,
                               depth=6, self_heads=8, self_head_dim=64, rotate_dim=32, ffn_dropout=0.2,
                               residual_dropout=0.4, t_max=2.0627, out_dim=None),
}


def encoder_config(name: str, **overrides) -> EncoderConfig:
    """Preset by name (``paper``, ``tiny``, ``debug``, ``poyo-1.3m``) with field overrides.

    >>> encoder_config("paper").out_dim, encoder_config("tiny", out_dim=32).out_dim
    (4096, 32)
    """
    cfg = resolve_preset(name, ENCODER_PRESETS, kind="encoder preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


# ----------------------------------------------------------------------------------------------
# layers


def _torch_linear_init():
    # torch.nn.Linear's default kaiming_uniform(a=sqrt(5)) = U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    return jax.nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _linear(din, dout, *, use_bias=True, dtype=jnp.float32, rngs):
    # kernels as torch (above); biases start at zero (ours; torch draws them uniformly too)
    return nnx.Linear(din, dout, use_bias=use_bias, dtype=dtype, kernel_init=_torch_linear_init(), rngs=rngs)


def _layernorm(d, rngs):
    # torch's eps and its two-pass variance (flax's default E[x^2]-E[x]^2 is the less accurate one)
    return nnx.LayerNorm(d, epsilon=1e-5, use_fast_variance=False, rngs=rngs)


def dropout(x: jax.Array, rate: float, key: jax.Array | None) -> jax.Array:
    """Inverted dropout; identity when ``key`` is None or ``rate`` is 0 (evaluation)."""
    if key is None or rate <= 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros((), x.dtype))


def _fold(key, i):
    return None if key is None else jax.random.fold_in(key, i)


class FeedForward(nnx.Module):
    """Pre-LayerNorm GEGLU feed-forward: LN -> Linear(d, 2 m d) -> x * gelu(gate) -> dropout -> Linear(m d, d)."""

    def __init__(self, dim: int, mult: int, dropout_rate: float, dtype, *, rngs: nnx.Rngs):
        self.norm = _layernorm(dim, rngs)
        self.w_in = _linear(dim, 2 * mult * dim, dtype=dtype, rngs=rngs)
        self.w_out = _linear(mult * dim, dim, dtype=dtype, rngs=rngs)
        self.dropout_rate = dropout_rate

    def __call__(self, x: jax.Array, dropout_key: jax.Array | None = None) -> jax.Array:
        h = self.w_in(self.norm(x))
        a, gate = jnp.split(h, 2, axis=-1)
        h = a * jax.nn.gelu(gate, approximate=False)  # torch F.gelu default (erf)
        h = dropout(h, self.dropout_rate, dropout_key)
        return self.w_out(h).astype(jnp.float32)


class RotaryCrossAttention(nnx.Module):
    """Pre-LN rotary cross-attention (torch_brain ``RotaryCrossAttention``).

    ``project_context`` maps context embeddings ``[..., Dc]`` to K|V ``[..., 2 H Dh]`` (context
    LayerNorm + bias-free Linear); ``__call__`` takes the projected K|V so that callers may compute
    the projection on a vocabulary table and gather it (the encoder does).
    """

    def __init__(self, dim: int, heads: int, head_dim: int, *, context_dim: int | None = None,
                 rotate_value: bool, attn_dropout: float = 0.0, dtype=jnp.float32, rngs: nnx.Rngs):
        context_dim = context_dim or dim
        inner = heads * head_dim
        self.heads, self.head_dim = heads, head_dim
        self.rotate_value = rotate_value
        self.attn_dropout = attn_dropout
        self.matmul_dtype = dtype
        self.norm = _layernorm(dim, rngs)
        self.norm_context = _layernorm(context_dim, rngs)
        self.to_q = _linear(dim, inner, use_bias=False, dtype=dtype, rngs=rngs)
        self.to_kv = _linear(context_dim, 2 * inner, use_bias=False, dtype=dtype, rngs=rngs)
        self.to_out = _linear(inner, dim, dtype=dtype, rngs=rngs)

    def project_context(self, ctx: jax.Array) -> jax.Array:
        """``[..., Dc] -> [..., 2 H Dh]`` (K then V)."""
        return self.to_kv(self.norm_context(ctx))

    def __call__(self, x_q, q_cs, kv, k_cs, mask=None, dropout_key=None, bias=None):
        """Args: x_q ``[B, Nq, D]``; q_cs cos/sin at query times; kv ``[B, Nk, 2 H Dh]``; k_cs cos/sin
        at key times; mask bool ``[B, Nk]``; bias float ``[B, Nk]`` (log-weights of the keys, or None).
        Returns float32 ``[B, Nq, D]``."""
        b, nq, _ = x_q.shape
        q = self.to_q(self.norm(x_q)).reshape(b, nq, self.heads, self.head_dim)
        k, v = jnp.split(kv, 2, axis=-1)
        k = k.reshape(*k.shape[:2], self.heads, self.head_dim)
        v = v.reshape(*v.shape[:2], self.heads, self.head_dim)
        out = rotary_attention(q, k, v, q_cs, k_cs, mask, rotate_value=self.rotate_value,
                               matmul_dtype=self.matmul_dtype, dropout_rate=self.attn_dropout,
                               dropout_key=dropout_key, bias=bias)
        return self.to_out(out.reshape(b, nq, -1).astype(self.matmul_dtype)).astype(jnp.float32)


class RotarySelfAttention(nnx.Module):
    """Pre-LN rotary self-attention with rotary values (torch_brain ``RotarySelfAttention``)."""

    def __init__(self, dim: int, heads: int, head_dim: int, *, attn_dropout: float = 0.0,
                 dtype=jnp.float32, rngs: nnx.Rngs):
        self.heads, self.head_dim = heads, head_dim
        self.attn_dropout = attn_dropout
        self.matmul_dtype = dtype
        self.norm = _layernorm(dim, rngs)
        self.to_qkv = _linear(dim, 3 * heads * head_dim, use_bias=False, dtype=dtype, rngs=rngs)
        self.to_out = _linear(heads * head_dim, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x, cs, dropout_key=None):
        b, n, _ = x.shape
        q, k, v = jnp.split(self.to_qkv(self.norm(x)), 3, axis=-1)
        shp = (b, n, self.heads, self.head_dim)
        out = rotary_attention(q.reshape(shp), k.reshape(shp), v.reshape(shp), cs, cs, None,
                               rotate_value=True, matmul_dtype=self.matmul_dtype,
                               dropout_rate=self.attn_dropout, dropout_key=dropout_key)
        return self.to_out(out.reshape(b, n, -1).astype(self.matmul_dtype)).astype(jnp.float32)


class SelfAttentionBlock(nnx.Module):
    """``x + drop(attn(x)); x + drop(ffn(x))`` (torch_brain's processing layer)."""

    def __init__(self, cfg: EncoderConfig, *, rngs: nnx.Rngs):
        dt = _DTYPES[cfg.matmul_dtype]
        self.attn = RotarySelfAttention(cfg.dim, cfg.self_heads, cfg.self_head_dim,
                                        attn_dropout=cfg.attn_dropout, dtype=dt, rngs=rngs)
        self.ffn = FeedForward(cfg.dim, cfg.ffn_mult, cfg.ffn_dropout, dt, rngs=rngs)
        self.residual_dropout = cfg.residual_dropout

    def __call__(self, x, cs, dropout_key=None):
        x = x + dropout(self.attn(x, cs, _fold(dropout_key, 0)), self.residual_dropout, _fold(dropout_key, 1))
        x = x + dropout(self.ffn(x, _fold(dropout_key, 2)), self.residual_dropout, _fold(dropout_key, 3))
        return x


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_tokens(unit, time, type_, mask, n_units: int | None = None, window: float | None = None) -> None:
    """Validate a token batch at the boundary (shapes always; values when the arrays are concrete).

    Raises ValueError naming what was expected, what was found and how to fix it.
    """
    shapes = {"unit": np.shape(unit), "time": np.shape(time), "type": np.shape(type_), "mask": np.shape(mask)}
    if len(shapes["unit"]) != 2 or len(set(shapes.values())) != 1:
        raise ValueError(
            f"expected token arrays unit/time/type/mask of one shape [B, L], got {shapes}; "
            "build them with brainvla_jax.data.windows.tokenize_windows (add a batch axis for one window)."
        )
    if not all(_is_concrete(a) for a in (unit, time, type_, mask)):
        return
    u, c, m, t = np.asarray(unit), np.asarray(type_), np.asarray(mask), np.asarray(time)
    if m.dtype != np.bool_:
        raise ValueError(f"mask must be bool [B, L] (True = real token), got dtype {m.dtype}.")
    if not m.any(axis=1).all():
        bad = np.flatnonzero(~m.any(axis=1))[:5].tolist()
        raise ValueError(f"windows {bad} have no valid token; every window needs its START/END unit tokens.")
    if m.any():
        if n_units is not None and (u[m].min() < 0 or u[m].max() >= n_units):
            raise ValueError(
                f"unit ids must lie in [0, {n_units}) (EncoderConfig.n_units), got range "
                f"[{u[m].min()}, {u[m].max()}]; raise n_units to cover every channel."
            )
        if c[m].min() < 0 or c[m].max() >= N_TOKEN_TYPES:
            raise ValueError(f"token types must be SPIKE=0, START=1 or END=2, got range [{c[m].min()}, {c[m].max()}].")
        if window is not None and (t[m].min() < -1e-6 or t[m].max() > window + 1e-6):
            raise ValueError(
                f"token times must be seconds relative to the window start in [0, {window}], got range "
                f"[{t[m].min():.4g}, {t[m].max():.4g}]; subtract the window start."
            )


class SpikeEncoder(nnx.Module):
    """POYO-style spike encoder. ``SpikeEncoder(cfg, rngs)(unit, time, type, mask) -> [B, M, out_dim]``.

    Example:
      >>> cfg = encoder_config("debug")
      >>> enc = SpikeEncoder(cfg, nnx.Rngs(0))
      >>> unit = np.repeat(np.arange(16, dtype=np.int32), 2)[None]        # START/END per unit
      >>> typ = np.tile(np.array([START, END], np.int32), 16)[None]
      >>> time = np.tile(np.array([0.0, 1.0], np.float32), 16)[None]
      >>> enc(unit, time, typ, np.ones_like(unit, bool)).shape
      (1, 8, 16)
    """

    def __init__(self, cfg: EncoderConfig, rngs: nnx.Rngs):
        if not isinstance(cfg, EncoderConfig):
            raise ValueError(f"expected an EncoderConfig, got {type(cfg).__name__}; use encoder_config('paper').")
        self.cfg = cfg
        dt = _DTYPES[cfg.matmul_dtype]
        emb = jax.nn.initializers.normal(cfg.emb_init_scale)
        n_lat_emb = cfg.n_latents if cfg.latent_embedding == "per_latent" else cfg.latents_per_step
        self.unit_emb = nnx.Param(emb(rngs.params(), (cfg.n_units, cfg.dim), jnp.float32))
        self.type_emb = nnx.Param(emb(rngs.params(), (N_TOKEN_TYPES, cfg.dim), jnp.float32))
        self.latent_emb = nnx.Param(emb(rngs.params(), (n_lat_emb, cfg.dim), jnp.float32))
        self.enc_atn = RotaryCrossAttention(cfg.dim, cfg.cross_heads, cfg.cross_head_dim, rotate_value=True,
                                            attn_dropout=cfg.attn_dropout, dtype=dt, rngs=rngs)
        self.enc_ffn = FeedForward(cfg.dim, cfg.ffn_mult, cfg.ffn_dropout, dt, rngs=rngs)
        self.layers = nnx.List([SelfAttentionBlock(cfg, rngs=rngs) for _ in range(cfg.depth)])
        if cfg.out_dim is not None:
            self.proj_norm = _layernorm(cfg.dim, rngs)
            self.proj = _linear(cfg.dim, cfg.out_dim, dtype=dt, rngs=rngs)

    # rotary frequencies per head dim (static numpy constants)
    def _omega(self):
        c = self.cfg
        return rotary_omega(c.rotate_dim, c.t_min, c.t_max)

    def latent_cos_sin(self, latent_time=None):
        t = self.cfg.latent_times() if latent_time is None else latent_time
        return rotary_cos_sin(jnp.asarray(t, jnp.float32), self._omega())

    def token_kv(self, unit: jax.Array, type_: jax.Array) -> jax.Array:
        """Cross-attention K|V ``[B, L, 2 H Dh]`` of tokens, via the (unit, type) vocabulary table."""
        c = self.cfg
        table = (self.unit_emb[...][:, None, :] + self.type_emb[...][None, :, :]).reshape(-1, c.dim)
        kv_table = self.enc_atn.project_context(table)  # [n_units * 3, 2 H Dh]
        idx = jnp.asarray(unit, jnp.int32) * N_TOKEN_TYPES + jnp.asarray(type_, jnp.int32)
        return jnp.take(kv_table, idx, axis=0, mode="clip")

    def encode_latents(self, unit, time, type_, mask, *, dropout_key=None, latent_time=None,
                       unit_bias=None) -> jax.Array:
        """Latents before the projector, float32 ``[B, M, dim]``.

        Args:
          unit: int32 ``[B, L]`` unit ids; time: float32 ``[B, L]`` s from window start;
          type_: int32 ``[B, L]`` (SPIKE/START/END); mask: bool ``[B, L]``, True = real token.
          dropout_key: PRNG key enabling dropout (training); None = deterministic (evaluation).
          latent_time: optional float ``[M]`` override of the latent timestamps (tests, other layouts).
          unit_bias: optional float ``[B, n_units]``: each SPIKE token of unit u in row b gets the log-weight
            ``unit_bias[b, u]`` in the cross-attention (START/END tokens 0) — the spike-rate normalisation
            of ``data.windows.running_unit_bias`` (ours; None = the paper's encoder).
        """
        c = self.cfg
        # times are checked against the window unless the caller moved the latents (time-shift tests)
        check_tokens(unit, time, type_, mask, c.n_units, c.window if latent_time is None else None)
        b = np.shape(unit)[0]
        lat_cs = self.latent_cos_sin(latent_time)
        tok_cs = rotary_cos_sin(jnp.asarray(time, jnp.float32), self._omega())
        lat = jnp.take(self.latent_emb[...], jnp.asarray(c.latent_index()), axis=0)
        lat = jnp.broadcast_to(lat[None], (b, c.n_latents, c.dim))
        kv = self.token_kv(unit, type_)
        bias = None
        if unit_bias is not None:
            ub = jnp.asarray(unit_bias, jnp.float32)
            if ub.ndim != 2 or ub.shape[0] != b or ub.shape[1] > c.n_units:
                raise ValueError(f"unit_bias must be float [B, N] with B = {b} and N <= n_units = {c.n_units} (the "
                                 f"recording's units), got {ub.shape}.")
            ub = jnp.pad(ub, ((0, 0), (0, c.n_units - ub.shape[1])))
            tok = jnp.take_along_axis(ub, jnp.clip(jnp.asarray(unit, jnp.int32), 0, c.n_units - 1), axis=1)
            bias = jnp.where(jnp.asarray(type_) == SPIKE, tok, 0.0)
        lat = lat + self.enc_atn(lat, lat_cs, kv, tok_cs, jnp.asarray(mask, bool), _fold(dropout_key, 0), bias)
        lat = lat + self.enc_ffn(lat, _fold(dropout_key, 1))
        for i, layer in enumerate(self.layers):
            lat = layer(lat, lat_cs, _fold(dropout_key, 2 + i))
        return lat

    def project(self, latents: jax.Array) -> jax.Array:
        """Projector LayerNorm + Linear ``[B, M, dim] -> [B, M, out_dim]`` (identity if out_dim None)."""
        if self.cfg.out_dim is None:
            return latents
        return self.proj(self.proj_norm(latents)).astype(jnp.float32)

    def __call__(self, unit, time, type_, mask, *, dropout_key=None, latent_time=None,
                 unit_bias=None) -> jax.Array:
        """Encode a token batch: float32 ``[B, M, out_dim]`` (``[B, M, dim]`` when out_dim is None)."""
        return self.project(self.encode_latents(unit, time, type_, mask, dropout_key=dropout_key,
                                                latent_time=latent_time, unit_bias=unit_bias))


def encode_tokens(encoder: SpikeEncoder, tokens, *, dropout_key=None) -> jax.Array:
    """Call ``encoder`` on any object with ``unit``/``time``/``type``/``mask`` fields or keys
    (``windows.TokenBatch`` or a dict); a dict's optional ``unit_bias`` [B, n_units] is passed on."""
    get = (lambda k: tokens[k]) if isinstance(tokens, dict) else (lambda k: getattr(tokens, k))
    ub = tokens.get("unit_bias") if isinstance(tokens, dict) else None
    return encoder(get("unit"), get("time"), get("type"), get("mask"), dropout_key=dropout_key, unit_bias=ub)


def count_params(module: nnx.Module) -> int:
    """Number of trainable parameters."""
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(nnx.state(module, nnx.Param))))
