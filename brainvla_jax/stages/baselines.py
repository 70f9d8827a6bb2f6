"""The Table 1 baselines as a stage: train each on the training split, decode the test sessions causally, score R²
and the open-loop replay SR (specs/baselines.md).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from brainvla_jax import datasets, envs
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.stages.build import (_episode_segments, limit_episodes, session_arrays,
                                      sessions_of)
from brainvla_jax.stages.rollout import score_rollouts


def replay_and_score(store: EpisodeStore, eps: np.ndarray, pred_by_episode: list[np.ndarray], method: str,
                     env: envs.Env | None = None, batch_size: int = 64, replay=None):
    """Open-loop replay of decoded per-bin velocities through the env (no visual feedback), then score.

    This is how the baselines get a success rate (specs/baselines.md): the decoded velocities drive the
    simulated replay from the recorded initial state; D1 success reads the simulated item/target distances.
    replay: a ``rollout.make_open_loop_replay`` program of ``env`` built by the caller once for several calls
    (``run_baselines`` shares one across its baselines); built here, once per call, when not given.
    """
    import jax.numpy as jnp

    from brainvla_jax import rollout

    env = env or datasets.store_env(store)
    episodes = [store.episode(int(k)) for k in eps]
    spikes = {s: store.session_spikes(s) for s in {e["session"] for e in episodes}}
    L = max(int(e["length"]) for e in episodes)
    A = episodes[0]["action"].shape[1]
    acts_all = np.zeros((len(episodes), L, A), np.float32)
    for i, p in enumerate(pred_by_episode):
        acts_all[i, :len(p)] = p
    meas_all = None
    if datasets.get_dataset(store.dataset).scored_by_segment:
        meas_parts = []
        fn = replay
        for lo in range(0, len(episodes), batch_size):
            chunk_eps = episodes[lo:lo + batch_size]
            batch, maxsp = rollout.pack_episodes(chunk_eps, spikes, env.make_init)
            batch, n_real = rollout.pad_batch(batch, batch_size if len(episodes) > batch_size else 1)
            if fn is None:
                fn = rollout.make_open_loop_replay(rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=64))
            Q = batch.n_queries
            acts = np.zeros((batch.n_episodes, Q * 8, A), np.float32)
            acts[:n_real, :min(L, Q * 8)] = acts_all[lo:lo + n_real, :Q * 8]
            out = fn(env.params, jnp.asarray(acts), rollout.shard_batch(batch, None))
            m = datasets.get_dataset(store.dataset).store_meas(out["meas"])
            meas_parts.append({k: np.asarray(v)[:n_real] for k, v in m.items()})
        Lm = max(p["d_item"].shape[1] for p in meas_parts)
        meas_all = {k: np.concatenate([np.pad(p[k], ((0, 0), (0, Lm - p[k].shape[1])), constant_values=np.nan)
                                       for p in meas_parts]) for k in meas_parts[0]}
    return score_rollouts(store.dataset, {"full": (episodes, {"action": acts_all, "meas": meas_all})}, method)["full"]


def train_poyo(cfg, store=None, out=None, data=None, progress: bool = True) -> dict:
    """`brainvla train-encoder --objective poyo`: the POYO baseline as its own run (train, decode, score).

    store: an episode store; or data: a FALCON folder, whose store is then built into ``out``.
    """
    from brainvla_jax.stages.build import build_store

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if store is None:
        if data is None:
            raise ValueError("train-encoder --objective poyo needs --store (an episode store) or --data (a "
                             "FALCON folder; the store is then built into the output folder)")
        store = build_store(data, cfg.dataset, out / "episodes.h5", progress=progress)
    return run_baselines(cfg, store, out, which=["poyo"], progress=progress)[0]


#: Row-label suffix and JSON description of each ``PipelineConfig.baseline_norm`` (docs/baselines.md).
NORM_LABELS = {"train": ("", "pooled training-session statistics (causal)"),
               "calibration": (" (calibration z-score)",
                               "statistics of each test session's first baseline_calib_bins bins (causal after them)"),
               "session": (" (non-causal: test-session z-score)",
                           "statistics of the whole test session (non-causal)")}
#: The rows whose inputs ``baseline_norm`` normalises (POYO sees spike tokens; the transductive rows use the
#: held-out session's own activity by design and say so in their labels).
NORMALISED = ("wiener", "lstm", "ndt2", "ndt3")


def norm_stats(cfg, train_counts, test_counts: dict) -> tuple:
    """(training stats, {test session: stats}) of ``cfg.baseline_norm``; None where a session's own statistics
    are used. "train": the training sessions' pooled statistics (``wiener.pooled_stats``, as the FALCON
    decoders of ``brainvla_jax.streaming``) for training and decoding; "calibration": each session's own for
    training, each test session's first ``cfg.baseline_calib_bins`` bins for decoding; "session": own, the old
    non-causal protocol."""
    from brainvla_jax.baselines.wiener import pooled_stats

    if cfg.baseline_norm == "train":
        st = pooled_stats(train_counts)
        return st, {s: st for s in test_counts}
    if cfg.baseline_norm == "calibration":
        return None, {s: pooled_stats([c[:cfg.baseline_calib_bins]]) for s, c in test_counts.items()}
    return None, {s: None for s in test_counts}


def wiener_decode(cfg, train: list[dict], test_counts: dict) -> dict:
    """Fit the Wiener filter on ``train`` (session dicts: counts, velocity, mask) and decode ``test_counts``
    ({session: [T, N]}) with the normalisation of ``cfg.baseline_norm``; {session: float32 [T, D]}."""
    from brainvla_jax.baselines import wiener

    _, test_st = norm_stats(cfg, [a["counts"] for a in train], test_counts)
    model = wiener.fit_wiener([(a["counts"], a["velocity"], a["mask"]) for a in train],
                              zscore="train" if cfg.baseline_norm == "train" else "session")
    return {s: np.asarray(wiener.predict_wiener(model, c, stats=test_st[s])) for s, c in test_counts.items()}


def lstm_decode(cfg, train: list[dict], val: list[dict], test_counts: dict, progress: bool = True,
                log_dir: Path | None = None) -> dict:
    """Train the LSTM (early stopping on ``val``; CSV log ``log_dir/log.csv``) and decode ``test_counts`` with
    the normalisation of ``cfg.baseline_norm`` (training and validation sessions z-scored as :func:`norm_stats`
    says)."""
    from brainvla_jax.baselines import lstm

    train_st, test_st = norm_stats(cfg, [a["counts"] for a in train], test_counts)
    lcfg = lstm.LSTMConfig(hidden=cfg.lstm_hidden, max_epochs=cfg.baseline_epochs, patience=cfg.baseline_patience,
                           steps_per_epoch=None if cfg.baseline_steps_per_epoch is None
                           else min(50, cfg.baseline_steps_per_epoch))
    st, _ = lstm.train_lstm([(a["counts"], a["velocity"], a["mask"]) for a in train],
                            [(a["counts"], a["velocity"], a["mask"]) for a in val], lcfg, progress=progress,
                            norm_stats=train_st, log_path=None if log_dir is None else str(Path(log_dir) / "log.csv"))
    return {s: lstm.predict_lstm(st, c, stats=test_st[s]) for s, c in test_counts.items()}


def run_baselines(cfg, store_path, out, which=("wiener", "lstm", "poyo"), progress: bool = True) -> list[dict]:
    """Train each baseline on the training split (early stopping on validation), decode the test sessions
    causally, score R² and open-loop replay SR. Writes ``baselines.md/.csv/.json`` into ``out``.

    The inputs of the Wiener filter, LSTM, NDT2- and NDT3-style rows are z-scored as ``cfg.baseline_norm`` says
    (:func:`norm_stats`); the "session" protocol's rows are labelled non-causal."""
    from brainvla_jax import evaluate
    from brainvla_jax.baselines import resolve_baselines

    which = resolve_baselines(which)  # unknown names fail before any training ("did you mean")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = EpisodeStore(store_path)
    from brainvla_jax.train import rundir

    rundir.write_record(out, rundir.fingerprint("baselines", config=cfg, which=which,
                                                data=rundir.store_identity(store)))
    env = datasets.store_env(store)
    from brainvla_jax import rollout

    # one open-loop replay program for every baseline of this store (built once, reused across calls)
    replay = rollout.make_open_loop_replay(rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=64))
    arrays = {s: session_arrays(store, s) for s in store.sessions}
    tr = [arrays[s] for s in sessions_of(store, "train")]
    va = [arrays[s] for s in sessions_of(store, "val")]
    test_sessions = sessions_of(store, "test")
    test_eps = limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)
    train_st, test_st = norm_stats(cfg, [a["counts"] for a in tr], {s: arrays[s]["counts"] for s in test_sessions})
    suffix, norm_desc = NORM_LABELS[cfg.baseline_norm]
    results = []
    for name in which:
        t0 = time.time()
        if name == "wiener":
            pred = wiener_decode(cfg, tr, {s: arrays[s]["counts"] for s in test_sessions})
            label = "Wiener filter"
        elif name == "lstm":
            pred = lstm_decode(cfg, tr, va, {s: arrays[s]["counts"] for s in test_sessions}, progress=progress,
                               log_dir=out / "lstm")
            label = "RNN (LSTM)"
        elif name == "poyo":
            pred = _poyo_predict(cfg, store, test_sessions, out / "poyo", progress=progress)
            label = "POYO"
        else:  # CycleGAN+WF, NoMAD-inspired, SPINT, NDT2-style, NDT3-style (brainvla_jax.baselines)
            from brainvla_jax import baselines

            segs = _episode_segments(store, arrays)
            pred = baselines.train_and_decode(name, cfg, [{**a, "segments": segs[s]} for s, a in zip(
                sessions_of(store, "train"), tr)], [{**a, "segments": segs[s]} for s, a in zip(
                sessions_of(store, "val"), va)], {s: {"counts": arrays[s]["counts"], "segments": segs[s]}
                                                  for s in test_sessions}, out / name, progress=progress,
                train_stats=train_st, test_stats=test_st)
            label = baselines.BASELINES[name].label
        if name in NORMALISED:
            label += suffix
        preds = []
        for k in test_eps:
            e = store.episode(int(k))
            preds.append(pred[e["session"]][int(e["start_bin"]):int(e["stop_bin"])])
        res = replay_and_score(store, test_eps, preds, method=label, env=env, replay=replay)
        row = res.row()
        row["train_seconds"] = round(time.time() - t0, 1)
        results.append(row)
        evaluate.save_json({**res.to_json(), "normalisation": norm_desc if name in NORMALISED else
                            ("held-out session's own activity (transductive)" if name in ("cyclegan", "nomad", "spint")
                             else "none (spike tokens)")}, out / f"{name}.json")
    evaluate.write_table(results, out, "baselines", title=f"Baselines on {store.dataset} test sessions")
    ds = store.dataset
    store.close()
    try:
        from brainvla_jax import report

        report.loss_curves(out, out / "loss_curves.png", title=f"baseline training curves ({ds})")
    except Exception as exc:  # plots never lose the numbers
        print(f"warning: plotting the loss curves failed: {exc}")
    return results


@dataclasses.dataclass
class POYOData:
    """The POYO baseline's training data and budget (one place: the Table 1 row and every sweep cell)."""

    sampler: object      # StoreSampler over the cell's training rows
    scale: np.ndarray    # float64 [D], target scale (training std of the cell's rows)
    val_batches: list    # fixed validation batches (targets in this cell's units)
    total: int
    every: int

    def batch(self, step: int) -> dict:
        return poyo_batch(self.sampler, self.scale, step)


def poyo_batch(sampler, scale, step: int, idx: np.ndarray | None = None) -> dict:
    """The POYO training batch of ``step``: spike tokens, targets in units of the training std (ours), eval mask."""
    if idx is None:
        idx = sampler.indices(step)
    b = sampler.arrays(idx, ("action", "eval_mask"))
    b.update(sampler.tokens(idx))
    out = dict(unit=b["unit"], time=b["time"], type=b["type"], mask=b["mask"],
               target=(b["action"] / scale)[:, None, :].astype(np.float32), target_mask=b["eval_mask"][:, None])
    if "unit_bias" in b:  # the sampler's spike-rate normalisation (cfg.spike_norm_s)
        out["unit_bias"] = b["unit_bias"]
    return out


def poyo_data(store, cfg, fraction: float = 1.0, seed: int = 0, token_len: int | None = None,
              subset_seed: int | None = None) -> POYOData:
    """POYO's training sampler (``fraction`` of the training episodes, data order from ``seed``), target scale,
    fixed validation batches and budget: ``baseline_epochs`` × an epoch (capped at ``baseline_steps_per_epoch``),
    validated once an epoch, or ``poyo_steps`` validated every ``poyo_eval_every`` (ours: CPU presets' budget
    from learning curves). ``token_len`` forces one token bucket (vmapped sweep cells share a shape);
    ``subset_seed`` picks which episodes a fraction keeps (None: the first of every session, ``StoreSampler``)."""
    from brainvla_jax.data.samples import StoreSampler

    bs = cfg.poyo_batch_size
    kw = dict(spike_norm_s=cfg.spike_norm_s, **({} if token_len is None else dict(buckets=(token_len,))))
    train = StoreSampler(store, "train", bs, seed=seed, require_instruction=False, fraction=fraction,
                         subset_seed=subset_seed, **kw)
    val = StoreSampler(store, "val", bs, seed=1, require_instruction=False, **kw)
    vel = store.column("bins", "action")
    scale = np.nanstd(vel[train.data.rows], axis=0) + 1e-8
    steps_per_epoch = max(1, len(train) // bs)
    if cfg.baseline_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, cfg.baseline_steps_per_epoch)
    val_batches = [poyo_batch(val, scale, i) for i in range(min(8, max(1, len(val) // bs)))]
    total, every = cfg.baseline_epochs * steps_per_epoch, steps_per_epoch
    if cfg.poyo_steps is not None:  # (ours) CPU presets: a step budget chosen from learning curves
        total, every = cfg.poyo_steps, min(cfg.poyo_eval_every, cfg.poyo_steps)
    return POYOData(train, scale, val_batches, total, every)


def poyo_model_config(cfg, store):
    """The POYO readout's config: the preset's encoder widened to the store's units, the dataset's action dim."""
    from brainvla_jax.baselines import poyo

    D = datasets.get_dataset(store.dataset).action_dim
    pcfg = poyo.poyo_config(cfg.encoder, out_dim=D)
    return dataclasses.replace(pcfg, encoder=dataclasses.replace(pcfg.encoder, n_units=max(pcfg.encoder.n_units,
                                                                                             store.n_units)))



def _poyo_predict(cfg, store: EpisodeStore, test_sessions, run_dir: Path, progress=True) -> dict:
    """Train the POYO baseline (spike encoder + readout, MSE) and decode every bin of the test sessions."""
    import jax

    from brainvla_jax.baselines import poyo
    from brainvla_jax.data import windows

    D = datasets.get_dataset(store.dataset).action_dim
    data = poyo_data(store, cfg)
    scale = data.scale
    tcfg = poyo.POYOTrainConfig(model=poyo_model_config(cfg, store), total_steps=data.total,
                                eval_every=data.every, patience=cfg.baseline_patience,
                                log_path=str(run_dir / "log.csv"), progress=progress)
    run_dir.mkdir(parents=True, exist_ok=True)
    model, _ = poyo.train_poyo(data.batch, data.val_batches, tcfg)
    fwd = jax.jit(lambda u, t, ty, m, ub: model(u, t, ty, m, unit_bias=ub))
    preds = {}
    for s in test_sessions:
        sp = store.session_spikes(s)
        T = len(sp.bin_end)
        out = np.full((T, D), np.nan, np.float32)
        # decode only the bins that are scored (the test episodes'); every window is causal on its own
        starts, stops = store.column("episodes", "start_bin"), store.column("episodes", "stop_bin")
        bins = np.concatenate([np.arange(starts[k], stops[k]) for k in store.episode_ids(session=s)])
        L = windows.bucket_length(windows.max_window_spikes(sp.spike_times, sp.bin_end[bins]) + 2 * store.n_units)
        ub_all = None if not cfg.spike_norm_s else windows.running_unit_bias(  # every scored bin at once
            sp.spike_times, sp.spike_units, store.n_units, sp.bin_end[bins], windows.session_start(sp.bin_end),
            cfg.spike_norm_s)
        for lo in range(0, len(bins), 256):
            bb = bins[lo:lo + 256]
            te = sp.bin_end[bb]
            tb = windows.tokenize_windows(sp.spike_times, sp.spike_units, store.n_units, te, min_len=L, buckets=(L,))
            n = len(te)
            pad = lambda x: np.concatenate([x, np.repeat(x[-1:], 256 - n, 0)]) if n < 256 else x
            ub = None if ub_all is None else pad(ub_all[lo:lo + 256])
            y = np.asarray(fwd(pad(tb.unit), pad(tb.time), pad(tb.type), pad(tb.mask), ub))[:n, -1, :]
            out[bb] = y * scale
        preds[s] = out
    return preds
