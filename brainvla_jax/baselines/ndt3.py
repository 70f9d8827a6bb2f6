"""NDT3-style baseline (Table 1, "NDT3"): a causal Transformer over interleaved neural and behaviour tokens.

Not NDT3 itself (Joel Ye et al. 2025 pretrain a large model on thousands of hours of data, then fine-tune);
an "NDT3-style" model trained from scratch on the training sessions. What is kept from NDT3:

- per 20 ms bin, the z-scored counts cut into **channel patches of 32** (one token each), followed by **one
  token per behaviour dimension**; the sequence is ordered by time, then space (patches, then behaviour dims);
- modality-specific input projections and learned space / behaviour-dimension embeddings; **rotary time**
  (every token of bin t is rotated by t) in a **pre-norm causal Transformer** (token-level causal mask);
- **autoregressive** training: the output at a neural token of bin t predicts that patch's counts at bin t+1
  (Poisson NLL), the output at behaviour token (t, d) predicts velocity y_{t,d} (MSE); the behaviour token's
  input is the previous bin's value y_{t−1,d}.

**Previous behaviour at evaluation** (the appendix asks to say which): the model's **own predictions**.
Decoding streams through a segment (a test episode, or the whole session): ŷ_k is computed from the window of
the last ``window_bins`` bins of counts and the model's own predictions ŷ_{k−W} .. ŷ_{k−1}, zero (the training
mean) before the segment start.

**Training on its own predictions** (ours). The velocities are smooth, so with the recorded previous behaviour
as input (teacher forcing) the model learns to copy y_{t−1} and trust it far more than the neural tokens; fed
its own, imperfect predictions the stream then drifts away (exposure bias): R² −10.5 on the tiny D1 store with
teacher forcing, −1.5 with 50 % scheduled sampling from a teacher-forced pass. Here the previous-behaviour
inputs of the gradient pass are what evaluation feeds: the model's **own stop-gradient predictions**, from
``own_passes`` refinement passes over the window (pass 0 fed zeros, pass j fed pass j−1's predictions shifted
by one bin; after j passes bin t's input has seen j rounds of feedback, as in the stream). A fraction
``teacher_rate`` of bins (default 0) gets the recorded behaviour instead, and each input is zeroed with
probability ``behaviour_dropout``. So the model learns how much an own estimate is worth (its errors are
correlated with the current one's) and the loop stays stable. Fed-back estimates are clipped to
±``feedback_clip`` scaled units. Validation (early stopping) scores the same own-prediction streaming on fixed
validation segments of ``val_segment`` bins.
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
class NDT3Config:
    dim: int = 256
    layers: int = 6
    heads: int = 4
    mlp_ratio: int = 4
    patch: int = 32
    window_bins: int = 50
    neural_weight: float = 1.0
    behaviour_dropout: float = 0.0
    teacher_rate: float = 0.0
    own_passes: int = 2
    feedback_clip: float = 5.0
    val_segment: int = 64
    val_segments: int = 64

    def __post_init__(self):
        for f in ("dim", "layers", "heads", "mlp_ratio", "patch", "window_bins", "val_segment", "val_segments"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"NDT3Config.{f} must be >= 1; got {getattr(self, f)}.")
        if self.own_passes < 0:
            raise ValueError(f"NDT3Config.own_passes must be >= 0; got {self.own_passes}.")
        for f in ("behaviour_dropout", "teacher_rate"):
            if not 0 <= getattr(self, f) <= 1:
                raise ValueError(f"NDT3Config.{f} must be in [0, 1]; got {getattr(self, f)}.")
        if self.feedback_clip <= 0:
            raise ValueError(f"NDT3Config.feedback_clip must be > 0; got {self.feedback_clip}.")


#: "paper": 6 layers × 256, 4 heads, 1 s context; "tiny": the 2-core CPU budget (ours).
PRESETS = {"paper": NDT3Config(),
           "tiny": NDT3Config(dim=48, layers=2, heads=4, mlp_ratio=2, window_bins=8, neural_weight=0.2, val_segment=48,
                              val_segments=32)}


def ndt3_config(name: str = "paper", **overrides) -> NDT3Config:
    cfg = resolve_preset(name, PRESETS, kind="NDT3-style preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


class NDT3(nnx.Module):
    """z [B, W, N], previous behaviour [B, W, D] → velocity [B, W, D], next-bin log-rates [B, W, P, patch]."""

    def __init__(self, cfg: NDT3Config, n_units: int, n_out: int, rngs: nnx.Rngs):
        self.cfg = cfg
        P, d = binned.n_patches(n_units, cfg.patch), cfg.dim
        init = jax.nn.initializers.normal(0.02)
        self.neural_in = nnx.Linear(cfg.patch, d, rngs=rngs)
        self.behaviour_in = nnx.Param(init(rngs.params(), (n_out, d)))  # per-dim projection of the scalar
        self.space_emb = nnx.Param(init(rngs.params(), (P + n_out, d)))  # patches, then behaviour dims
        self.blocks = nnx.List([Block(d, cfg.heads, cfg.mlp_ratio, rngs) for _ in range(cfg.layers)])
        self.ln = nnx.LayerNorm(d, rngs=rngs)
        self.behaviour_out = nnx.Linear(d, 1, rngs=rngs)
        self.neural_out = nnx.Linear(d, cfg.patch, rngs=rngs)

    def __call__(self, z, prev):
        B, W, _ = z.shape
        D = prev.shape[-1]
        hn = self.neural_in(patchify(z, self.cfg.patch))  # [B, W, P, d]
        hb = prev[..., None] * self.behaviour_in[...]  # [B, W, D, d]
        P = hn.shape[2]
        h = jnp.concatenate([hn, hb], axis=2) + self.space_emb[...]
        S = P + D
        h = h.reshape(B, W * S, -1)
        L = W * S
        pos = jnp.repeat(jnp.arange(W), S)[None].astype(jnp.float32)
        mask = (jnp.arange(L)[:, None] >= jnp.arange(L)[None, :])[None]
        for blk in self.blocks:
            h = blk(h, mask, pos)
        h = self.ln(h).reshape(B, W, S, -1)
        vel = self.behaviour_out(h[:, :, P:])[..., 0]  # [B, W, D]
        return vel, self.neural_out(h[:, :, :P])


def _prev(y: jax.Array) -> jax.Array:
    """Previous-bin behaviour of a window's targets [B, W, D] (0 before the first bin)."""
    return jnp.concatenate([jnp.zeros_like(y[:, :1]), y[:, :-1]], axis=1)


def own_inputs(model: NDT3, z: jax.Array, n_out: int, passes: int) -> jax.Array:
    """Previous-behaviour inputs [B, W, D] = the model's own stop-gradient predictions after ``passes``
    refinement passes over the window (pass 0 fed zeros); zeros for ``passes == 0``."""
    prev = jnp.zeros(z.shape[:2] + (n_out,), jnp.float32)
    for _ in range(passes):
        own, _ = model(z, prev)
        prev = _prev(jax.lax.stop_gradient(jnp.clip(own, -model.cfg.feedback_clip, model.cfg.feedback_clip)))
    return prev


def ndt3_loss(model: NDT3, b: dict, key) -> tuple[jax.Array, dict]:
    cfg = model.cfg
    B, W, N = b["z"].shape
    k2, k3 = jax.random.split(key)
    prev = own_inputs(model, b["z"], b["y"].shape[-1], cfg.own_passes)
    if cfg.teacher_rate > 0:  # some bins get the recorded previous behaviour (teacher forcing)
        true = _prev(b["y"] * b["ok"][..., None])
        prev = jnp.where(jax.random.uniform(k2, prev.shape[:2] + (1,)) < cfg.teacher_rate, true, prev)
    keep = jax.random.uniform(k3, prev.shape) >= cfg.behaviour_dropout
    vel, log_rate = model(b["z"], prev * keep)
    l_vel = binned.mse_loss(vel, b)
    P = log_rate.shape[2]
    nxt = patchify(b["counts"], cfg.patch)[:, 1:]
    real = (jnp.arange(P * cfg.patch) < N).reshape(P, cfg.patch)
    l_sp = binned.masked_mean(binned.poisson_nll(log_rate[:, :-1], nxt), jnp.broadcast_to(real, nxt.shape))
    return l_vel + cfg.neural_weight * l_sp, {"mse": l_vel, "poisson": l_sp}


def stream(model: NDT3, z_pad: jax.Array, ends: jax.Array, K: int, n_out: int) -> jax.Array:
    """Own-prediction decoding of B segments of K bins: the window of bin k of segment b ends at row
    ``ends[b] + k`` of ``z_pad`` [R, N] → ŷ [B, K, D] (scaled units), ŷ_k fed back as the previous behaviour of
    the later bins."""
    W = model.cfg.window_bins
    B = ends.shape[0]

    def body(hist, k):  # hist [B, W, D]: own predictions for bins k−W .. k−1
        zw = z_pad[(ends + k)[:, None] + jnp.arange(1 - W, 1)[None, :]]
        vel, _ = model(zw, hist)
        y = jnp.clip(vel[:, -1], -model.cfg.feedback_clip, model.cfg.feedback_clip)
        return jnp.concatenate([hist[:, 1:], y[:, None]], axis=1), y

    _, ys = jax.lax.scan(body, jnp.zeros((B, W, n_out), jnp.float32), jnp.arange(K))
    return jnp.swapaxes(ys, 0, 1)


_stream_jit = jax.jit(lambda g, p, z, ends, K, D: stream(nnx.merge(g, p), z, ends, K, D), static_argnums=(0, 4, 5))


def make_stream_eval(val: binned.Binned, cfg: NDT3Config, n_out: int, seed: int = 0):
    """``eval_fn(state) -> {"mse"}``: own-prediction streaming MSE over fixed validation segments."""
    K = cfg.val_segment
    rng = np.random.default_rng([seed, 7])
    cand = np.concatenate([np.arange(s, s + n - K + 1) for s, n in zip(val.starts, val.lengths) if n >= K])
    if cand.size == 0:
        raise ValueError(f"validation sessions are shorter than NDT3Config.val_segment ({K} bins); lower it.")
    starts = np.sort(rng.choice(cand, min(cfg.val_segments, cand.size), replace=False))
    idx = starts[:, None] + np.arange(K)
    y, ok = val.y[idx], val.ok[idx].astype(np.float32)
    z = jax.device_put(val.z)

    @jax.jit
    def mse(state, ends, y, ok):
        pred = stream(state.model(), z, ends, K, n_out)
        return binned.masked_mean(((pred - y) ** 2).mean(-1), ok)

    return lambda state: {"mse": float(mse(state, starts, y, ok))}


@dataclasses.dataclass(frozen=True)
class NDT3Decoder:
    model: Any
    y_mean: np.ndarray
    y_scale: np.float32
    cfg: NDT3Config


def train_ndt3(train: Sequence[tuple], val: Sequence[tuple], cfg: NDT3Config | str = "paper",
               budget: TrainBudget = TrainBudget(), stats=None) -> tuple[NDT3Decoder, History]:
    """Train autoregressively (next-bin Poisson + behaviour MSE, previous-behaviour inputs = own stop-gradient
    predictions, see the module docstring); early-stop on the validation sessions' own-prediction streaming
    MSE."""
    cfg = ndt3_config(cfg) if isinstance(cfg, str) else cfg
    tr, va = binned.check_sessions(train, "train"), binned.check_sessions(val, "val")
    y_mean, y_scale = binned.target_scaling(tr)
    W = cfg.window_bins
    # stats: one (mean, std) for every session (the causal protocol); None: each session's own
    dtr = binned.prepare(tr, W, y_mean, y_scale, None if stats is None else [stats] * len(tr))
    dva = binned.prepare(va, W, y_mean, y_scale, None if stats is None else [stats] * len(va))
    D = dtr.y.shape[1]
    model = NDT3(cfg, dtr.z.shape[1], D, nnx.Rngs(budget.seed))
    model, hist = binned.train(model, ndt3_loss, binned.batch_source(dtr, budget.batch_size, budget.seed),
                               make_stream_eval(dva, cfg, D, budget.seed), budget, dtr.rows.size, "ndt3")
    return NDT3Decoder(model, y_mean, y_scale, cfg), hist


def predict_ndt3(dec: NDT3Decoder, counts, segments: Sequence[tuple[int, int]] | None = None, stats=None,
                 batch: int = 16) -> np.ndarray:
    """Own-prediction causal decoding [T, D] (float32, velocity units; NaN outside ``segments``).

    Args:
      counts: [T, N] one session's binned counts.
      segments: (start, stop) bin ranges decoded as separate streams (previous behaviour zero at each start),
        e.g. the session's episodes; default: the whole session as one stream. Counts before a segment's start
        still fill its first windows (causal history).
      stats: optional fixed (mean, std) to z-score with (default: the session's own statistics).
    """
    c = np.asarray(counts, np.float64)
    if c.ndim != 2:
        raise ValueError(f"counts must be [T, N]; got shape {c.shape}.")
    T, N = c.shape
    W, D = dec.cfg.window_bins, int(np.shape(dec.y_mean)[0])
    segs = [(0, T)] if segments is None else [(int(a), int(b)) for a, b in segments]
    for a, b in segs:
        if not 0 <= a < b <= T:
            raise ValueError(f"segment ({a}, {b}) must satisfy 0 <= start < stop <= T={T}.")
    K = max(b - a for a, b in segs)
    K = -(-K // 32) * 32  # scan lengths rounded up to 32 bins: few compiles, little padding (ours)
    z = jax.device_put(np.concatenate([np.zeros((W - 1, N), np.float32), binned.zscore(c, stats),
                                       np.zeros((K, N), np.float32)]))
    out = np.full((T, D), np.nan, np.float32)
    graphdef, params = nnx.split(dec.model)
    for lo in range(0, len(segs), batch):
        group = segs[lo:lo + batch]
        ends = np.array([a + W - 1 for a, _ in group] + [W - 1] * (batch - len(group)), np.int32)
        ys = np.asarray(_stream_jit(graphdef, params, z, ends, K, D))
        for (a, b), y in zip(group, ys):
            out[a:b] = y[:b - a] * dec.y_scale + dec.y_mean
    return out
