"""SPINT baseline (Table 1, "SPINT"; Le et al. 2025, Spatial Permutation-Invariant Neural Transformer).

The recorded population is an **unordered set of units**; nothing depends on a unit's index:

- a shared **identity encoder** builds a context-dependent embedding of every unit from **unlabelled
  calibration activity** of its session: ``e_i = MLP₂(mean_c MLP₁(x_i^{(c)}))`` over C calibration windows
  x_i^{(c)} [Wc bins] of unit i (SPINT's IDEncoder: per-trial MLP, average over trials, MLP);
- each unit's recent activity (its window of the last ``window_bins`` z-scored bins) is embedded and added
  to its identity embedding, then a per-unit MLP (so activity and identity interact nonlinearly);
- **cross-attention across units**: one learned query per velocity dimension attends over the unit tokens,
  followed by a feed-forward layer and a scalar readout per query;
- **dynamic channel dropout** in training: each window drops a random fraction r ~ U(0, ``drop_max``) of its
  units from the attention (the identity encoder still sees all calibration activity).

At test time a held-out session's embeddings come from its own calibration activity with the trained
parameters fixed (no gradient updates): transductive use of unlabelled held-out neural data.

Calibration windows (ours): C calibration trials (episodes, when their (start, stop) bins are known), each
**time-normalised** to ``calib_bins`` points, so that the trial-locked average reveals each unit's tuning as
SPINT's calibration trials do; else C windows of ``calib_bins`` bins (from given start bins, or evenly spaced
over the session). The first version took the first ``calib_bins`` bins after each trial start: on the tiny D1
store that is the pre-movement rest (|v| ~10x below its session mean), the embeddings carried no tuning and
SPINT sat at chance (R² −0.00). Training draws the C anchors of each training
session at random every step; validation and test use C evenly spread anchors (fixed).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from brainvla_jax.baselines import binned
from brainvla_jax.baselines.binned import Attention, TrainBudget
from brainvla_jax.config import resolve_preset
from brainvla_jax.train.loop import History


@dataclasses.dataclass(frozen=True)
class SPINTConfig:
    dim: int = 128
    heads: int = 4
    window_bins: int = 50
    calib_bins: int = 50
    n_calib: int = 32
    drop_max: float = 0.5

    def __post_init__(self):
        for f in ("dim", "heads", "window_bins", "calib_bins", "n_calib"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"SPINTConfig.{f} must be >= 1; got {getattr(self, f)}.")
        if not 0 <= self.drop_max < 1:
            raise ValueError(f"SPINTConfig.drop_max must be in [0, 1); got {self.drop_max}.")


PRESETS = {"paper": SPINTConfig(),
           "tiny": SPINTConfig(dim=32, heads=4, window_bins=16, calib_bins=32, n_calib=16)}


def spint_config(name: str = "paper", **overrides) -> SPINTConfig:
    cfg = resolve_preset(name, PRESETS, kind="SPINT preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


def _mlp(n_in, d, rngs):
    return nnx.Sequential(nnx.Linear(n_in, d, rngs=rngs), jax.nn.gelu, nnx.Linear(d, d, rngs=rngs))


class SPINT(nnx.Module):
    """Permutation-invariant decoder: z [B, W, N] + unit embeddings [B, N, d] → velocity [B, D]."""

    def __init__(self, cfg: SPINTConfig, n_out: int, rngs: nnx.Rngs):
        self.cfg = cfg
        d = cfg.dim
        self.id1 = _mlp(cfg.calib_bins, d, rngs)
        self.id2 = _mlp(d, d, rngs)
        self.act = _mlp(cfg.window_bins, d, rngs)
        self.unit_ln = nnx.LayerNorm(d, rngs=rngs)
        self.unit_mlp = _mlp(d, d, rngs)
        self.queries = nnx.Param(jax.nn.initializers.normal(0.02)(rngs.params(), (n_out, d)))
        self.q_ln = nnx.LayerNorm(d, rngs=rngs)
        self.kv_ln = nnx.LayerNorm(d, rngs=rngs)
        self.attn = Attention(d, cfg.heads, rngs)
        self.ff_ln = nnx.LayerNorm(d, rngs=rngs)
        self.ff = _mlp(d, d, rngs)
        self.out = nnx.Linear(d, 1, rngs=rngs)

    def unit_embeddings(self, calib: jax.Array) -> jax.Array:
        """calib [S, C, Wc, N] (z-scored calibration windows of S sessions) → [S, N, d]."""
        x = jnp.transpose(calib, (0, 3, 1, 2))  # [S, N, C, Wc]
        return self.id2(self.id1(x).mean(2))

    def __call__(self, z, emb, unit_mask=None):
        B = z.shape[0]
        u = self.act(jnp.swapaxes(z, 1, 2)) + emb  # [B, N, d]
        u = u + self.unit_mlp(self.unit_ln(u))
        q = jnp.broadcast_to(self.queries[...], (B,) + self.queries.shape)
        m = None if unit_mask is None else unit_mask[:, None, :]
        q = q + self.attn(self.q_ln(q), ctx=self.kv_ln(u), mask=m)
        q = q + self.ff(self.ff_ln(q))
        return self.out(q)[..., 0]


def spint_loss(model: SPINT, b: dict, key) -> tuple[jax.Array, dict]:
    B, W, N = b["z"].shape
    emb = model.unit_embeddings(b["calib"])[b["session"]]
    k1, k2 = jax.random.split(key)
    r = jax.random.uniform(k1, (B, 1)) * model.cfg.drop_max
    keep = jax.random.uniform(k2, (B, N)) >= r
    keep = keep.at[:, 0].set(keep[:, 0] | ~keep.any(1))  # never an empty set
    pred = model(b["z"], emb, keep)
    l = binned.mse_loss(pred[:, None], b)
    return l, {"mse": l}


def calibration_windows(z: np.ndarray, anchors, Wc: int) -> np.ndarray:
    """[C, Wc, N] calibration windows of z [T, N].

    ``anchors`` [C] start bins: the Wc bins from each start (clipped so that they fit; zero-padded if T < Wc).
    ``anchors`` [C, 2] (start, stop) trials: each trial **time-normalised** to Wc points, point j the mean of
    the trial's j-th of Wc equal parts (ours: the trial-locked response of the whole trial, movement included;
    the first Wc bins of a trial are mostly rest on the D1 store: |v| ~10x below its mean there).
    """
    T, N = z.shape
    a = np.asarray(anchors, int)
    if a.ndim == 2:
        if a.shape[1] != 2:
            raise ValueError(f"trial anchors must be [C, 2] (start, stop); got shape {a.shape}.")
        lo, hi = np.clip(a[:, 0], 0, T - 1), np.clip(a[:, 1], 1, T)
        hi = np.maximum(hi, lo + 1)
        cs = np.concatenate([np.zeros((1, N)), np.cumsum(z, 0, dtype=np.float64)])
        edges = lo[:, None] + ((hi - lo)[:, None] * np.arange(Wc + 1)[None, :]) // Wc  # [C, Wc+1]
        e0, e1 = edges[:, :-1], np.maximum(edges[:, 1:], edges[:, :-1] + 1)
        e1 = np.minimum(e1, T)
        return ((cs[e1] - cs[e0]) / np.maximum(e1 - e0, 1)[..., None]).astype(np.float32)
    zz = np.concatenate([z, np.zeros((max(0, Wc - T), N), np.float32)])
    a = np.clip(a, 0, max(0, T - Wc))
    return zz[a[:, None] + np.arange(Wc)[None, :]]


def fixed_anchors(T: int, n: int, Wc: int, anchors=None) -> np.ndarray:
    """n calibration anchors: evenly spread over the given trials ([K] starts or [K, 2] (start, stop)), or
    windows evenly spaced over the session."""
    if anchors is not None and len(anchors):
        a = np.asarray(anchors, int)
        a = a[np.argsort(a if a.ndim == 1 else a[:, 0], kind="stable")]
        return a[np.linspace(0, len(a) - 1, n).round().astype(int)]
    return np.linspace(0, max(0, T - Wc), n).round().astype(int)


@dataclasses.dataclass(frozen=True)
class SPINTDecoder:
    model: Any
    y_mean: np.ndarray
    y_scale: np.float32
    cfg: SPINTConfig


def _apply_last(model: SPINT, b: dict) -> jax.Array:
    return model(b["z"], jnp.broadcast_to(b["emb"], (b["z"].shape[0],) + b["emb"].shape[1:]))


def train_spint(train: Sequence[tuple], val: Sequence[tuple], cfg: SPINTConfig | str = "paper",
                budget: TrainBudget = TrainBudget(), train_anchors: Sequence | None = None,
                val_anchors: Sequence | None = None) -> tuple[SPINTDecoder, History]:
    """Train on the training sessions; early-stop on the validation sessions' MSE, whose unit embeddings
    come from their own calibration windows (as the test sessions').

    Args:
      train, val: lists of (counts [T, N], velocity [T, D], mask [T]) per session.
      train_anchors, val_anchors: optional per-session calibration trials: [K, 2] (start, stop) bins
        (time-normalised, preferred) or [K] start bins (windows of ``calib_bins`` from each).
    """
    cfg = spint_config(cfg) if isinstance(cfg, str) else cfg
    tr, va = binned.check_sessions(train, "train"), binned.check_sessions(val, "val")
    y_mean, y_scale = binned.target_scaling(tr)
    W, Wc, C = cfg.window_bins, cfg.calib_bins, cfg.n_calib
    dtr, dva = binned.prepare(tr, W, y_mean, y_scale), binned.prepare(va, W, y_mean, y_scale)
    ztr = [binned.zscore(c) for c, _, _ in tr]
    cand = [np.asarray(train_anchors[i], int) if train_anchors is not None and len(train_anchors[i])
            else np.arange(max(1, z.shape[0] - Wc + 1)) for i, z in enumerate(ztr)]
    pick = lambda rng, a: a[rng.integers(0, len(a), C)]  # noqa: E731  (rows: starts or (start, stop) pairs)

    def calib(rng):
        return {"calib": np.stack([calibration_windows(z, pick(rng, a), Wc) for z, a in zip(ztr, cand)])}

    model = SPINT(cfg, dtr.y.shape[1], nnx.Rngs(budget.seed))
    # validation: embeddings of each val session from its fixed calibration windows, computed in the eval
    zva = [binned.zscore(c) for c, _, _ in va]
    vcal = np.stack([calibration_windows(z, fixed_anchors(z.shape[0], C, Wc, None if val_anchors is None
                                                           else val_anchors[i]), Wc) for i, z in enumerate(zva)])

    def predict_last(m, b):
        return m(b["z"], m.unit_embeddings(b["vcal"])[b["session"]])

    model, hist = binned.train(model, spint_loss, binned.batch_source(dtr, budget.batch_size, budget.seed, calib),
                               binned.make_mse_eval(dva, predict_last, budget, extra={"vcal": vcal}), budget,
                               dtr.rows.size, "spint")
    return SPINTDecoder(model, y_mean, y_scale, cfg), hist


def session_embeddings(dec: SPINTDecoder, calib_counts, anchors=None, stats=None) -> np.ndarray:
    """[N, d] unit embeddings of one session from its unlabelled calibration counts [T, N] (no gradients)."""
    z = binned.zscore(np.asarray(calib_counts, np.float64), stats)
    cal = calibration_windows(z, fixed_anchors(z.shape[0], dec.cfg.n_calib, dec.cfg.calib_bins, anchors),
                              dec.cfg.calib_bins)
    return np.asarray(dec.model.unit_embeddings(jnp.asarray(cal[None])))[0]


def predict_spint(dec: SPINTDecoder, counts, calib_counts=None, anchors=None, stats=None,
                  eval_batch: int = 256) -> np.ndarray:
    """Causal predictions [T, D] (float32, velocity units) of one session.

    Args:
      counts: [T, N] binned counts to decode.
      calib_counts: unlabelled calibration counts of the session for the unit embeddings (default: ``counts``
        itself — the held-out session's own activity, transductive).
      anchors: calibration trials of ``calib_counts``: [K, 2] (start, stop) or [K] start bins (default: evenly
        spaced windows).
      stats: optional fixed (mean, std) z-scoring of both (default: each array's own statistics).
    """
    emb = session_embeddings(dec, counts if calib_counts is None else calib_counts, anchors, stats)
    return binned.predict_windows(_apply_last, dec.model, counts, dec.cfg.window_bins, dec.y_mean, dec.y_scale,
                                  stats, eval_batch, extra={"emb": emb[None]})
