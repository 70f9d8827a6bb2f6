"""The JAX trainers of a sweep, each two ways: K cells in one vmapped program, or one cell through the
existing single-model trainer (the reference the vmapped path must equal, and the sequential benchmark arm).

- ``poyo``: :class:`brainvla_jax.baselines.poyo.POYOReadout` on ``poyo_mse_loss`` (the spike encoder with
  the velocity objective), data and budget from ``stages.baselines.poyo_data`` (the Table 1 row's own:
  ``StoreSampler`` over the training split's eval-mask bins, targets in units of the training std); single-model trainer:
  :func:`brainvla_jax.baselines.poyo.train_poyo`.
- ``lstm``: :class:`brainvla_jax.baselines.lstm.LSTMDecoder`, data from ``stages.build.session_arrays`` as
  ``stages.baselines.run_baselines`` builds it; single-model trainer: :func:`brainvla_jax.baselines.lstm.train_lstm`.
  Its loss is a closure inside ``train_lstm`` (not importable), so the vmapped step states the same objective
  (masked MSE in scaled target units) itself; the equality test guards that they agree.
- ``mlp``: the "w/o VLA" lightweight decoder (:mod:`brainvla_jax.sweep.mlp`).

A data fraction keeps the first ``fraction`` of the training episodes of every session, or with
``Sweep(subset="seeded")`` a subset drawn by the cell's seed (``data.samples.keep_episodes``); a seed sets the
initialisation, the step PRNG keys and the data order.
Every cell of a group reads one shared token array per step (the union of the cells' samples, tokenized once)
through its own gather indices; targets and normalisation statistics are per cell.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from brainvla_jax.sweep import engine
from brainvla_jax.stages.baselines import POYOData, poyo_batch, poyo_data, poyo_model_config  # noqa: F401 (re-exported)

TOKEN_KEYS = ("unit", "time", "type", "mask")


def _tok_call(model, tok):
    """``model`` on a token dict; its ``unit_bias`` (the spike-rate normalisation, when on) passed along."""
    return model(*(tok[k] for k in TOKEN_KEYS), unit_bias=tok.get("unit_bias"))


# ------------------------------------------------------------------------------------------------------------
# shared helpers


def test_episodes(store, cfg) -> np.ndarray:
    """The scored test episodes (``stages.build.limit_episodes`` of the test split, the preset's cap)."""
    from brainvla_jax.stages import build

    return build.limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)


def score_cell(store, eps: np.ndarray, pred_by_session: dict, sr: bool, method: str = "sweep") -> list[dict]:
    """Per test session: ``{"session", "r2", "sr", "n_bins"}`` of decoded per-bin velocities.

    R²: variance-weighted over eval-mask bins (``evaluate.score``'s rule). SR: D2 from the decoded velocities
    (``evaluate.score``), D1 through the open-loop replay of ``stages.baselines.replay_and_score``; NaN when ``sr`` is off
    (D1) — D2's SR costs nothing and is always given."""
    from brainvla_jax import evaluate, metrics
    from brainvla_jax.stages import baselines as baselines_stage

    episodes = [store.episode(int(k)) for k in eps]
    preds = [pred_by_session[e["session"]][int(e["start_bin"]):int(e["stop_bin"])] for e in episodes]
    if store.dataset == "m2" or sr:
        if store.dataset == "m2":
            L = max(len(p) for p in preds)
            acts = np.full((len(preds), L, preds[0].shape[1]), np.nan, np.float32)
            for i, p in enumerate(preds):
                acts[i, :len(p)] = p
            res = evaluate.score(store.dataset, episodes, acts, method=method)
        else:
            res = baselines_stage.replay_and_score(store, eps, preds, method=method)
        return [dict(session=s, r2=v["r2"], sr=v["sr"], n_bins=v["n_bins"]) for s, v in sorted(res.per_session.items())]
    ys, ps, sids = [], [], []
    for e, p in zip(episodes, preds):
        keep = np.asarray(e["eval_mask"], bool) & np.all(np.isfinite(p), axis=-1)
        ys.append(np.asarray(e["action"], np.float64)[keep]); ps.append(np.asarray(p, np.float64)[keep])
        sids.append(e["session"])
    r = metrics.session_r2(ys, ps, sids)
    n = {}
    for s, y in zip(sids, ys):
        n[s] = n.get(s, 0) + len(y)
    return [dict(session=s, r2=float(r["per_session"][s]), sr=float("nan"), n_bins=n[s]) for s in sorted(n)]


def _union(rows_per_cell: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Sorted union U of the cells' sample rows and each cell's indices into it ``[K, B]``."""
    u = np.unique(np.concatenate(rows_per_cell))
    return u, np.stack([np.searchsorted(u, r) for r in rows_per_cell]).astype(np.int32)


def _pad_rows(shared: dict, n: int) -> dict:
    """The shared arrays padded (zeros) to ``n`` rows: one static shape for the vmapped step.

    The union's length changes from step to step with the number of rows the cells happen to share, and every
    new length would recompile the step (cheap on CPU, seconds each on XLA:GPU: the K = 4 regression of
    docs/benchmarks.md). No cell's gather index points into the padding.
    """
    return {k: np.concatenate([v, np.zeros((n - len(v),) + v.shape[1:], v.dtype)]) for k, v in shared.items()}


def _take(shared, idx):
    return jax.tree.map(lambda x: x[idx], shared)


# ------------------------------------------------------------------------------------------------------------
# POYO: the spike encoder with the velocity (MSE) objective


def poyo_train_config(cfg, store, data: POYOData, seed: int):
    from brainvla_jax.baselines import poyo

    return poyo.POYOTrainConfig(model=poyo_model_config(cfg, store), total_steps=data.total, eval_every=data.every,
                                patience=cfg.baseline_patience, seed=seed, progress=False)


def poyo_token_len(store, cfg) -> int:
    """One token length for every cell of a store: the full training split's (fractions only drop windows)."""
    from brainvla_jax.data.samples import StoreSampler

    tr = StoreSampler(store, "train", 1, require_instruction=False)
    va = StoreSampler(store, "val", 1, require_instruction=False)
    return max(tr.token_len, va.token_len)


def poyo_fit_sequential(store, cfg, fraction: float, seed: int, token_len: int | None = None,
                        subset_seed: int | None = None):
    """One cell through the single-model trainer :func:`baselines.poyo.train_poyo` -> (model, data)."""
    from brainvla_jax.baselines import poyo

    data = poyo_data(store, cfg, fraction, seed, token_len, subset_seed)
    model, _ = poyo.train_poyo(data.batch, data.val_batches, poyo_train_config(cfg, store, data, seed))
    return model, data


def _poyo_eval_sse(state, shared, per_cell):
    pred = _tok_call(state.model(), shared)
    err = (pred - per_cell["target"]) ** 2
    m = jnp.broadcast_to(per_cell["target_mask"].astype(jnp.float32)[..., None], err.shape)
    return jnp.sum(err * m), jnp.sum(m)


def poyo_fit_group(store, cfg, cells: Sequence, mesh=None, token_len: int | None = None, make_model=None,
                   progress: bool = False):
    """Train K POYO cells (equal config but for fraction/seed, equal budget) in one vmapped program.

    make_model(POYOConfig, nnx.Rngs) -> module with POYOReadout's call signature (default POYOReadout; the
    ``mlp`` variant passes its decoder): the loss is ``poyo_mse_loss`` on the same batches either way.
    progress: a bar over the group's steps (stderr).

    Returns (stacked final-best states, [POYOData per cell]); ``stacked`` holds the cell axis first (padding
    cells beyond ``len(cells)`` included).
    """
    from brainvla_jax.baselines import poyo
    from brainvla_jax.train.loop import make_train_step
    from brainvla_jax.train.state import TrainState, make_optimizer
    from flax import nnx

    data = [poyo_data(store, cfg, c.fraction, c.seed, token_len, c.subset_seed) for c in cells]
    if len({(d.total, d.every) for d in data}) != 1:
        raise ValueError("poyo_fit_group: the cells' budgets differ; group them by poyo_plan first.")
    tcfgs = [poyo_train_config(cfg, store, d, c.seed) for c, d in zip(cells, data)]
    t0 = tcfgs[0]
    states = []
    for tc in tcfgs:  # as train_poyo: model init, optimizer, state from the cell's seed
        model = (make_model or poyo.POYOReadout)(tc.model, nnx.Rngs(tc.seed))
        tx = make_optimizer(tc.lr, weight_decay=tc.weight_decay, warmup_steps=tc.warmup_steps,
                            total_steps=tc.total_steps)
        states.append(TrainState.create(model, tx, tc.seed))
    prog = engine.CellProgram(make_train_step(poyo.poyo_mse_loss),
                              lambda shared, pc: {**_take(shared, pc["idx"]), "target": pc["target"],
                                                  "target_mask": pc["target_mask"]},
                              _poyo_eval_sse, mesh)
    padded, K = engine.pad_cells(states, prog.n_devices)
    Kp = len(padded)
    pad = lambda xs: list(xs) + [xs[0]] * (Kp - len(xs))
    state = prog.put_cells(engine.stack(padded))
    best = jax.tree.map(jnp.copy, state)  # the step donates ``state``
    stop = engine.EarlyStopping(Kp, t0.patience)
    active = np.array([True] * K + [False] * (Kp - K))
    # validation: the shared tokens are the same val windows for every cell (val sampler seed 1); targets per cell
    val_shared = [{k: vb[k] for k in TOKEN_KEYS + ("unit_bias",) if k in vb} for vb in data[0].val_batches]
    val_cell = [{"target": np.stack(pad([d.val_batches[i]["target"] for d in data])),
                 "target_mask": np.stack(pad([d.val_batches[i]["target_mask"] for d in data]))}
                for i in range(len(val_shared))]
    samplers = pad([d.sampler for d in data])
    scales = pad([d.scale for d in data])
    full = _full_sampler(store, cfg.poyo_batch_size, token_len or samplers[0].token_len, cfg.spike_norm_s)
    bar = engine.progress_bar(t0.total_steps, f"{cells[0].variant} x{K} cells", "step", progress)
    for s in range(t0.total_steps):
        if not active.any():
            break
        bar.update(1)
        idx = [sp.indices(s) for sp in samplers]
        rows = [sp.data.rows[i] for sp, i in zip(samplers, idx)]
        u, gather = _union(rows)
        fidx = np.searchsorted(full.data.rows, u)
        shared = _pad_rows(full.tokens(fidx), sum(len(r) for r in rows))
        arr = store.bins(u, ("action", "eval_mask"))
        per_cell = {"idx": gather,
                    "target": np.stack([(arr["action"][g] / sc)[:, None, :].astype(np.float32)
                                        for g, sc in zip(gather, scales)]),
                    "target_mask": np.stack([arr["eval_mask"][g][:, None] for g in gather])}
        state, _ = prog.step(state, shared, per_cell, active)
        done = s + 1
        if t0.eval_every and done % t0.eval_every == 0:
            tot, n = np.zeros(Kp), np.zeros(Kp)
            for vs, vc in zip(val_shared, val_cell):
                a, b = jax.device_get(prog.evaluate(state, vs, vc))
                tot, n = tot + np.asarray(a, np.float64), n + np.asarray(b, np.float64)
            vals = [float(t) / max(float(c), 1.0) for t, c in zip(tot, n)]
            better = stop.update(vals, done, active)
            best = prog.select(better, state, best)
            active = active & ~stop.stopped
            bar.set_postfix(active=int(active[:K].sum()))
    bar.close()
    any_eval = [b is not None for b in stop.best]
    final = prog.select(np.array([not e for e in any_eval]), state, best)  # no evaluation: the final state
    return final, data


def _full_sampler(store, bs, token_len, spike_norm_s: float = 0.0):
    from brainvla_jax.data.samples import StoreSampler

    return StoreSampler(store, "train", bs, require_instruction=False, buckets=(token_len,),
                        spike_norm_s=spike_norm_s)


def poyo_plan(store, cfg, cell) -> tuple:
    """What makes two POYO cells one program beyond the config: their step budget."""
    from brainvla_jax.data.samples import StoreSampler

    bs = cfg.poyo_batch_size
    n = len(StoreSampler(store, "train", bs, require_instruction=False, fraction=cell.fraction,
                         subset_seed=cell.subset_seed))
    spe = max(1, n // bs)
    if cfg.baseline_steps_per_epoch is not None:
        spe = min(spe, cfg.baseline_steps_per_epoch)
    return (cfg.poyo_steps,) if cfg.poyo_steps is not None else (cfg.baseline_epochs * spe, spe)


def poyo_decode(store, eps: np.ndarray, forward, scales: np.ndarray, chunk: int = 256,
                spike_norm_s: float = 0.0) -> list[dict]:
    """Decode the bins of the test episodes ``eps`` for K cells at once (``_poyo_predict``'s tokenization;
    ``spike_norm_s`` > 0: with each window's ``windows.running_unit_bias``, as the cells trained).

    forward(tokens) -> float32 [K, b, Q, D] (last query read); scales [K, D]. Returns per cell
    ``{session: float32 [T, D]}`` (NaN outside the decoded bins)."""
    from brainvla_jax.data import windows

    K, D = scales.shape
    out = [dict() for _ in range(K)]
    sess = sorted({store.episode(int(k))["session"] for k in eps})
    starts, stops = store.column("episodes", "start_bin"), store.column("episodes", "stop_bin")
    for s in sess:
        sp = store.session_spikes(s)
        T = len(sp.bin_end)
        mine = [int(k) for k in eps if store.episode(int(k))["session"] == s]
        bins = np.concatenate([np.arange(starts[k], stops[k]) for k in mine])
        L = windows.bucket_length(windows.max_window_spikes(sp.spike_times, sp.bin_end[bins]) + 2 * store.n_units)
        res = np.full((K, T, D), np.nan, np.float32)
        ub_all = None if not spike_norm_s else windows.running_unit_bias(  # every decoded bin at once
            sp.spike_times, sp.spike_units, store.n_units, sp.bin_end[bins], windows.session_start(sp.bin_end),
            spike_norm_s)
        for lo in range(0, len(bins), chunk):
            bb = bins[lo:lo + chunk]
            tb = windows.tokenize_windows(sp.spike_times, sp.spike_units, store.n_units, sp.bin_end[bb], min_len=L,
                                          buckets=(L,))
            n = len(bb)
            pad = lambda x: np.concatenate([x, np.repeat(x[-1:], chunk - n, 0)]) if n < chunk else x
            tok = {k: pad(getattr(tb, k)) for k in TOKEN_KEYS}
            if ub_all is not None:
                tok["unit_bias"] = pad(ub_all[lo:lo + chunk])
            y = np.asarray(forward(tok))[:, :n, -1, :]
            res[:, bb] = y * scales[:, None, :]
        for c in range(K):
            out[c][s] = res[c]
    return out


def poyo_forward(states, mesh):
    """forward(tokens) -> float32 [K, b, Q, D] of every stacked POYO state (vmapped, jitted once)."""
    _, repl = _shardings(mesh)
    fwd = jax.jit(lambda st, tok: jax.vmap(lambda s: _tok_call(s.model(), tok))(st))
    return lambda tok: fwd(states, jax.device_put(tok, repl))


def _shardings(mesh):
    from jax.sharding import NamedSharding, PartitionSpec as P

    return NamedSharding(mesh, P("cells")), NamedSharding(mesh, P())
