"""POYO baseline (Table 1): our spike encoder + POYO's decoder, trained on velocity MSE only.

POYO's decoder (torch_brain ``POYO``): output queries at the times to predict cross-attend (rotary
on Q/K, values not rotated) to the latents, then a pre-LN GEGLU feed-forward and a linear readout.
Differences from torch_brain, all (ours):

- the output query embedding is **one learned vector**, session-agnostic (unit ids are shared across
  sessions, so there is no session embedding to look up — zero-shot on held-out sessions);
- output query times: the centres of the **last** ``n_queries`` 20 ms bins of the causal window,
  ``t_j = window - (n_queries - j - 0.5) * bin``. A query at bin k sees ``[bin_end[k] - 1 s,
  bin_end[k])`` (docs/architecture.md), so the last query (``t = 0.99 s``) is bin k itself. The default
  ``n_queries = 1`` decodes the current bin; ``n_queries = 8`` supervises the last 8 bins (targets =
  velocity of bins k-7..k) and evaluation reads the last query (still causal).
- the encoder has no projector (``out_dim=None``): the decoder reads the d-wide latents.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from brainvla_jax.config import resolve_preset
from brainvla_jax.encoder.model import (
    _DTYPES, EncoderConfig, FeedForward, RotaryCrossAttention, SpikeEncoder, _linear, encoder_config,
)
from brainvla_jax.encoder.rotary import rotary_cos_sin, rotary_omega
from brainvla_jax.train.loop import History, LoopConfig, fit, make_train_step
from brainvla_jax.train.state import TrainState, make_optimizer

BIN = 0.02


@dataclasses.dataclass(frozen=True)
class POYOConfig:
    """POYO baseline: ``encoder`` (its ``out_dim`` is ignored: no projector), readout to ``out_dim``
    velocity dims at ``n_queries`` output times (the last bins of the window, ``bin`` seconds each)."""

    encoder: EncoderConfig = dataclasses.field(default_factory=lambda: encoder_config("paper", out_dim=None))
    out_dim: int = 7
    n_queries: int = 1
    bin: float = BIN

    def __post_init__(self):
        if not isinstance(self.encoder, EncoderConfig):
            raise ValueError(f"POYOConfig.encoder must be an EncoderConfig, got {type(self.encoder).__name__}.")
        if self.encoder.out_dim is not None:
            object.__setattr__(self, "encoder", dataclasses.replace(self.encoder, out_dim=None))
        if not isinstance(self.out_dim, int) or self.out_dim <= 0:
            raise ValueError(f"POYOConfig.out_dim (velocity dims) must be a positive int, got {self.out_dim!r}.")
        if not isinstance(self.n_queries, int) or self.n_queries <= 0:
            raise ValueError(f"POYOConfig.n_queries must be a positive int, got {self.n_queries!r}.")
        if not 0 < self.bin * self.n_queries <= self.encoder.window + 1e-9:
            raise ValueError(f"n_queries * bin ({self.n_queries} x {self.bin}) must fit in the window "
                             f"({self.encoder.window} s).")

    def query_times(self) -> np.ndarray:
        return poyo_query_times(self.n_queries, self.encoder.window, self.bin)


POYO_PRESETS: dict[str, POYOConfig] = {
    "paper": POYOConfig(encoder=encoder_config("paper", out_dim=None)),
    "tiny": POYOConfig(encoder=encoder_config("tiny", out_dim=None)),
    "debug": POYOConfig(encoder=encoder_config("debug", out_dim=None), out_dim=2),
    # torch_brain's published 1.3M POYO (speed peer), 50 output queries as in the benchmark.
    "poyo-1.3m": POYOConfig(encoder=encoder_config("poyo-1.3m"), out_dim=2, n_queries=50),
}


def poyo_config(name: str, **overrides) -> POYOConfig:
    """POYO preset by name (``paper``, ``tiny``, ``debug``, ``poyo-1.3m``) with field overrides."""
    cfg = resolve_preset(name, POYO_PRESETS, kind="POYO preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


def poyo_query_times(n_queries: int, window: float = 1.0, bin: float = BIN) -> np.ndarray:
    """float32 ``[n_queries]``: centres of the last ``n_queries`` bins of the window.

    >>> [round(float(x), 3) for x in poyo_query_times(2)]
    [0.97, 0.99]
    """
    j = np.arange(n_queries)
    return (window - (n_queries - j - 0.5) * bin).astype(np.float32)


class POYOReadout(nnx.Module):
    """Spike tokens -> velocity at the output query times: ``[B, L] x 4 -> float32 [B, Q, out_dim]``."""

    def __init__(self, cfg: POYOConfig, rngs: nnx.Rngs):
        self.cfg = cfg
        e = cfg.encoder
        dt = _DTYPES[e.matmul_dtype]
        self.encoder = SpikeEncoder(e, rngs)
        self.query_emb = nnx.Param(jax.nn.initializers.normal(e.emb_init_scale)(rngs.params(), (e.dim,), jnp.float32))
        self.dec_atn = RotaryCrossAttention(e.dim, e.cross_heads, e.cross_head_dim, rotate_value=False,
                                            attn_dropout=e.attn_dropout, dtype=dt, rngs=rngs)
        self.dec_ffn = FeedForward(e.dim, e.ffn_mult, e.ffn_dropout, dt, rngs=rngs)
        self.readout = _linear(e.dim, cfg.out_dim, rngs=rngs)

    def __call__(self, unit, time, type_, mask, *, query_time=None, dropout_key=None, unit_bias=None) -> jax.Array:
        """Args: token arrays ``[B, L]`` (see :class:`SpikeEncoder`); ``query_time`` float ``[Q]`` or
        ``[B, Q]`` (default: :meth:`POYOConfig.query_times`); ``dropout_key`` (None = evaluation);
        ``unit_bias`` ``[B, N]``: the spike-rate normalisation (``SpikeEncoder.encode_latents``; None = off)."""
        e = self.cfg.encoder
        k = (lambda i: None) if dropout_key is None else (lambda i: jax.random.fold_in(dropout_key, i))
        lat = self.encoder.encode_latents(unit, time, type_, mask, dropout_key=k(0), unit_bias=unit_bias)
        b = lat.shape[0]
        qt = jnp.asarray(self.cfg.query_times() if query_time is None else query_time, jnp.float32)
        if qt.ndim == 1:
            qt = jnp.broadcast_to(qt[None], (b, qt.shape[0]))
        omega = rotary_omega(e.rotate_dim, e.t_min, e.t_max)
        q_cs = rotary_cos_sin(qt, omega)
        lat_cs = self.encoder.latent_cos_sin()
        q = jnp.broadcast_to(self.query_emb[...], (b, qt.shape[1], e.dim))
        q = q + self.dec_atn(q, q_cs, self.dec_atn.project_context(lat), lat_cs, None, k(1))
        q = q + self.dec_ffn(q, k(2))
        return self.readout(q).astype(jnp.float32)


def _tok(batch):
    return batch["unit"], batch["time"], batch["type"], batch["mask"]


def poyo_mse_loss(model: POYOReadout, batch, key) -> tuple[jax.Array, dict]:
    """Masked MSE on velocity: ``batch["target"]`` float ``[B, Q, D]``, optional ``batch["target_mask"]``
    bool ``[B, Q]`` (e.g. the eval mask); mean over valid (query, dim) entries."""
    pred = model(*_tok(batch), dropout_key=key, unit_bias=batch.get("unit_bias"))
    err = (pred - batch["target"].astype(jnp.float32)) ** 2
    m = batch["target_mask"].astype(jnp.float32)[..., None] if "target_mask" in batch else jnp.ones(err.shape[:2] + (1,))
    m = jnp.broadcast_to(m, err.shape)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0), {}


@dataclasses.dataclass(frozen=True)
class POYOTrainConfig:
    """POYO training. Paper: at most 30 epochs, early stopping after 6 non-improving evaluations
    (set ``total_steps = 30 * steps_per_epoch`` and ``eval_every = steps_per_epoch``)."""

    model: POYOConfig = dataclasses.field(default_factory=POYOConfig)
    total_steps: int = 1000
    eval_every: int = 100
    patience: int | None = 6
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 0
    seed: int = 0
    log_path: str | None = None
    ckpt_dir: str | None = None
    ckpt_every: int = 0
    resume: bool = False
    progress: bool = True


def _batch_source(train_batches) -> Callable[[int], Any]:
    if callable(train_batches):
        return train_batches
    if isinstance(train_batches, Sequence) and len(train_batches) > 0:
        return lambda s: train_batches[s % len(train_batches)]
    raise ValueError("train_batches must be a callable step -> batch or a non-empty sequence of batches.")


def make_poyo_eval(val_batches: Sequence[Any]) -> Callable[[TrainState], dict]:
    """``eval_fn(state) -> {"mse": pooled masked MSE over val_batches}`` (forward jitted once here)."""
    if not isinstance(val_batches, Sequence) or len(val_batches) == 0:
        raise ValueError("val_batches must be a non-empty sequence of batches (dicts with unit/time/type/mask/target).")

    @jax.jit
    def sse(state, batch):
        pred = state.model()(*_tok(batch), unit_bias=batch.get("unit_bias"))
        err = (pred - batch["target"].astype(jnp.float32)) ** 2
        m = batch["target_mask"].astype(jnp.float32)[..., None] if "target_mask" in batch else jnp.ones(err.shape[:2] + (1,))
        m = jnp.broadcast_to(m, err.shape)
        return jnp.sum(err * m), jnp.sum(m)

    def eval_fn(state):
        tot, n = 0.0, 0.0
        for b in val_batches:
            s, c = sse(state, b)
            tot, n = tot + float(s), n + float(c)
        return {"mse": tot / max(n, 1.0)}

    return eval_fn


def train_poyo(train_batches, val_batches: Sequence[Any] | None, cfg: POYOTrainConfig) -> tuple[POYOReadout, History]:
    """Train the POYO baseline with the generic loop on MSE; returns (best-validation model, history).

    Args:
      train_batches: ``step -> batch`` (pure in step) or a sequence cycled as ``batches[step % n]``;
        a batch is a dict with ``unit/time/type/mask [B, L]``, ``target [B, Q, D]``, optional
        ``target_mask [B, Q]``.
      val_batches: sequence of such batches for early stopping on validation MSE (None = no eval).
    """
    model = POYOReadout(cfg.model, nnx.Rngs(cfg.seed))
    tx = make_optimizer(cfg.lr, weight_decay=cfg.weight_decay, warmup_steps=cfg.warmup_steps,
                        total_steps=cfg.total_steps)
    state = TrainState.create(model, tx, cfg.seed)
    eval_fn = make_poyo_eval(val_batches) if val_batches is not None else None
    loop = LoopConfig(total_steps=cfg.total_steps, eval_every=cfg.eval_every if eval_fn else 0,
                      patience=cfg.patience if eval_fn else None, log_path=cfg.log_path, ckpt_dir=cfg.ckpt_dir,
                      ckpt_every=cfg.ckpt_every, resume=cfg.resume, monitor="mse", mode="min",
                      progress=cfg.progress, desc="poyo")
    state, hist = fit(state, make_train_step(poyo_mse_loss), _batch_source(train_batches), loop, eval_fn=eval_fn)
    best = hist.best_state if hist.best_state is not None else state
    return best.model(), hist
