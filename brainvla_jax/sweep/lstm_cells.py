"""The LSTM baseline as sweep cells: K LSTMs in one vmapped program or one through ``baselines.lstm.train_lstm``
(the reference), and the test-set decoding of all cells (split out of :mod:`brainvla_jax.sweep.trainers`)."""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from brainvla_jax.sweep import engine
from brainvla_jax.sweep.trainers import _shardings


# ------------------------------------------------------------------------------------------------------------
# LSTM


def lstm_config(cfg):
    """The LSTM baseline's config from a PipelineConfig (``stages.baselines.run_baselines``'s rule)."""
    from brainvla_jax.baselines import lstm

    return lstm.LSTMConfig(hidden=cfg.lstm_hidden, max_epochs=cfg.baseline_epochs, patience=cfg.baseline_patience,
                           steps_per_epoch=None if cfg.baseline_steps_per_epoch is None
                           else min(50, cfg.baseline_steps_per_epoch))


def fraction_mask(arrays: dict, starts: np.ndarray, stops: np.ndarray, fraction: float, session: str = "",
                  seed: int | None = None, candidates=None) -> np.ndarray:
    """The training mask of one session restricted to the episodes ``data.samples.keep_episodes`` keeps
    (``seed`` None: its first ``fraction``; an int: a seeded subset of ``candidates``, default its episodes)."""
    if fraction >= 1:
        return arrays["mask"]
    from brainvla_jax.data.samples import keep_episodes

    cand = arrays["episodes"] if candidates is None or seed is None else candidates
    keep = np.zeros_like(arrays["mask"])
    for k in keep_episodes(cand, fraction, session, seed):
        keep[int(starts[k]):int(stops[k])] = True
    return arrays["mask"] & keep


@dataclasses.dataclass
class LSTMData:
    train: dict          # {session: (counts, velocity, mask)} of the full training split
    val: list            # [(counts, velocity, mask)]
    starts: np.ndarray
    stops: np.ndarray
    arrays: dict
    train_eps: dict = dataclasses.field(default_factory=dict)  # {session: its training-split episodes}
    # (mean [N], std [N]) z-scoring every training and validation session, or None: each with its own
    # (``stages.baselines.norm_stats`` of the config's ``baseline_norm``)
    norm: tuple | None = None

    def train_sessions(self, fraction: float, seed: int | None = None) -> list[tuple]:
        return [(c, v, fraction_mask(self.arrays[s], self.starts, self.stops, fraction, s, seed,
                                     self.train_eps.get(s)))
                for s, (c, v, _) in self.train.items()]


def lstm_data(store, cfg) -> LSTMData:
    """The training and validation sessions of ``store``, normalised as ``cfg.baseline_norm`` says — the rule
    of the LSTM row of ``stages.baselines`` (default "train": the pooled statistics of the whole training
    sessions, for every cell whatever its ``fraction``: they are unlabelled activity of the training sessions,
    fixed before any test bin is seen)."""
    from brainvla_jax.stages import baselines, build

    names = build.sessions_of(store, "train") + build.sessions_of(store, "val")
    arrays = {s: build.session_arrays(store, s) for s in names}
    tr = {s: (arrays[s]["counts"], arrays[s]["velocity"], arrays[s]["mask"]) for s in build.sessions_of(store, "train")}
    va = [(arrays[s]["counts"], arrays[s]["velocity"], arrays[s]["mask"]) for s in build.sessions_of(store, "val")]
    norm, _ = baselines.norm_stats(cfg, [c for c, _, _ in tr.values()], {})
    return LSTMData(tr, va, store.column("episodes", "start_bin"), store.column("episodes", "stop_bin"), arrays,
                    {s: store.episode_ids("train", session=s) for s in tr}, norm)


def data_key(cfg) -> tuple:
    """What :func:`lstm_data` reads of a config (the sweep's cache key)."""
    return ("lstm", cfg.baseline_norm)


def lstm_fit_sequential(data: LSTMData, cfg, fraction: float, seed: int, subset_seed: int | None = None):
    """One cell through the single-model trainer :func:`baselines.lstm.train_lstm` -> LSTMState."""
    from brainvla_jax.baselines import lstm

    st, _ = lstm.train_lstm(data.train_sessions(fraction, subset_seed), data.val, lstm_config(cfg), seed=seed,
                            progress=False, norm_stats=data.norm)
    return st


class _Order:
    """A cell's sample order: the epoch permutations of ``train_lstm`` (seeded numpy generator, refilled
    when fewer than B rows are left)."""

    def __init__(self, rows: np.ndarray, seed: int, B: int):
        self.rng = np.random.default_rng(seed)
        self.rows, self.B = rows, B
        self.perm, self.pos = self.rng.permutation(rows), 0

    def next(self) -> np.ndarray:
        if self.pos + self.B > self.perm.size:
            self.perm, self.pos = self.rng.permutation(self.rows), 0
        out = self.perm[self.pos:self.pos + self.B]
        self.pos += self.B
        return out


def lstm_plan(data: LSTMData, cfg, cell) -> tuple:
    """What makes two LSTM cells one program beyond the config: batch size and steps per epoch."""
    from brainvla_jax.baselines import lstm

    lc = lstm_config(cfg)
    _, _, r = lstm._prepare(data.train_sessions(cell.fraction, cell.subset_seed), lc.window_bins, "train", data.norm)
    B = min(lc.batch_size, r.size)
    return B, lc.steps_per_epoch or max(1, r.size // B)


def lstm_fit_group(data: LSTMData, cfg, cells: Sequence, mesh=None, progress: bool = False):
    """Train K LSTM cells (equal config but for fraction/seed, equal ``lstm_plan``) in one vmapped program.

    Returns (stacked best params [Kp...], graphdef, y_mean [Kp, D] float32, y_scale [Kp] float32); Kp ≥ K
    (padding cells last).
    """
    # long: one program — the stacked init, the vmapped step and eval, and the per-cell early stopping share
    # the closure of the K cells' data; split, each piece would take the same eight arguments
    import optax
    from flax import nnx

    from brainvla_jax.baselines import lstm

    lc = lstm_config(cfg)
    W = lc.window_bins
    # the z-scored counts and the targets do not depend on a cell's mask: one shared copy, and per cell only its
    # sample rows
    Ztr, Y, _ = lstm._prepare(data.train_sessions(1.0), W, "train", data.norm)
    rows_of = [lstm._prepare(data.train_sessions(c.fraction, c.subset_seed), W, "train", data.norm)[2] for c in cells]
    Zva, Yva, rva = lstm._prepare(data.val, W, "val", data.norm)
    stats, params0 = [], []
    for r, c in zip(rows_of, cells):
        yv = Y[r]
        y_mean = yv.mean(0)
        y_scale = np.float32(max(math.sqrt(float(yv.var(0).mean())), 1e-8))
        stats.append((y_mean, y_scale, (Y - y_mean) / y_scale, (Yva - y_mean) / y_scale))
        model = lstm.LSTMDecoder(Ztr.shape[1], Y.shape[1], lc.hidden, lc.layers, nnx.Rngs(c.seed))
        graphdef, p = nnx.split(model)
        params0.append(p)
    tx = optax.chain(optax.clip_by_global_norm(lc.grad_clip), optax.adamw(lc.lr, weight_decay=lc.weight_decay))

    def mse(p, Z, Y, rows, weight):
        # the LSTM baseline's objective: per-sample mean squared error over dims, weighted mean over samples
        pred = nnx.merge(graphdef, p)(lstm._windows(Z, rows, W))
        err = ((pred - Y[rows]) ** 2).mean(-1)
        return (err * weight).sum() / jnp.maximum(weight.sum(), 1.0)

    def step_fn(st, b):
        p, o = st
        loss, g = jax.value_and_grad(mse)(p, b["Z"], b["Y"], b["rows"], jnp.ones(b["rows"].shape[0]))
        upd, o = tx.update(g, o, p)
        return (optax.apply_updates(p, upd), o), loss

    def eval_fn(st, shared, pc):
        return mse(st[0], shared["Z"], pc["Y"], shared["rows"], shared["w"]) * shared["w"].sum()

    prog = engine.CellProgram(step_fn, lambda shared, pc: {"Z": shared["Z"], "Y": pc["Y"], "rows": pc["rows"]},
                              eval_fn, mesh)
    padded, K = engine.pad_cells([(p, tx.init(p)) for p in params0], prog.n_devices)
    Kp = len(padded)
    pad = lambda xs: list(xs) + [xs[0]] * (Kp - len(xs))
    state = prog.put_cells(engine.stack(padded))
    best = jax.tree.map(jnp.copy, state[0])
    Ytr_n = prog.put_cells(np.stack(pad([s[2] for s in stats])).astype(np.float32))
    Yva_n = prog.put_cells(np.stack(pad([s[3] for s in stats])).astype(np.float32))
    Z_d = prog.put_shared(jnp.asarray(Ztr))
    Zva_d = prog.put_shared(jnp.asarray(Zva))
    plans = {lstm_plan(data, cfg, c) for c in cells}
    if len(plans) != 1:
        raise ValueError("lstm_fit_group: the cells' batch sizes / steps per epoch differ; group them by lstm_plan.")
    B, n_steps = plans.pop()
    # one generator per cell (padding cells get their own: a shared stateful order would skip cell 0's rows)
    orders = [_Order(r, c.seed, B) for r, c in zip(rows_of, cells)]
    orders += [_Order(rows_of[0], cells[0].seed, B) for _ in range(Kp - K)]
    E = min(lc.eval_batch, rva.size)
    n_chunks = -(-rva.size // E)
    va_rows = np.resize(rva, n_chunks * E).reshape(n_chunks, E)
    va_w = (np.arange(n_chunks * E) < rva.size).astype(np.float32).reshape(n_chunks, E)
    stop = engine.EarlyStopping(Kp, lc.patience, min_delta=lc.min_delta)
    active = np.array([True] * K + [False] * (Kp - K))
    bar = engine.progress_bar(lc.max_epochs, f"lstm x{K} cells", "epoch", progress)
    for epoch in range(lc.max_epochs):
        if not active.any():
            break
        bar.update(1)
        for _ in range(n_steps):
            rows = np.stack([o.next() for o in orders]).astype(np.int32)
            state, _ = prog.step(state, {"Z": Z_d}, {"Y": Ytr_n, "rows": rows}, active)
        tot = np.zeros(Kp)
        for i in range(n_chunks):  # as train_lstm: float chunk sums accumulated on the host
            v = np.asarray(jax.device_get(prog.evaluate(state, {"Z": Zva_d, "rows": va_rows[i], "w": va_w[i]},
                                                        {"Y": Yva_n})))
            tot = tot + np.array([float(x) for x in v])
        better = stop.update(tot / rva.size, epoch, active)
        best = prog.select(better, state[0], best)
        active = active & ~stop.stopped
        bar.set_postfix(active=int(active[:K].sum()))
    bar.close()
    y_mean = np.stack(pad([s[0] for s in stats])).astype(np.float32)
    y_scale = np.array(pad([s[1] for s in stats]), np.float32)
    return best, graphdef, y_mean, y_scale


def lstm_decode(store, eps, cfg, data: LSTMData, graphdef, params, y_mean, y_scale, mesh) -> list[dict]:
    """``predict_lstm`` for K stacked parameter sets at once: per cell {session: float32 [T, D]}, each test
    session z-scored as ``cfg.baseline_norm`` says (``stages.baselines.norm_stats`` of ``data``'s training
    sessions, the ones the cells trained on: by default their pooled statistics, so the prediction at bin t
    depends only on bins ≤ t)."""
    from flax import nnx

    from brainvla_jax.stages import baselines, build
    from brainvla_jax.baselines import lstm
    from brainvla_jax.baselines.wiener import zscore_stats

    lc = lstm_config(cfg)
    W, eval_batch = lc.window_bins, lc.eval_batch
    sessions = sorted({store.episode(int(k))["session"] for k in eps})
    counts = {s: np.asarray(build.session_arrays(store, s)["counts"], np.float64) for s in sessions}
    _, test_st = baselines.norm_stats(cfg, [c for c, _, _ in data.train.values()], counts)  # data's sessions
    _, repl = _shardings(mesh)
    fwd = jax.jit(jax.vmap(lambda p, Z, rows: nnx.merge(graphdef, p)(lstm._windows(Z, rows, W)),
                           in_axes=(0, None, None)))
    K = y_mean.shape[0]
    out = [dict() for _ in range(K)]
    for s in sessions:
        c = counts[s]
        mu, sd = zscore_stats(c) if test_st[s] is None else (np.asarray(test_st[s][0]), np.asarray(test_st[s][1]))
        Z = np.concatenate([np.zeros((W - 1, c.shape[1])), (c - mu) / sd]).astype(np.float32)
        T = c.shape[0]
        E = min(eval_batch, max(T, 1))
        n_chunks = -(-T // E)
        rows = np.minimum(np.arange(n_chunks * E), max(T - 1, 0)).astype(np.int32) + W - 1
        Zd = jax.device_put(Z, repl)
        ys = [np.asarray(fwd(params, Zd, jax.device_put(rows[i * E:(i + 1) * E], repl))) for i in range(n_chunks)]
        y = np.concatenate(ys, axis=1)[:, :T]
        for k in range(K):
            out[k][s] = (y[k] * y_scale[k] + y_mean[k]).astype(np.float32)
    return out
