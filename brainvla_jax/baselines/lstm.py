"""RNN baseline: a unidirectional LSTM over the last second of binned counts (specs/baselines.md).

Each prediction for bin k runs the LSTM from a zero state over the window of bins k−49 .. k (50 bins = 1 s,
zero-padded before the session start) of z-scored counts and reads the current-bin velocity out of the last
hidden state. Prediction uses the same sliding 50-bin windows (batched), so a prediction sees exactly "the last
second", as in training; a stateful pass over the whole session would see unbounded history and differ from
what was trained (ours: we chose the windowed form).

Inputs are z-scored per session with that session's own statistics (unlabelled, as the Wiener baseline; pass
``stats=`` to :func:`predict_lstm` for strictly causal use). Targets are centred per dimension and divided by
one global scale, so the MSE keeps the relative weighting of the raw velocities (which is what the
variance-weighted R² rewards). AdamW (optax), at most ``max_epochs`` epochs, early stopping after ``patience``
non-improving validation evaluations (one per epoch); the parameters of the best evaluation are returned.
Training runs through the one loop (:func:`brainvla_jax.train.loop.fit`: resume, CSV log, early stopping, best
checkpoint).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from brainvla_jax.baselines.binned import check_sessions
from brainvla_jax.baselines.wiener import zscore_stats
from brainvla_jax.train.loop import LoopConfig, fit, make_train_step
from brainvla_jax.train.state import TrainState


@dataclasses.dataclass(frozen=True)
class LSTMConfig:
    hidden: int = 256
    layers: int = 2
    window_bins: int = 50  # 1 s of 20 ms bins
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    max_epochs: int = 30
    patience: int = 6
    min_delta: float = 0.0  # an evaluation improves if val_loss < best − min_delta
    steps_per_epoch: int | None = None  # default: one pass over the training bins
    eval_batch: int = 1024

    def __post_init__(self):
        for f in ("hidden", "layers", "window_bins", "batch_size", "max_epochs", "patience", "eval_batch"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"LSTMConfig.{f} must be >= 1; got {getattr(self, f)}.")
        if self.steps_per_epoch is not None and self.steps_per_epoch < 1:
            raise ValueError(f"LSTMConfig.steps_per_epoch must be >= 1 or None; got {self.steps_per_epoch}.")


class LSTMLayer(nnx.Module):
    """One LSTM layer over [B, W, n_in] (gates i, f, g, o; forget bias initialised to 1)."""

    def __init__(self, n_in: int, hidden: int, rngs: nnx.Rngs):
        self.hidden = hidden
        self.inp = nnx.Linear(n_in, 4 * hidden, rngs=rngs)
        self.inp.bias[...] = self.inp.bias[...].at[hidden:2 * hidden].set(1.0)
        self.rec = nnx.Linear(hidden, 4 * hidden, use_bias=False, kernel_init=nnx.initializers.orthogonal(),
                              rngs=rngs)

    def __call__(self, x):
        xi = self.inp(x)  # input projection for every step at once
        Wr = self.rec.kernel[...]

        def body(carry, xt):
            h, c = carry
            i, f, g, o = jnp.split(xt + h @ Wr, 4, axis=-1)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (h, c), h

        z = jnp.zeros(x.shape[:1] + (self.hidden,), x.dtype)
        _, hs = jax.lax.scan(body, (z, z), jnp.swapaxes(xi, 0, 1))
        return jnp.swapaxes(hs, 0, 1)


class LSTMDecoder(nnx.Module):
    """[B, W, N] windows → [B, D] velocity of the window's last bin."""

    def __init__(self, n_in: int, n_out: int, hidden: int, layers: int, rngs: nnx.Rngs):
        self.layers = nnx.List([LSTMLayer(n_in if i == 0 else hidden, hidden, rngs) for i in range(layers)])
        self.readout = nnx.Linear(hidden, n_out, rngs=rngs)

    def __call__(self, x):
        for layer in self.layers:
            x = layer(x)
        return self.readout(x[:, -1])


@flax.struct.dataclass
class LSTMState:
    """A trained LSTM decoder: nnx params + graph, target scaling and config."""

    params: Any
    y_mean: jax.Array  # [D]
    y_scale: jax.Array  # scalar
    graphdef: Any = flax.struct.field(pytree_node=False)
    cfg: LSTMConfig = flax.struct.field(pytree_node=False)


def _prepare(sessions: Sequence[tuple], W: int, name: str, stats=None):
    """Concatenate z-scored sessions (each with its own statistics, or all with ``stats`` = (mean, std)) with
    W−1 zero rows before each; return Z, Y and sample rows."""
    Zs, Ys, rows, off = [], [], [], 0
    for c, v, m in check_sessions(sessions, name):  # validated; m already excludes non-finite velocity
        mu, sd = zscore_stats(c) if stats is None else (np.asarray(stats[0], np.float64),
                                                        np.asarray(stats[1], np.float64))
        z = ((c - mu) / sd).astype(np.float32)
        Zs += [np.zeros((W - 1, c.shape[1]), np.float32), z]
        Ys += [np.zeros((W - 1, v.shape[1]), np.float32), np.nan_to_num(v)]
        rows.append(off + W - 1 + np.flatnonzero(m))
        off += W - 1 + c.shape[0]
    Z, Y = np.concatenate(Zs), np.concatenate(Ys)
    return Z, Y, np.concatenate(rows).astype(np.int32)


def _windows(Z, rows, W):
    """[B, W, N] windows ending at ``rows`` of the padded array Z."""
    return Z[rows[:, None] + jnp.arange(1 - W, 1)[None, :]]


def _epoch_batches(rows: np.ndarray, B: int, seed: int):
    """``batch_fn(step) -> {"rows": int32 [B]}``: consecutive slices of random permutations of ``rows`` (a new one
    when the current one has fewer than B left), the permutations drawn in order from one seeded RNG — a pure
    function of (seed, step), as the loop's resume needs."""
    per_perm = rows.size // B
    rng, perms = np.random.default_rng(seed), []

    def batch_fn(step: int) -> dict:
        j, k = divmod(int(step), per_perm)
        while len(perms) <= j:
            perms.append(rng.permutation(rows))
        return {"rows": perms[j][k * B:(k + 1) * B]}

    return batch_fn


def train_lstm(train: Sequence[tuple], val: Sequence[tuple], cfg: LSTMConfig = LSTMConfig(), seed: int = 0,
               progress: bool = True, *, log_path: str | None = None, ckpt_dir: str | None = None,
               resume: bool = False, norm_stats=None) -> tuple[LSTMState, dict]:
    """Train the LSTM decoder with the one training loop (:func:`brainvla_jax.train.loop.fit`).

    Args:
      train, val: lists of (counts [T, N], velocity [T, D], mask [T]) per session.
      cfg: :class:`LSTMConfig`. seed: init and shuffling seed. progress: a progress bar.
      log_path, ckpt_dir, resume: the loop's run-directory contract (CSV log; orbax checkpoints, one per epoch,
        with the best under ``ckpt_dir/best``; continue from the newest one).
      norm_stats: (mean [N], std [N]) z-scoring every training and validation session (e.g.
        ``wiener.pooled_stats`` of the training sessions: the causal protocol, decode with the same stats);
        None: each session with its own statistics.

    Returns:
      (state, history) with history = {"train_loss": [per epoch], "val_loss": [per evaluation],
      "best_epoch", "stopped_early", "epochs", "loop": the loop's History}; losses are MSE in scaled target units.
    """
    if not train or not val:
        raise ValueError("train and val must each hold at least one (counts, velocity, mask) session.")
    W = cfg.window_bins
    Ztr, Ytr, rtr = _prepare(train, W, "train", norm_stats)
    Zva, Yva, rva = _prepare(val, W, "val", norm_stats)
    if Ztr.shape[1] != Zva.shape[1] or Ytr.shape[1] != Yva.shape[1]:
        raise ValueError(f"train and val differ in units/dims: train {Ztr.shape[1]}/{Ytr.shape[1]}, "
                         f"val {Zva.shape[1]}/{Yva.shape[1]}.")
    if rtr.size == 0 or rva.size == 0:
        raise ValueError(f"no usable bins (mask & finite velocity): train {rtr.size}, val {rva.size}.")
    yv = Ytr[rtr]
    y_mean = yv.mean(0)
    y_scale = np.float32(max(math.sqrt(float(yv.var(0).mean())), 1e-8))
    Ztr_d, Ytr_d = jax.device_put(Ztr), jax.device_put((Ytr - y_mean) / y_scale)
    Zva_d, Yva_d = jax.device_put(Zva), jax.device_put((Yva - y_mean) / y_scale)

    model = LSTMDecoder(Ztr.shape[1], Ytr.shape[1], cfg.hidden, cfg.layers, nnx.Rngs(seed))
    tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adamw(cfg.lr, weight_decay=cfg.weight_decay))
    state = TrainState.create(model, tx, seed)

    def mse(m, Z, Y, rows, weight):
        err = ((m(_windows(Z, rows, W)) - Y[rows]) ** 2).mean(-1)
        return (err * weight).sum() / jnp.maximum(weight.sum(), 1.0)

    def loss_fn(m, batch, key):
        del key
        return mse(m, Ztr_d, Ytr_d, batch["rows"], jnp.ones(batch["rows"].shape[0])), {}

    B = min(cfg.batch_size, rtr.size)
    n_steps = cfg.steps_per_epoch or max(1, rtr.size // B)
    E = min(cfg.eval_batch, rva.size)
    n_chunks = -(-rva.size // E)
    va_rows = np.resize(rva, n_chunks * E).reshape(n_chunks, E)
    va_w = (np.arange(n_chunks * E) < rva.size).astype(np.float32).reshape(n_chunks, E)
    chunk_sse = jax.jit(lambda st, rows, w: mse(st.model(), Zva_d, Yva_d, rows, w) * w.sum())

    def eval_fn(st):
        return {"loss": sum(float(chunk_sse(st, va_rows[i], va_w[i])) for i in range(n_chunks)) / rva.size}

    loop = LoopConfig(total_steps=cfg.max_epochs * n_steps, eval_every=n_steps, patience=cfg.patience,
                      min_delta=cfg.min_delta, ckpt_every=n_steps if ckpt_dir else 0, log_path=log_path,
                      ckpt_dir=ckpt_dir, resume=resume, progress=progress, desc="lstm")
    final, h = fit(state, make_train_step(loss_fn), _epoch_batches(rtr, B, seed), loop, eval_fn=eval_fn)
    steps = np.asarray([r["loss"] for r in h.rows], np.float32)
    epochs = int(final.step) // n_steps
    hist = {"train_loss": [float(np.mean(steps[e * n_steps:(e + 1) * n_steps])) for e in range(epochs)],
            "val_loss": h.column("val_loss"), "stopped_early": h.stopped_early, "epochs": epochs,
            "best_epoch": -1 if h.best_step is None else h.best_step // n_steps - 1, "loop": h}
    best = h.best_state if h.best_state is not None else final
    state = LSTMState(params=best.params, y_mean=jnp.asarray(y_mean), y_scale=jnp.asarray(y_scale),
                      graphdef=best.graphdef, cfg=cfg)
    return state, hist


def _apply_windows_impl(graphdef, params, Z, rows, W):
    return nnx.merge(graphdef, params)(_windows(Z, rows, W))


#: Jitted entry point of :func:`predict_lstm` (graphdef and window length static).
_apply_windows = jax.jit(_apply_windows_impl, static_argnums=(0, 4))


def predict_lstm(state: LSTMState, counts, stats=None) -> np.ndarray:
    """Causal predictions [T, D] (float32 numpy): bin k from the 50-bin window k−49..k (zero-padded).

    Args:
      state: from :func:`train_lstm`.
      counts: [T, N] one session's binned counts.
      stats: optional (mean [N], std [N]) to z-score with; default the session's own statistics. With fixed
        stats, the prediction at bin t depends only on counts[: t + 1].
    """
    W = state.cfg.window_bins
    c = np.asarray(counts, np.float64)
    if c.ndim != 2:
        raise ValueError(f"counts must be [T, N]; got shape {c.shape}.")
    mu, sd = zscore_stats(c) if stats is None else (np.asarray(stats[0]), np.asarray(stats[1]))
    Z = np.concatenate([np.zeros((W - 1, c.shape[1])), (c - mu) / sd]).astype(np.float32)
    T = c.shape[0]
    E = min(state.cfg.eval_batch, max(T, 1))
    n_chunks = -(-T // E)
    rows = np.minimum(np.arange(n_chunks * E), max(T - 1, 0)).astype(np.int32) + W - 1
    Zd = jax.device_put(Z)
    out = [_apply_windows(state.graphdef, state.params, Zd, rows[i * E:(i + 1) * E], W) for i in range(n_chunks)]
    y = np.concatenate([np.asarray(o) for o in out])[:T] if out else np.zeros((0, state.y_mean.shape[0]))
    return (y * np.asarray(state.y_scale) + np.asarray(state.y_mean)).astype(np.float32)
