"""Shared plumbing of the binned-count neural baselines (CycleGAN+WF, NoMAD-inspired, SPINT, NDT2-style,
NDT3-style; specs/baselines.md).

All of them see what the Wiener filter and the LSTM see: 20 ms spike counts of a whole session, z-scored per
session with that session's own statistics (unlabelled activity; pass ``stats=`` at prediction for strictly
causal use), decoded bin by bin from a **causal window** of the last ``window_bins`` bins (zero-padded before
the session start). Targets are centred per dimension and divided by one global scale (as the LSTM), so an
MSE keeps the relative weighting of the raw velocities that the variance-weighted R² rewards.

Training goes through the generic loop :func:`brainvla_jax.train.loop.fit` (resume, CSV log, early stopping,
best-evaluation state): one "epoch" is ``steps_per_epoch`` optimizer steps (default one pass over the
training bins), one validation evaluation per epoch, at most ``max_epochs`` epochs, stop after ``patience``
non-improving evaluations. Batches are a pure function of ``(seed, step)`` so a resumed run replays them.

Also here: a small pre-norm attention block with an optional rotary time embedding and a mask, the Poisson
negative log-likelihood and a multi-bandwidth Gaussian MMD (the building blocks the models share).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from brainvla_jax.baselines.wiener import zscore_stats
from brainvla_jax.train.loop import History, LoopConfig, fit, make_train_step
from brainvla_jax.train.state import TrainState, make_optimizer


# ------------------------------------------------------------------------------------------------------------
# budgets


@dataclasses.dataclass(frozen=True)
class TrainBudget:
    """How long and how one baseline trains (the paper: ≤ 30 epochs, early stopping after 6 non-improving
    validation evaluations).

    Attributes:
      max_epochs, patience: epochs at most; non-improving evaluations (one per epoch) before stopping.
      steps_per_epoch: optimizer steps per epoch; None = one pass over the training bins (``n_bins // batch``).
      batch_size: windows per step (≤ 64 on the 2-core CPU machines, specs/platform.md).
      lr, weight_decay: AdamW (global-norm clip 1.0).
      eval_rows: validation bins evaluated per evaluation (evenly spaced over the validation bins; ours).
      eval_batch: windows per evaluation / prediction forward.
      seed: init, batches, dropout.
      log_path, ckpt_dir, resume: the run-directory contract of :func:`fit` (CSV log; orbax checkpoints with
        ``best/``; continue from the newest checkpoint).
      progress: tqdm bar.
    """

    max_epochs: int = 30
    patience: int = 6
    steps_per_epoch: int | None = None
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    eval_rows: int = 2048
    eval_batch: int = 256
    seed: int = 0
    log_path: str | None = None
    ckpt_dir: str | None = None
    resume: bool = False
    progress: bool = False

    def __post_init__(self):
        for f in ("max_epochs", "patience", "batch_size", "eval_rows", "eval_batch"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"TrainBudget.{f} must be >= 1; got {getattr(self, f)}.")
        if self.steps_per_epoch is not None and self.steps_per_epoch < 1:
            raise ValueError(f"TrainBudget.steps_per_epoch must be >= 1 or None; got {self.steps_per_epoch}.")

    def in_dir(self, run_dir: str | Path | None, name: str) -> "TrainBudget":
        """This budget with its CSV log (and checkpoints, if ``ckpt_dir`` was set) under ``run_dir/name``
        (``run_dir`` itself for ``name=""``)."""
        if run_dir is None:
            return self
        d = Path(run_dir) / name if name else Path(run_dir)
        d.mkdir(parents=True, exist_ok=True)
        return dataclasses.replace(self, log_path=str(d / "log.csv"),
                                   ckpt_dir=str(d / "ckpt") if self.ckpt_dir else None)


# ------------------------------------------------------------------------------------------------------------
# data


@dataclasses.dataclass
class Binned:
    """Sessions concatenated, each preceded by ``W − 1`` zero rows, so that the window ending at any real bin
    is one contiguous slice (the zero rows are the session mean after z-scoring).

    z: float32 [R, N] z-scored counts; counts: float32 [R, N] raw counts; y: float32 [R, D] scaled targets
    (0 where missing); ok: bool [R] (a target to fit / score); session: int32 [R] (index into the list);
    rows: int32 [n] rows with ``ok`` (window ends); starts: first real row of each session; lengths: bins.
    """

    z: np.ndarray
    counts: np.ndarray
    y: np.ndarray
    ok: np.ndarray
    session: np.ndarray
    rows: np.ndarray
    starts: list
    lengths: list
    W: int


def check_sessions(sessions: Sequence, name: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(counts [T, N], velocity [T, D], mask [T]) per session, mask & finite velocity; ValueError otherwise."""
    out = []
    for i, item in enumerate(sessions):
        if not isinstance(item, (tuple, list)) or len(item) not in (2, 3):
            raise ValueError(f"{name}[{i}] must be (counts [T, N], velocity [T, D]) or (counts, velocity, mask [T]).")
        c = np.asarray(item[0], np.float64)
        v = np.asarray(item[1], np.float32)
        m = np.ones(c.shape[0], bool) if len(item) == 2 or item[2] is None else np.asarray(item[2], bool)
        if c.ndim != 2 or v.ndim != 2 or v.shape[0] != c.shape[0] or m.shape != (c.shape[0],):
            raise ValueError(f"{name}[{i}]: expected counts [T, N], velocity [T, D], mask [T] with one T; got "
                             f"{c.shape}, {v.shape}, {m.shape}.")
        out.append((c, v, m & np.all(np.isfinite(v), axis=1)))
    if not out:
        raise ValueError(f"{name} is empty: pass at least one (counts, velocity, mask) session.")
    if len({c.shape[1] for c, _, _ in out}) != 1 or len({v.shape[1] for _, v, _ in out}) != 1:
        raise ValueError(f"{name}: all sessions need the same units and output dims; got "
                         f"{[(c.shape[1], v.shape[1]) for c, v, _ in out]}.")
    return out


def target_scaling(sessions: Sequence[tuple]) -> tuple[np.ndarray, np.float32]:
    """Per-dimension mean [D] and one global scale (√ mean variance) of the valid training targets."""
    yv = np.concatenate([v[m] for _, v, m in sessions])
    if yv.shape[0] == 0:
        raise ValueError("no usable training bins (mask & finite velocity): nothing to fit.")
    return yv.mean(0).astype(np.float32), np.float32(max(math.sqrt(float(yv.var(0).mean())), 1e-8))


def zscore(counts: np.ndarray, stats=None) -> np.ndarray:
    """Counts [T, N] z-scored with ``stats`` = (mean, std) or the session's own statistics."""
    c = np.asarray(counts, np.float64)
    mu, sd = zscore_stats(c) if stats is None else (np.asarray(stats[0], np.float64), np.asarray(stats[1], np.float64))
    return ((c - mu) / sd).astype(np.float32)


def prepare(sessions: Sequence[tuple], W: int, y_mean, y_scale, stats: Sequence | None = None) -> Binned:
    """:class:`Binned` of checked sessions (see :func:`check_sessions`); ``stats[i]`` optionally fixes the
    z-scoring of session i."""
    zs, cs, ys, oks, ss, starts, lengths, off = [], [], [], [], [], [], [], 0
    for i, (c, v, m) in enumerate(sessions):
        N, D, T = c.shape[1], v.shape[1], c.shape[0]
        zs += [np.zeros((W - 1, N), np.float32), zscore(c, None if stats is None else stats[i])]
        cs += [np.zeros((W - 1, N), np.float32), c.astype(np.float32)]
        ys += [np.zeros((W - 1, D), np.float32), ((np.nan_to_num(v) - y_mean) / y_scale * m[:, None]).astype(np.float32)]
        oks += [np.zeros(W - 1, bool), m]
        ss.append(np.full(W - 1 + T, i, np.int32))
        starts.append(off + W - 1)
        lengths.append(T)
        off += W - 1 + T
    ok = np.concatenate(oks)
    return Binned(z=np.concatenate(zs), counts=np.concatenate(cs), y=np.concatenate(ys), ok=ok,
                  session=np.concatenate(ss), rows=np.flatnonzero(ok).astype(np.int32), starts=starts,
                  lengths=lengths, W=W)


def window_index(rows: np.ndarray, W: int) -> np.ndarray:
    """int [B, W]: the rows of the windows ending at ``rows`` (oldest first)."""
    return np.asarray(rows)[:, None] + np.arange(1 - W, 1)[None, :]


def window_batch(data: Binned, rows: np.ndarray) -> dict:
    """The windows ending at ``rows``: z / counts [B, W, N], y [B, W, D], ok [B, W], session [B]."""
    idx = window_index(rows, data.W)
    return dict(z=data.z[idx], counts=data.counts[idx], y=data.y[idx], ok=data.ok[idx].astype(np.float32),
                session=data.session[np.asarray(rows)])


def batch_source(data: Binned, batch_size: int, seed: int, extra: Callable[[np.random.Generator], dict] | None = None):
    """``batch_fn(step)``: windows at rows drawn with an RNG seeded by (seed, step) — pure in the step."""
    if data.rows.size == 0:
        raise ValueError("no usable training bins (mask & finite velocity).")
    B = int(batch_size)

    def batch_fn(step: int) -> dict:
        rng = np.random.default_rng([seed, int(step)])
        b = window_batch(data, rng.choice(data.rows, B, replace=data.rows.size < B))
        if extra is not None:
            b.update(extra(rng))
        return b

    return batch_fn


def eval_rows(data: Binned, n: int) -> np.ndarray:
    """At most ``n`` evenly spaced valid rows (fixed across evaluations)."""
    if data.rows.size <= n:
        return data.rows
    return data.rows[np.linspace(0, data.rows.size - 1, n).round().astype(int)]


def make_mse_eval(val: Binned, predict_last: Callable[[nnx.Module, dict], jax.Array], budget: TrainBudget,
                  extra: dict | None = None) -> Callable[[TrainState], dict]:
    """``eval_fn(state) -> {"mse"}``: MSE (scaled units) of the last-bin prediction over fixed validation bins."""
    rows = eval_rows(val, budget.eval_rows)
    E = min(budget.eval_batch, rows.size)
    chunks = [window_batch(val, np.resize(rows[i:i + E], E)) for i in range(0, rows.size, E)]
    ns = [min(E, rows.size - i) for i in range(0, rows.size, E)]
    extra = extra or {}

    @jax.jit
    def sse(state, b, n):
        pred = predict_last(state.model(), {**b, **extra})
        err = ((pred - b["y"][:, -1]) ** 2).mean(-1)
        return jnp.sum(jnp.where(jnp.arange(err.shape[0]) < n, err, 0.0))

    def eval_fn(state):
        return {"mse": sum(float(sse(state, b, n)) for b, n in zip(chunks, ns)) / rows.size}

    return eval_fn


def steps_per_epoch(budget: TrainBudget, n_rows: int) -> int:
    return budget.steps_per_epoch or max(1, n_rows // budget.batch_size)


def train(model: nnx.Module, loss_fn, batch_fn, eval_fn, budget: TrainBudget, n_rows: int, desc: str,
          trainable=nnx.Param, monitor: str = "mse") -> tuple[nnx.Module, History]:
    """Train ``model`` with :func:`fit` (AdamW, ``budget``); returns (the best evaluation's module, history).

    ``trainable`` is the nnx filter of the optimised variables (the rest stays frozen).
    """
    spe = steps_per_epoch(budget, n_rows)
    total = budget.max_epochs * spe
    tx = make_optimizer(budget.lr, weight_decay=budget.weight_decay)
    state = TrainState.create(model, tx, budget.seed, trainable=trainable)
    loop = LoopConfig(total_steps=total, eval_every=spe, patience=budget.patience, log_path=budget.log_path,
                      ckpt_dir=budget.ckpt_dir, resume=budget.resume, monitor=monitor, mode="min",
                      progress=budget.progress, desc=desc)
    state, hist = fit(state, make_train_step(loss_fn), batch_fn, loop, eval_fn=eval_fn)
    best = hist.best_state if hist.best_state is not None else state
    return best.model(), hist


def masked_mean(x: jax.Array, w: jax.Array) -> jax.Array:
    """Σ x·w / max(Σ w, 1) (w broadcast to x)."""
    w = jnp.broadcast_to(w, x.shape)
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def mse_loss(pred: jax.Array, b: dict) -> jax.Array:
    """Masked MSE of predictions [B, Wo, D] for the last Wo bins of the window."""
    Wo = pred.shape[1]
    return masked_mean(((pred - b["y"][:, -Wo:]) ** 2).mean(-1), b["ok"][:, -Wo:])


def poisson_nll(log_rate: jax.Array, counts: jax.Array) -> jax.Array:
    """Elementwise Poisson NLL (without the log k! constant): exp(r) − k·r."""
    return jnp.exp(log_rate) - counts * log_rate


def mmd2(x: jax.Array, y: jax.Array, sigma2: jax.Array) -> jax.Array:
    """Biased squared MMD between samples x [n, H] and y [m, H], Gaussian kernels summed over the
    bandwidths ``sigma2`` [K] (squared)."""
    def k(a, b):
        d = jnp.sum(a ** 2, -1)[:, None] + jnp.sum(b ** 2, -1)[None, :] - 2 * a @ b.T
        return jnp.exp(-jnp.maximum(d, 0)[..., None] / (2 * sigma2)).sum(-1)

    return k(x, x).mean() + k(y, y).mean() - 2 * k(x, y).mean()


# ------------------------------------------------------------------------------------------------------------
# prediction


def predict_windows(apply_last: Callable, model: nnx.Module, counts, W: int, y_mean, y_scale, stats=None,
                    eval_batch: int = 256, extra: dict | None = None) -> np.ndarray:
    """Causal predictions [T, D] (float32, velocity units): bin k from the window k−W+1 .. k.

    ``apply_last(model, batch) -> [B, D]`` (scaled units) on ``batch = {"z": [B, W, N], "counts": ..}``;
    ``extra`` is merged into every batch (e.g. calibration embeddings).
    """
    c = np.asarray(counts, np.float64)
    if c.ndim != 2:
        raise ValueError(f"counts must be [T, N]; got shape {c.shape}.")
    T, N = c.shape
    z = np.concatenate([np.zeros((W - 1, N), np.float32), zscore(c, stats)])
    raw = np.concatenate([np.zeros((W - 1, N), np.float32), c.astype(np.float32)])
    graphdef, params = nnx.split(model)
    fwd = _jit_apply(apply_last)
    E = max(1, min(eval_batch, T))
    out = []
    for lo in range(0, T, E):
        rows = np.minimum(np.arange(lo, lo + E), T - 1) + W - 1
        idx = window_index(rows, W)
        out.append(np.asarray(fwd(graphdef, params, {"z": z[idx], "counts": raw[idx], **(extra or {})})))
    y = np.concatenate(out)[:T] if out else np.zeros((0, np.shape(y_mean)[0]), np.float32)
    return (y * np.asarray(y_scale) + np.asarray(y_mean)).astype(np.float32)


_JIT_CACHE: dict = {}


def _jit_apply(apply_last):
    if apply_last not in _JIT_CACHE:
        _JIT_CACHE[apply_last] = jax.jit(lambda g, p, b: apply_last(nnx.merge(g, p), b), static_argnums=0)
    return _JIT_CACHE[apply_last]


# ------------------------------------------------------------------------------------------------------------
# layers


def rotary(x: jax.Array, pos: jax.Array, base: float = 10_000.0) -> jax.Array:
    """Rotary embedding of x [..., L, H, dh] by positions pos [..., L] (dh even; halves rotated)."""
    dh = x.shape[-1]
    freq = base ** (-jnp.arange(0, dh // 2, dtype=jnp.float32) / (dh // 2))
    ang = pos[..., :, None, None].astype(jnp.float32) * freq  # [..., L, 1, dh/2]
    c, s = jnp.cos(ang), jnp.sin(ang)
    x1, x2 = x[..., : dh // 2], x[..., dh // 2:]
    return jnp.concatenate([x1 * c - x2 * s, x1 * s + x2 * c], axis=-1)


class Attention(nnx.Module):
    """Multi-head attention ``x [B, Lq, d]`` → ``[B, Lq, d]`` over ``ctx [B, Lk, d_ctx]`` (default x).

    ``mask`` bool broadcastable to [B, Lq, Lk] (True = may attend); ``pos_q``/``pos_k`` [B or 1, L] rotate
    queries and keys (rotary time, values not rotated).
    """

    def __init__(self, dim: int, heads: int, rngs: nnx.Rngs, ctx_dim: int | None = None):
        if dim % heads or (dim // heads) % 2:
            raise ValueError(f"attention dim {dim} must split into {heads} heads of even size.")
        self.heads = heads
        self.q = nnx.Linear(dim, dim, rngs=rngs)
        self.kv = nnx.Linear(ctx_dim or dim, 2 * dim, rngs=rngs)
        self.o = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x, ctx=None, mask=None, pos_q=None, pos_k=None):
        ctx = x if ctx is None else ctx
        B, Lq, d = x.shape
        h, dh = self.heads, d // self.heads
        q = self.q(x).reshape(B, Lq, h, dh)
        k, v = jnp.split(self.kv(ctx).reshape(B, ctx.shape[1], h, 2 * dh), 2, axis=-1)
        if pos_q is not None:
            q, k = rotary(q, pos_q), rotary(k, pos_k if pos_k is not None else pos_q)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(dh)
        if mask is not None:
            logits = jnp.where(jnp.asarray(mask)[:, None], logits, -1e9)
        a = jax.nn.softmax(logits, axis=-1)
        return self.o(jnp.einsum("bhqk,bkhd->bqhd", a, v).reshape(B, Lq, d))


class Block(nnx.Module):
    """Pre-norm transformer block: x + Attn(LN x); x + MLP(LN x) (GELU, ``mlp_ratio`` × wide)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, rngs: nnx.Rngs):
        self.ln1 = nnx.LayerNorm(dim, rngs=rngs)
        self.attn = Attention(dim, heads, rngs)
        self.ln2 = nnx.LayerNorm(dim, rngs=rngs)
        self.fc1 = nnx.Linear(dim, mlp_ratio * dim, rngs=rngs)
        self.fc2 = nnx.Linear(mlp_ratio * dim, dim, rngs=rngs)

    def __call__(self, x, mask=None, pos=None):
        x = x + self.attn(self.ln1(x), mask=mask, pos_q=pos)
        return x + self.fc2(jax.nn.gelu(self.fc1(self.ln2(x))))


def patchify(x: jax.Array, patch: int) -> jax.Array:
    """[B, W, N] → [B, W, P, patch], channels zero-padded to P·patch (NDT2/NDT3 channel patches)."""
    B, W, N = x.shape
    P = -(-N // patch)
    x = jnp.pad(x, ((0, 0), (0, 0), (0, P * patch - N)))
    return x.reshape(B, W, P, patch)


def n_patches(n_units: int, patch: int) -> int:
    return -(-n_units // patch)

