"""The pipeline stages behind the CLI: build, render, train-policy, train-encoder, rollout, baselines, quickstart.

Stages that need the torch policy call :mod:`vla_bridge.stages` (imported inside those functions); nothing in
``brainvla_jax`` imports torch itself.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from brainvla_jax import outputs
from brainvla_jax.data.episodes import EpisodeStore


def load_split_recordings(data: str | Path, dataset: str, progress: bool = True) -> dict[str, list]:
    """discover() + load_recording() for the paper's train / val / test split of ``dataset``."""
    from brainvla_jax.data import falcon, splits

    sp = splits.discover(data, dataset)
    out = {}
    for name in ("train", "val", "test"):
        paths = getattr(sp, name)
        out[name] = [falcon.load_recording(p) for p in paths]
    return out


def build_store(data: str | Path, dataset: str, out: str | Path, progress: bool = True, force: bool = False) -> Path:
    """`brainvla build`: FALCON tree -> episode store (+ dataset_statistics.json merged beside it)."""
    from brainvla_jax import outputs
    from brainvla_jax.data import episodes

    out = episodes.check_output_path(out, force)
    with outputs.exclusive(out, "episode store"):  # a concurrent build of the same store fails before reading
        recs = load_split_recordings(data, dataset, progress)
        return episodes.build_from_recordings(recs, out, dataset=dataset, progress=progress, force=force)


# ------------------------------------------------------------------------------------------------------------
# Envs and rendering for a store

class StoreEnv:
    """The env + renderer of a store's scene as one pytree of params and pure functions (for rollout.py).

    ``params`` = (EnvParams, RenderParams); functions take it first: reset, step_chunk, proprio, observe.
    """

    def __init__(self, dataset: str, pose_map=None, mode: str = "kinematic", camera: str = "front",
                 render_size: int = 256, obs_size: int = 224):
        import jax.numpy as jnp

        from brainvla_jax.envs import core, d1_hand, d2_fingers, render

        self.dataset = dataset
        if dataset == "h1":
            pm = None if pose_map is None else core.PoseMap(scale=jnp.asarray(pose_map[0], jnp.float32),
                                                           offset=jnp.asarray(pose_map[1], jnp.float32))
            ep = d1_hand.make_params(mode=mode, pose_map=pm)
            self.mj_model = d1_hand.mj_model()
        else:
            ep = d2_fingers.make_params(mode=mode)
            self.mj_model = d2_fingers.mj_model()
        self.scene = "d1" if dataset == "h1" else "d2"
        rp = render.scene_render_params(self.scene, camera=camera, height=render_size, width=render_size)
        self.params = (ep, rp)
        self.render_size, self.obs_size = render_size, obs_size
        self._core, self._render = core, render

    def reset(self, p, init):
        return self._core.reset(p[0], init)

    def step_chunk(self, p, state, actions):
        return self._core.step_chunk(p[0], state, actions)

    def proprio(self, p, state):
        return self._core.proprio(p[0], state)

    def observe(self, p, state):
        rgb, _ = self._render.render_state(p[0], p[1], state)
        return self._render.observation_transform(rgb, out_size=self.obs_size)

    def make_init(self, ep: dict):
        from brainvla_jax.envs import d1_hand, d2_fingers

        if self.dataset == "h1":
            return d1_hand.make_init(ep["init_pose"], ep["item_pos"], ep["target_pos"])
        return d2_fingers.make_init(ep["init_pose"], ep["goal"])

    @classmethod
    def for_store(cls, store: EpisodeStore, cfg=None, **kw) -> "StoreEnv":
        """The store's scene; ``cfg`` (a PipelineConfig) sets the render/observation sizes."""
        if cfg is not None:
            kw.setdefault("render_size", cfg.render_size)
            kw.setdefault("obs_size", cfg.obs_size)
        return cls(store.dataset, pose_map=store.pose_map, **kw)


def rollout_meas(dataset: str, meas: dict) -> dict:
    """Rename rollout measurements to the store's names (D2: x [.., 2] -> x_index, x_mrs)."""
    if dataset == "m2" and "x" in meas:
        x = np.asarray(meas["x"])
        return {"x_index": x[..., 0], "x_mrs": x[..., 1]}
    return {k: np.asarray(v) for k, v in meas.items()}


# ------------------------------------------------------------------------------------------------------------
# Sessions as binned arrays (baselines) and open-loop replay scoring

def session_arrays(store: EpisodeStore, session: str) -> dict:
    """Binned counts [T, N] of a whole session, GT velocity [T, D] (NaN outside episodes) and the training
    mask (eval-mask bins inside episodes)."""
    from brainvla_jax.data import falcon

    sp = store.session_spikes(session)
    counts = falcon.bin_spikes(sp.spike_times, sp.spike_units, store.n_units, sp.bin_end)
    T = len(sp.bin_end)
    eps = store.episode_ids(session=session)
    D = store.episode(int(eps[0]))["action"].shape[1] if len(eps) else 1
    vel = np.full((T, D), np.nan, np.float32)
    mask = np.zeros(T, bool)
    for k in eps:
        e = store.episode(int(k))
        a, b = int(e["start_bin"]), int(e["stop_bin"])
        vel[a:b] = e["action"]
        mask[a:b] = e["eval_mask"]
    return dict(counts=counts, velocity=vel, mask=mask, episodes=eps)


def _episode_sessions(store: EpisodeStore, eps: np.ndarray) -> np.ndarray:
    col = store.column("episodes", "session")
    return np.array([col[int(k)].decode() for k in eps], dtype=object)


def sessions_of(store: EpisodeStore, split: str) -> list[str]:
    return sorted(set(_episode_sessions(store, store.episode_ids(split))))


def limit_episodes(store: EpisodeStore, eps: np.ndarray, max_n: int | None) -> np.ndarray:
    """At most ``max_n`` episodes, spread evenly over the sessions (keeps every session represented)."""
    if max_n is None or len(eps) <= max_n:
        return eps
    sess = _episode_sessions(store, eps)
    picks, names = [], sorted(set(sess))
    per = max(1, max_n // len(names))
    for s in names:
        picks.extend(eps[sess == s][:per])
    return np.array(sorted(picks[:max(max_n, len(names))]))


def replay_and_score(store: EpisodeStore, eps: np.ndarray, pred_by_episode: list[np.ndarray], method: str,
                     env: StoreEnv | None = None, batch_size: int = 64):
    """Open-loop replay of decoded per-bin velocities through the env (no visual feedback), then score.

    This is how the baselines get a success rate (specs/baselines.md): the decoded velocities drive the
    simulated replay from the recorded initial state; D1 success reads the simulated item/target distances.
    """
    import jax.numpy as jnp

    from brainvla_jax import evaluate, rollout

    env = env or StoreEnv.for_store(store)
    episodes = [store.episode(int(k)) for k in eps]
    spikes = {s: store.session_spikes(s) for s in {e["session"] for e in episodes}}
    L = max(int(e["length"]) for e in episodes)
    A = episodes[0]["action"].shape[1]
    acts_all = np.zeros((len(episodes), L, A), np.float32)
    for i, p in enumerate(pred_by_episode):
        acts_all[i, :len(p)] = p
    meas_all = None
    if store.dataset == "h1":
        meas_parts = []
        spec, fn = None, None
        for lo in range(0, len(episodes), batch_size):
            chunk_eps = episodes[lo:lo + batch_size]
            batch, maxsp = rollout.pack_episodes(chunk_eps, spikes, env.make_init)
            batch, n_real = rollout.pad_batch(batch, batch_size if len(episodes) > batch_size else 1)
            if fn is None:
                spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=64)
                fn = _replay_fn(spec)
            Q = batch.n_queries
            acts = np.zeros((batch.n_episodes, Q * 8, A), np.float32)
            acts[:n_real, :min(L, Q * 8)] = acts_all[lo:lo + n_real, :Q * 8]
            out = fn(env.params, jnp.asarray(acts), rollout.shard_batch(batch, None))
            m = rollout_meas(store.dataset, out["meas"])
            meas_parts.append({k: np.asarray(v)[:n_real] for k, v in m.items()})
        Lm = max(p["d_item"].shape[1] for p in meas_parts)
        meas_all = {k: np.concatenate([np.pad(p[k], ((0, 0), (0, Lm - p[k].shape[1])), constant_values=np.nan)
                                       for p in meas_parts]) for k in meas_parts[0]}
    return evaluate.score(store.dataset, episodes, acts_all, meas_all, method=method)


_REPLAY_FNS: dict = {}


def _replay_fn(spec):
    """One jitted open-loop replay per env (``rollout.make_open_loop_replay``), reused across calls."""
    from brainvla_jax import rollout

    key = (id(spec.env), spec.chunk)
    if key not in _REPLAY_FNS:
        _REPLAY_FNS[key] = rollout.make_open_loop_replay(spec)
    return _REPLAY_FNS[key]


# ------------------------------------------------------------------------------------------------------------
# Baselines (Table 1): Wiener filter, LSTM, POYO

def run_baselines(cfg, store_path, out, which=("wiener", "lstm", "poyo"), progress: bool = True) -> list[dict]:
    """Train each baseline on the training split (early stopping on validation), decode the test sessions
    causally, score R² and open-loop replay SR. Writes ``baselines.md/.csv/.json`` into ``out``."""
    from brainvla_jax import evaluate
    from brainvla_jax.baselines import resolve_baselines

    which = resolve_baselines(which)  # unknown names fail before any training ("did you mean")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = EpisodeStore(store_path)
    env = StoreEnv.for_store(store)
    arrays = {s: session_arrays(store, s) for s in store.sessions}
    tr = [arrays[s] for s in sessions_of(store, "train")]
    va = [arrays[s] for s in sessions_of(store, "val")]
    test_sessions = sessions_of(store, "test")
    test_eps = limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)
    results = []
    for name in which:
        t0 = time.time()
        if name == "wiener":
            from brainvla_jax.baselines import wiener

            model = wiener.fit_wiener([(a["counts"], a["velocity"], a["mask"]) for a in tr])
            pred = {s: np.asarray(wiener.predict_wiener(model, arrays[s]["counts"])) for s in test_sessions}
            label = "Wiener filter"
        elif name == "lstm":
            from brainvla_jax.baselines import lstm

            lcfg = lstm.LSTMConfig(hidden=cfg.lstm_hidden, max_epochs=cfg.baseline_epochs,
                                   patience=cfg.baseline_patience,
                                   steps_per_epoch=None if cfg.baseline_steps_per_epoch is None
                                   else min(50, cfg.baseline_steps_per_epoch))
            st, _ = lstm.train_lstm([(a["counts"], a["velocity"], a["mask"]) for a in tr],
                                    [(a["counts"], a["velocity"], a["mask"]) for a in va], lcfg, progress=progress)
            pred = {s: lstm.predict_lstm(st, arrays[s]["counts"]) for s in test_sessions}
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
                                                  for s in test_sessions}, out / name, progress=progress)
            label = baselines.BASELINES[name].label
        preds = []
        for k in test_eps:
            e = store.episode(int(k))
            preds.append(pred[e["session"]][int(e["start_bin"]):int(e["stop_bin"])])
        res = replay_and_score(store, test_eps, preds, method=label, env=env)
        row = res.row()
        row["train_seconds"] = round(time.time() - t0, 1)
        results.append(row)
        evaluate.save_json(res.to_json(), out / f"{name}.json")
    evaluate.write_table(results, out, "baselines", title=f"Baselines on {store.dataset} test sessions")
    store.close()
    return results


def _episode_segments(store: EpisodeStore, arrays: dict) -> dict[str, list[tuple[int, int]]]:
    """{session: [(start_bin, stop_bin)] of its episodes} (trial bounds: unlabelled structure)."""
    starts, stops = store.column("episodes", "start_bin"), store.column("episodes", "stop_bin")
    return {s: [(int(starts[k]), int(stops[k])) for k in a["episodes"]] for s, a in arrays.items()}


def _poyo_predict(cfg, store: EpisodeStore, test_sessions, run_dir: Path, progress=True) -> dict:
    """Train the POYO baseline (spike encoder + readout, MSE) and decode every bin of the test sessions."""
    import dataclasses

    import jax

    from brainvla_jax.baselines import poyo
    from brainvla_jax.data import windows
    from brainvla_jax.data.samples import StoreSampler

    D = 7 if store.dataset == "h1" else 2
    pcfg = poyo.poyo_config(cfg.encoder, out_dim=D)
    pcfg = dataclasses.replace(pcfg, encoder=dataclasses.replace(pcfg.encoder, n_units=max(pcfg.encoder.n_units, store.n_units))) \
        if hasattr(pcfg.encoder, "n_units") else pcfg
    bs = 32 if cfg.name.startswith("paper") else min(32, cfg.stage_c_batch)
    train = StoreSampler(store, "train", bs, seed=0, require_instruction=False)
    val = StoreSampler(store, "val", bs, seed=1, require_instruction=False)
    vel = store.column("bins", "action")
    scale = np.nanstd(vel[train.data.rows], axis=0) + 1e-8  # targets in units of the training std (ours)

    def to_batch(s: StoreSampler, step):
        b = s.batch(step, names=("action", "eval_mask"))
        return dict(unit=b["unit"], time=b["time"], type=b["type"], mask=b["mask"],
                    target=(b["action"] / scale)[:, None, :].astype(np.float32),
                    target_mask=b["eval_mask"][:, None])

    steps_per_epoch = max(1, len(train) // bs)
    if cfg.baseline_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, cfg.baseline_steps_per_epoch)
    val_batches = [to_batch(val, i) for i in range(min(8, max(1, len(val) // bs)))]
    total, every = cfg.baseline_epochs * steps_per_epoch, steps_per_epoch
    if cfg.poyo_steps is not None:  # (ours) CPU presets: a step budget chosen from learning curves
        total, every = cfg.poyo_steps, min(cfg.poyo_eval_every, cfg.poyo_steps)
    tcfg = poyo.POYOTrainConfig(model=pcfg, total_steps=total,
                                eval_every=every, patience=cfg.baseline_patience,
                                log_path=str(run_dir / "log.csv"), progress=progress)
    run_dir.mkdir(parents=True, exist_ok=True)
    model, _ = poyo.train_poyo(lambda step: to_batch(train, step), val_batches, tcfg)
    fwd = jax.jit(lambda u, t, ty, m: model(u, t, ty, m))
    preds = {}
    for s in test_sessions:
        sp = store.session_spikes(s)
        T = len(sp.bin_end)
        out = np.full((T, D), np.nan, np.float32)
        # decode only the bins that are scored (the test episodes'); every window is causal on its own
        starts, stops = store.column("episodes", "start_bin"), store.column("episodes", "stop_bin")
        bins = np.concatenate([np.arange(starts[k], stops[k]) for k in store.episode_ids(session=s)])
        L = windows.bucket_length(windows.max_window_spikes(sp.spike_times, sp.bin_end[bins]) + 2 * store.n_units)
        for lo in range(0, len(bins), 256):
            bb = bins[lo:lo + 256]
            te = sp.bin_end[bb]
            tb = windows.tokenize_windows(sp.spike_times, sp.spike_units, store.n_units, te, min_len=L, buckets=(L,))
            n = len(te)
            pad = lambda x: np.concatenate([x, np.repeat(x[-1:], 256 - n, 0)]) if n < 256 else x
            y = np.asarray(fwd(pad(tb.unit), pad(tb.time), pad(tb.type), pad(tb.mask)))[:n, -1, :]
            out[bb] = y * scale
        preds[s] = out
    return preds


# ------------------------------------------------------------------------------------------------------------
# Stage B: LoRA adaptation of the OpenVLA-OFT policy (language-conditioned)

def _vla_config(cfg, store: EpisodeStore):
    from vla_bridge.config import get_config

    A = 7 if store.dataset == "h1" else 2
    return get_config(cfg.vla, action_dim=A, proprio_dim=A, image_size=cfg.obs_size)


def stage_b_batches(store: EpisodeStore, batch_size: int, seed: int = 0, fraction: float = 1.0, cfg=None,
                    split: str = "train", crop: bool = False):
    """``batch_fn(step)`` for stage B: full GT frames (stage B crops them at random; ``crop=True``: the
    evaluation's centre crop), raw proprio, raw action chunks and the segment/trial instruction strings."""
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import FrameRenderer, StoreSampler

    sampler = StoreSampler(store, split, batch_size, seed=seed, fraction=fraction)
    frames = FrameRenderer(StoreEnv.for_store(store, cfg), crop=crop)
    strings = instr.instructions(store.dataset)

    names = ("pose", "chunk", "instruction_id", "qpos", "mocap_pos")
    pool_n = 0 if cfg is None else int(getattr(cfg, "stage_b_pool", 0) or 0)
    if pool_n > 0:
        # (ours) a fixed pool of pre-rendered samples (rendered 64 at a time), batches drawn from it per step
        idx = np.random.default_rng([seed, 12345]).choice(len(sampler), min(pool_n, len(sampler)), replace=False)
        pool = sampler.arrays(np.sort(idx), names)
        imgs = [np.asarray(frames(pool["qpos"][i:i + 64], pool["mocap_pos"][i:i + 64]))
                for i in range(0, len(idx), 64)]
        pool["images"] = np.concatenate(imgs)

        def batch_fn(step: int) -> dict:
            k = np.random.default_rng([seed, int(step)]).integers(0, len(pool["images"]), batch_size)
            return dict(images=pool["images"][k], proprio=pool["pose"][k].astype(np.float32),
                        actions=pool["chunk"][k].astype(np.float32),
                        instructions=[strings[i] for i in pool["instruction_id"][k]])

        return batch_fn

    def batch_fn(step: int) -> dict:
        b = sampler.batch(step, with_tokens=False, names=names)
        return dict(images=frames(b["qpos"], b["mocap_pos"]), proprio=b["pose"].astype(np.float32),
                    actions=b["chunk"].astype(np.float32), instructions=[strings[i] for i in b["instruction_id"]])

    return batch_fn


def train_policy(cfg, store_path, out, base=None, steps=None, lora=True, resume=False, progress=True,
                 fraction: float = 1.0, force: bool = False):
    """`brainvla train-policy` (stage B). Tiny presets start from a randomly initialised policy of the real
    architecture; paper presets load a local OpenVLA-7B directory (``base``)."""
    from vla_bridge import stages
    from brainvla_jax.train import rundir
    from vla_bridge.train import StageBConfig, train_stage_b

    store = EpisodeStore(store_path)
    n_steps = rundir.count(steps, cfg.stage_b_steps)
    dev = stages.default_device()
    model, tok = stages.initial_policy(_vla_config(cfg, store), base, dev)
    scfg = StageBConfig(steps=n_steps, batch_size=cfg.stage_b_batch, lr=cfg.stage_b_lr,
                        lora=lora, full_backbone=lora and cfg.stage_b_backbone == "full", loss=cfg.stage_b_loss,
                        save_every=min(cfg.ckpt_every, n_steps),
                        bf16=dev.type == "cuda", dataset_name=f"brainvla_{store.dataset}")
    eval_fn = None
    if cfg.stage_b_eval_batches:
        # (ours) early stopping on validation: teacher-forced L1/R² on fixed batches of each split
        evb = {}
        for k, split in enumerate(("train", "val", "test")):
            try:
                import dataclasses as _dc

                bf = stage_b_batches(store, scfg.batch_size, seed=100 + k, cfg=_dc.replace(cfg, stage_b_pool=0),
                                     split=split, crop=True)
            except ValueError:
                continue  # a split without samples
            evb[split] = [bf(i) for i in range(cfg.stage_b_eval_batches)]
        if "val" in evb:
            eval_fn = stages.stage_b_eval_fn(tok, store.stats, evb)
    inputs = dict(preset=rundir.config_without(cfg, "stage_b_steps"), data=rundir.store_identity(store),
                  fraction=fraction)
    res = train_stage_b(model, tok, stage_b_batches(store, scfg.batch_size, fraction=fraction, cfg=cfg), store.stats, out, scfg,
                        resume=resume, base_dir=base, progress=progress, eval_fn=eval_fn,
                        patience=cfg.stage_b_patience, inputs=inputs, force=force)
    final = Path(out) / "final"
    if res["best_checkpoint"] is not None:
        _link_final(Path(res["best_checkpoint"]), final)
    store.close()
    return res


def _link_final(ck: Path, final: Path):
    """Point ``final`` at the last checkpoint: a *relative* symlink (the run directory can be moved), swapped
    in atomically; a copy where links fail."""
    import os
    import shutil

    from brainvla_jax import outputs

    tmp = outputs.temp_name(final)
    try:
        os.symlink(os.path.relpath(ck.resolve(), final.parent.resolve()), tmp, target_is_directory=True)
    except OSError:
        shutil.copytree(ck, tmp)
    if final.is_dir() and not final.is_symlink():
        shutil.rmtree(final)
    os.replace(tmp, final)


def load_trained_policy(policy_dir, store: EpisodeStore, conditioning="auto"):
    """A frozen :class:`vla_bridge.policy.TorchVLAPolicy` from a stage B directory (its ``final`` if present)."""
    from vla_bridge import stages

    return stages.load_frozen_policy(policy_dir, store.stats, {"h1": "d1", "m2": "d2"}[store.dataset], conditioning)


# ------------------------------------------------------------------------------------------------------------
# Stage C: the spike encoder (alignment + action through the frozen torch policy)

def _encoder_state(cfg, store: EpisodeStore, out_dim: int, lr: float, seed: int = 0):
    import dataclasses

    from flax import nnx

    from brainvla_jax.encoder.model import SpikeEncoder, encoder_config
    from brainvla_jax.train.loop import EncoderTrainModel
    from brainvla_jax.train.state import TrainState, make_optimizer

    ecfg = encoder_config(cfg.encoder, out_dim=out_dim)
    ecfg = dataclasses.replace(ecfg, n_units=max(ecfg.n_units, store.n_units))
    model = EncoderTrainModel(SpikeEncoder(ecfg, nnx.Rngs(seed)))
    return TrainState.create(model, make_optimizer(lr, weight_decay=1e-4), seed), ecfg


def train_encoder(cfg, store=None, out=None, policy_dir=None, objective="both", data=None, steps=None,
                  resume=False, progress=True, fraction: float = 1.0, force: bool = False):
    """`brainvla train-encoder`. objective: align | action | both (stage C) or poyo (the baseline)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if objective == "poyo":
        if store is None:
            if data is None:
                raise ValueError("train-encoder --objective poyo needs --store (an episode store) or --data (a "
                                 "FALCON folder; the store is then built into the output folder)")
            store = build_store(data, cfg.dataset, out / "episodes.h5", progress=progress)
        rows = run_baselines(cfg, store, out, which=["poyo"], progress=progress)
        return rows[0]
    if store is None:
        raise ValueError("train-encoder needs --store (an episode store from `brainvla build`)")
    if objective in ("action", "both") and policy_dir is None:
        raise ValueError(f"objective {objective!r} needs --policy (a stage B policy directory)")
    return stage_c(cfg, store, out, policy_dir, objective=objective, steps=steps, resume=resume,
                   progress=progress, fraction=fraction, force=force)


def stage_c(cfg, store_path, out: Path, policy_dir, objective="both", steps=None, resume=False, progress=True,
            fraction: float = 1.0, force: bool = False):
    """Train the spike encoder: L = L_action + λ·L_align ("both"), L_action ("action"), or L_align ("align").

    The encoder forward runs in JAX under ``jax.vjp``; Z crosses to the frozen torch policy through DLPack,
    which returns dL_action/dZ; one pullback with cotangents (dL/dZ, λ) gives the combined gradient
    (``vla_bridge.train.make_stage_c_step``). Orbax checkpoints every ``cfg.ckpt_every`` steps; ``resume``
    restores the newest valid checkpoint of this run and continues with the same batches (batch = f(seed,
    step)); ``out`` records the run fingerprint (``train.rundir``), so another run's directory is refused.
    """
    import csv

    import jax
    import jax.numpy as jnp
    from tqdm.auto import tqdm

    from brainvla_jax import outputs
    from brainvla_jax.align import mean_over_latents, multi_positive_contrastive_loss
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import FrameRenderer, StoreSampler
    from brainvla_jax.train.checkpoint import Checkpointer
    from brainvla_jax.train import rundir
    from brainvla_jax.train.loop import make_encoder_step

    out = Path(out)
    store = EpisodeStore(store_path)
    total = rundir.count(steps, cfg.stage_c_steps)
    fp = rundir.fingerprint("stage_c", config=rundir.config_without(cfg, "stage_c_steps"), objective=objective,
                            data=rundir.store_identity(store), fraction=fraction, seed=0,
                            policy=None if policy_dir is None else rundir.run_identity(policy_dir))
    run = rundir.prepare_run_dir(out, fp, resume=resume, force=force, budget={"steps": total},
                                 artifacts=("ckpt", "ckpt_best", "log.csv", "early_stopping.json", "encoder.json"))
    policy = load_trained_policy(policy_dir, store) if policy_dir is not None else None
    if policy is not None:
        out_dim = policy.cfg.hidden_size
        lang = jnp.asarray(policy.language_targets(list(instr.instructions(store.dataset))))
    else:
        # align-only without a policy: the language targets must still come from the VLA's embeddings
        raise ValueError("stage C needs --policy: the language targets are the frozen policy's token embeddings")
    state, ecfg = _encoder_state(cfg, store, out_dim, cfg.stage_c_lr)
    sampler = StoreSampler(store, "train", cfg.stage_c_batch, seed=1, fraction=fraction)
    frames = FrameRenderer(StoreEnv.for_store(store, cfg), crop=True)
    ck = Checkpointer(out / "ckpt", keep=3)
    start, restored = 0, None
    if run.resume:
        restored = ck.restore_valid(state, run_id=run.run_id)
        if restored is not None:
            state, start = restored[0], int(restored[0].step)
    graphdef, frozen = state.graphdef, state.frozen

    def enc_apply(params, b):
        from flax import nnx

        model = nnx.merge(graphdef, params, frozen)
        return model.encoder(b["unit"], b["time"], b["type"], b["mask"], dropout_key=b["key"])

    def align_fn(params, z, b):
        from flax import nnx

        model = nnx.merge(graphdef, params, frozen)
        return multi_positive_contrastive_loss(mean_over_latents(z), b["z_lang"], b["instruction_ids"],
                                               model.logit_scale())

    if objective == "align":
        jstep = jax.jit(make_encoder_step("align"))
    else:
        from vla_bridge.train import make_stage_c_step

        lam = cfg.lambda_align if objective == "both" else 0.0
        cstep = make_stage_c_step(enc_apply, align_fn, state.tx, policy, lambda_align=lam)
    # validation: the same objective on fixed batches of the validation sessions (no dropout), every
    # ckpt_every steps; the best encoder is kept in ckpt_best/ and training stops after `stage_c_patience`
    # evaluations without improvement (None: never stop early)
    val_batches = []
    try:
        vs = StoreSampler(store, "val", cfg.stage_c_batch, seed=2)
        val_batches = [vs.batch(i, names=("pose", "chunk", "instruction_id", "qpos", "mocap_pos"))
                       for i in range(cfg.stage_c_val_batches)]
        if objective != "align":  # the validation frames are fixed: render them once
            for vb in val_batches:
                vb["images"] = frames(vb["qpos"], vb["mocap_pos"])
    except ValueError:
        pass  # no validation samples: train for the full budget
    best_ck = Checkpointer(out / "ckpt_best", keep=1)
    meta_path = out / "early_stopping.json"  # a readable copy; the checkpoint's meta is what resume trusts
    es = dict((restored[1] if restored else {}).get("es") or {"best": None, "best_step": None, "bad": 0})

    def validate(state):
        from flax import nnx

        model = nnx.merge(graphdef, state.params, frozen)
        tot = []
        for vb in val_batches:
            ids = jnp.asarray(vb["instruction_id"], jnp.int32)
            z = model.encoder(jnp.asarray(vb["unit"]), jnp.asarray(vb["time"]), jnp.asarray(vb["type"]),
                              jnp.asarray(vb["mask"]))
            la = float(multi_positive_contrastive_loss(mean_over_latents(z), lang[ids], ids, model.logit_scale()))
            if objective == "align":
                tot.append(la)
                continue
            from vla_bridge.stages import validation_action_l1

            lact = validation_action_l1(policy, vb["images"], vb["pose"], vb["chunk"], z)
            tot.append(lact + (cfg.lambda_align * la if objective == "both" else 0.0))
        return float(np.mean(tot))

    log_path = out / "log.csv"
    # drop rows past the checkpoint (they will be recomputed identically)
    new = start == 0 or not rundir.truncate_csv(log_path, start)
    logf = open(log_path, "w" if new else "a", newline="")
    w = csv.writer(logf)
    if new:
        w.writerow(["step", "loss", "action_loss", "align_loss", "seconds", "val_loss"])
    bar = tqdm(total=total, initial=start, desc=f"stage C ({objective})", disable=not progress)
    t0 = time.time()
    m = {}
    pool = None
    if objective != "align" and cfg.stage_b_pool > 0:
        # (ours) the stage-B frame pool for stage C too: a fixed set of training samples rendered once (64 at a
        # time); each step draws its batch from it and tokenises the spike windows on the fly
        rng0 = np.random.default_rng([1, 54321])
        pidx = np.sort(rng0.choice(len(sampler), min(cfg.stage_b_pool, len(sampler)), replace=False))
        pa = sampler.arrays(pidx, ("qpos", "mocap_pos"))
        pool = dict(idx=pidx, images=np.concatenate([np.asarray(frames(pa["qpos"][i:i + 64], pa["mocap_pos"][i:i + 64]))
                                                     for i in range(0, len(pidx), 64)]))

    def train_batch(step):
        if pool is None:
            return sampler.batch(step, names=("pose", "chunk", "instruction_id", "qpos", "mocap_pos"))
        k = np.random.default_rng([1, int(step)]).integers(0, len(pool["idx"]), cfg.stage_c_batch)
        idx = pool["idx"][k]
        b = sampler.arrays(idx, ("pose", "chunk", "instruction_id"))
        b.update(sampler.tokens(idx))
        b["images"] = pool["images"][k]
        return b

    try:
        for step in range(start, total):
            b = train_batch(step)
            ids = jnp.asarray(b["instruction_id"], jnp.int32)
            enc = dict(unit=jnp.asarray(b["unit"]), time=jnp.asarray(b["time"]), type=jnp.asarray(b["type"]),
                       mask=jnp.asarray(b["mask"]), instruction_ids=ids, z_lang=lang[ids],
                       key=jax.random.fold_in(state.rng, step))
            if objective == "align":
                enc.pop("key")
                state, mm = jstep(state, enc)
                m = {"loss": float(mm["loss"]), "action_loss": float("nan"), "align_loss": float(mm["align_loss"])}
            else:
                enc.update(images=b["images"] if "images" in b else frames(b["qpos"], b["mocap_pos"]),
                           proprio=b["pose"].astype(np.float32),
                           actions=b["chunk"].astype(np.float32))
                params, opt_state, m = cstep(state.params, state.opt_state, enc)
                state = state.replace(params=params, opt_state=opt_state, step=state.step + 1)
            last = (step + 1) % cfg.ckpt_every == 0 or step + 1 == total
            vl = validate(state) if (last and val_batches) else None
            w.writerow([step + 1, f"{m['loss']:.6f}", f"{m['action_loss']:.6f}", f"{m['align_loss']:.6f}",
                        f"{time.time() - t0:.2f}", "" if vl is None else f"{vl:.6f}"])
            bar.update(1)
            bar.set_postfix(loss=f"{m['loss']:.4f}", **({} if vl is None else {"val": f"{vl:.4f}"}))
            if last:
                logf.flush()
                if vl is not None:
                    if es["best"] is None or vl < es["best"]:
                        es.update(best=vl, best_step=step + 1, bad=0)
                        best_ck.save(step + 1, state, {"val_loss": vl, "run_id": run.run_id})
                    else:
                        es["bad"] += 1
                ck.save(step + 1, state, {"objective": objective, "run_id": run.run_id, "es": es})
                if vl is not None:
                    outputs.write_json(meta_path, es, "early-stopping state", lock=False)
                    if cfg.stage_c_patience is not None and es["bad"] >= cfg.stage_c_patience:
                        if progress:
                            print(f"stage C: early stop at step {step + 1} (best val {es['best']:.4f} at "
                                  f"step {es['best_step']})")
                        break
    finally:
        bar.close()
        logf.close()
    outputs.write_json(out / "encoder.json", dict(preset=cfg.encoder, out_dim=out_dim, n_units=ecfg.n_units,
                                                  objective=objective, steps=int(state.step), policy=str(policy_dir),
                                                  best_step=es["best_step"], best_val_loss=es["best"]), lock=False)
    store.close()
    return {"step": int(state.step), "best_step": es["best_step"], "best_val_loss": es["best"], **m}


def instruction_retrieval(cfg, store_path, encoder_dir, policy_dir, split: str = "test", n_batches: int = 16,
                          batch_size: int = 32, seed: int = 3) -> dict:
    """Held-out instruction retrieval from neural embeddings (issue 11): for samples of ``split``, rank every
    instruction of the dataset by the cosine between the sample's pooled encoder output (mean over the 38
    latents) and the instruction's language target (the frozen policy's masked-mean token embeddings).

    Returns {"top1", "top5", "n", "n_instructions", "chance_top1"}; chance = 1 / number of instructions."""
    import jax.numpy as jnp

    from brainvla_jax.align import mean_over_latents
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import StoreSampler

    store = EpisodeStore(store_path)
    policy = load_trained_policy(policy_dir, store)
    strings = list(instr.instructions(store.dataset))
    lang = np.array(policy.language_targets(strings), np.float32)
    lang /= np.linalg.norm(lang, axis=1, keepdims=True) + 1e-12
    encode, params = load_encoder(encoder_dir, cfg, store)
    sampler = StoreSampler(store, split, batch_size, seed=seed)
    hits1 = hits5 = n = 0
    for i in range(n_batches):
        b = sampler.batch(i, names=("instruction_id",))
        z = encode(params, jnp.asarray(b["unit"]), jnp.asarray(b["time"]), jnp.asarray(b["type"]), jnp.asarray(b["mask"]))
        zn = np.array(mean_over_latents(z), np.float32)
        zn /= np.linalg.norm(zn, axis=1, keepdims=True) + 1e-12
        order = np.argsort(-(zn @ lang.T), axis=1)
        ids = np.asarray(b["instruction_id"])
        hits1 += int((order[:, 0] == ids).sum())
        hits5 += int((order[:, :5] == ids[:, None]).any(1).sum())
        n += len(ids)
    store.close()
    return dict(top1=hits1 / n, top5=hits5 / n, n=n, n_instructions=len(strings), chance_top1=1 / len(strings))


def load_encoder(enc_dir, cfg, store: EpisodeStore, which: str = "best"):
    """(encode_fn(params, unit, time, type, mask) -> Z, params) from a stage C run directory."""
    from flax import nnx

    from brainvla_jax.train.checkpoint import Checkpointer

    meta = json.loads((Path(enc_dir) / "encoder.json").read_text())
    state, _ = _encoder_state(cfg, store, meta["out_dim"], 1e-3)
    d = Path(enc_dir) / "ckpt_best"
    if which != "best" or not d.exists() or Checkpointer(d).latest_step() is None:
        d = Path(enc_dir) / "ckpt"  # ``which="last"``, or no validation split: the last checkpoint
    state, _ = Checkpointer(d).restore(like=state)
    graphdef, frozen = state.graphdef, state.frozen

    def encode(params, unit, time, typ, mask):
        return nnx.merge(graphdef, params, frozen).encoder(unit, time, typ, mask)

    return encode, state.params


# ------------------------------------------------------------------------------------------------------------
# Causal rollouts of the brain-conditioned (or oracle) policy, reports, plots, videos

def causal_rollout(store: EpisodeStore, eps: np.ndarray, policy, encode=None, enc_params=None,
                   modalities=("full",), batch_size: int = 64, progress: bool = True, env: StoreEnv | None = None):
    """Roll out ``policy`` (host-called, e.g. TorchVLAPolicy) on episodes ``eps`` for each modality variant.

    All variants of all episodes run in the same batched passes (episodes are replicated per variant and the
    modality flags ride along in the batch). Returns {variant: (episodes, rollout output dict)} with numpy
    arrays trimmed to the real episodes.
    """
    from brainvla_jax import rollout
    from brainvla_jax.policy import get_modality

    env = env or StoreEnv.for_store(store)
    episodes = [store.episode(int(k)) for k in eps]
    spikes = {s: store.session_spikes(s) for s in {e["session"] for e in episodes}}
    mods = [get_modality(m) for m in modalities]
    items = [(v, e) for v in range(len(mods)) for e in episodes]
    flags_all = np.array([[mods[v].vision, mods[v].proprio, mods[v].neural] for v, _ in items], np.float32)
    # one static token budget for every batch: the busiest window of these episodes
    from brainvla_jax.data import windows as _w

    maxwin = 0
    for e in episodes:
        sp = spikes[e["session"]]
        te = sp.bin_end[int(e["start_bin"]):int(e["stop_bin"])]
        maxwin = max(maxwin, _w.max_window_spikes(sp.spike_times, te))
    max_spikes = rollout.bucket(maxwin, 64)
    spec = rollout.RolloutSpec(env=env, n_units=store.n_units, max_spikes=max_spikes)
    run = rollout.make_policy_rollout(spec, encode)  # one compile for every batch of the same shapes
    outs = []
    n_batches = (len(items) + batch_size - 1) // batch_size
    for bi in range(n_batches):
        chunk_items = items[bi * batch_size:(bi + 1) * batch_size]
        batch, _ = rollout.pack_episodes([e for _, e in chunk_items], spikes, env.make_init,
                                         flags=flags_all[bi * batch_size:(bi + 1) * batch_size],
                                         max_spikes=max_spikes)
        batch, n_real = rollout.pad_batch(batch, batch_size if n_batches > 1 else 1)
        o = run(policy, enc_params, env.params, rollout.shard_batch(batch, None), progress=progress)
        outs.append(jax_tree_numpy(o, n_real))
    L = max(o["action"].shape[1] for o in outs)
    pad = lambda x: np.pad(x, [(0, 0), (0, L - x.shape[1])] + [(0, 0)] * (x.ndim - 2),
                           constant_values=np.nan if x.dtype.kind == "f" else 0)
    merged = {"action": np.concatenate([pad(o["action"]) for o in outs]),
              "bad": np.concatenate([pad(o["bad"]) for o in outs]),
              "meas": {k: np.concatenate([pad(o["meas"][k]) for o in outs]) for k in outs[0]["meas"]}}
    res = {}
    for v, m in enumerate(mods):
        sel = np.array([i for i, (vv, _) in enumerate(items) if vv == v])
        res[m.name] = (episodes, {"action": merged["action"][sel], "bad": merged["bad"][sel],
                                  "meas": rollout_meas(store.dataset, {k: x[sel] for k, x in merged["meas"].items()})})
    return res


def jax_tree_numpy(tree, n: int):
    import jax

    return jax.tree.map(lambda x: np.asarray(x)[:n], tree)


def rollout_report(cfg, store_path, policy_dir, encoder_dir, out, split="test", modality="full", videos=2,
                   progress=True, method=None):
    """`brainvla rollout`: causal rollouts on ``split``, scored; tables, plots and videos into ``out``."""
    from brainvla_jax import evaluate
    from brainvla_jax.policy import MODALITIES

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = EpisodeStore(store_path)
    policy = load_trained_policy(policy_dir, store)
    encode = enc_params = None
    if encoder_dir is not None:
        encode, enc_params = load_encoder(encoder_dir, cfg, store)
    mods = list(MODALITIES) if modality == "all" else [modality]
    if encoder_dir is None:
        mods = [m for m in mods if m == "full"] or ["full"]  # oracle: language-conditioned, no neural slot
    eps = limit_episodes(store, store.episode_ids(split), cfg.max_test_episodes)
    t0 = time.time()
    env = StoreEnv.for_store(store, cfg)
    results = causal_rollout(store, eps, policy, encode, enc_params, mods, cfg.rollout_batch, progress, env=env)
    elapsed = time.time() - t0
    label = method or ("BrainVLA" if encoder_dir is not None else "Oracle (language)")
    rows, full = [], {}
    for name, (episodes, o) in results.items():
        r = evaluate.score(store.dataset, episodes, o["action"], o["meas"], o["bad"],
                           method=label if name == "full" else f"{label} [{name}]")
        rows.append(r.row())
        full[name] = r
        evaluate.save_json(r.to_json(), out / f"rollout_{name.replace('+', '_')}.json")
    evaluate.write_table(rows, out, "rollout", title=f"Causal rollouts on {store.dataset} {split} sessions")
    outputs.write_json(out / "timing.json", dict(seconds=elapsed, episodes=len(eps) * len(mods)), "report")
    try:
        plot_report(store, full, results, out)
        if videos:
            save_videos(store, results["full"] if "full" in results else next(iter(results.values())), out, videos,
                        env=env)
    except Exception as exc:  # plots never lose the numbers
        print(f"warning: plotting failed: {exc}")
    store.close()
    return rows


def plot_report(store: EpisodeStore, scored: dict, results: dict, out: Path):
    """Per-dimension R² bars (per variant), per-task SR (D1), and a GT-vs-predicted trajectory plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ("tx", "ty", "tz", "roll", "pinch", "scoop", "thumb") if store.dataset == "h1" else ("index", "mrs")
    fig, ax = plt.subplots(figsize=(7, 3))
    w = 0.8 / max(1, len(scored))
    for i, (v, r) in enumerate(scored.items()):
        ax.bar(np.arange(len(names)) + i * w, r.per_dim_r2, width=w, label=v)
    ax.set_xticks(np.arange(len(names)) + 0.4 - w / 2, names)
    ax.set_ylabel("R²")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend(fontsize=7)
    ax.set_title("per-dimension R² (test sessions)")
    fig.tight_layout()
    outputs.save_figure(fig, out / "per_dimension_r2.png", dpi=120)
    plt.close(fig)
    if store.dataset == "h1":
        fig, ax = plt.subplots(figsize=(7, 3))
        tasks = ("Reach", "Orient", "Shape", "Grasp", "Carry", "Orient2", "Release")
        for i, (v, r) in enumerate(scored.items()):
            ax.bar(np.arange(len(tasks)) + i * w, [r.per_task_sr.get(t, {}).get("pooled", np.nan) for t in tasks],
                   width=w, label=v)
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - w / 2, tasks)
        ax.set_ylabel("SR")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
        ax.set_title("per-task success rate")
        fig.tight_layout()
        outputs.save_figure(fig, out / "task_level_sr.png", dpi=120)
        plt.close(fig)
    episodes, o = results.get("full", next(iter(results.values())))
    e = episodes[0]
    n = int(e["length"])
    gt = np.concatenate([e["pose"][:1], e["pose"][:1] + np.cumsum(e["action"], 0)])[1:]
    pr = e["pose"][:1] + np.cumsum(np.nan_to_num(o["action"][0, :n]), 0)
    fig, axs = plt.subplots(1, len(names), figsize=(2.2 * len(names), 2.2))
    for d, a in enumerate(np.atleast_1d(axs)):
        a.plot(gt[:, d], "k", lw=1, label="GT")
        a.plot(pr[:, d], "C1", lw=1, label="rollout")
        a.set_title(names[d], fontsize=8)
    np.atleast_1d(axs)[0].legend(fontsize=6)
    fig.tight_layout()
    outputs.save_figure(fig, out / "trajectory_example.png", dpi=110)
    plt.close(fig)


def save_videos(store: EpisodeStore, result, out: Path, n: int = 2, stride: int = 8, env=None):
    """GIF + frame strip of the first ``n`` rolled-out episodes, re-simulated from the predicted actions
    (the env is deterministic, so this reproduces the rollout's states exactly) and rendered."""
    from brainvla_jax.data import episodes as E
    from brainvla_jax.data.samples import FrameRenderer

    env = env or StoreEnv.for_store(store)
    frames = FrameRenderer(env, crop=True)
    episodes, o = result
    paths = []
    for i in range(min(n, len(episodes))):
        e = episodes[i]
        L = int(e["length"])
        acts = np.nan_to_num(o["action"][i, :L]).astype(np.float32)
        rep = E.gt_replay(env.params[0], env.make_init(e), acts)
        idx = np.arange(0, L, stride)
        imgs = np.asarray(frames(rep["qpos"][idx], rep["mocap_pos"][idx]))
        gif = out / f"rollout_{e['session']}_trial{int(e['trial'])}.gif"
        outputs.write_image(gif, list(imgs), "video", duration=0.16)
        strip = np.concatenate(list(imgs[:: max(1, len(imgs) // 8)][:8]), axis=1)
        outputs.write_image(gif.with_suffix(".png"), strip)
        paths += [gif, gif.with_suffix(".png")]
    return paths


def render_episode(store_path, session, episode, out, camera="front"):
    """`brainvla render`: GT replay of one episode as a GIF/MP4 plus a frame strip PNG."""
    from brainvla_jax.data.samples import FrameRenderer

    store = EpisodeStore(store_path)
    eps = store.episode_ids(session=session) if session else np.arange(len(store))
    if len(eps) == 0:
        raise ValueError(f"no episodes for session {session!r}; sessions in the store: {', '.join(store.sessions)}")
    if not 0 <= episode < len(eps):
        raise ValueError(f"episode {episode} out of range: session has {len(eps)} episodes")
    e = store.episode(int(eps[episode]))
    env = StoreEnv(store.dataset, pose_map=store.pose_map, camera=camera)
    imgs = np.asarray(FrameRenderer(env, crop=True)(e["qpos"][::2], e["mocap_pos"][::2]))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".mp4":
        try:
            outputs.write_image(out, list(imgs), "video", fps=25)
        except ValueError:
            raise
        except Exception as exc:
            raise ValueError(f"could not write {out} ({exc}); install imageio-ffmpeg or use a .gif path") from exc
    else:
        outputs.write_image(out, list(imgs), "video", duration=0.08)
    strip = np.concatenate(list(imgs[:: max(1, len(imgs) // 8)][:8]), axis=1)
    png = out.with_suffix(".png")
    outputs.write_image(png, strip)
    store.close()
    return [out, png]


def export_frames(store_path, out_dir, max_frames=64):
    """`brainvla build --export-frames`: PNG frames per episode (for inspection or RLDS-style export).

    Each frame is written atomically (outputs.write_image) under one lock on ``out_dir``, so a second export
    into the same folder fails at once and a kill or full disk never leaves a half-written PNG."""
    from brainvla_jax.data.samples import FrameRenderer

    out_dir = Path(out_dir)
    store = EpisodeStore(store_path)
    n = 0
    with outputs.exclusive(out_dir, "frame export"):
        fr = FrameRenderer(StoreEnv.for_store(store), crop=True)
        for k in range(len(store)):
            e = store.episode(k)
            idx = np.linspace(0, int(e["length"]) - 1, min(max_frames, int(e["length"]))).astype(int)
            imgs = np.asarray(fr(e["qpos"][idx], e["mocap_pos"][idx]))
            d = out_dir / e["session"] / f"episode_{k:05d}"
            for j, im in zip(idx, imgs):
                outputs.write_image(d / f"bin_{j:05d}.png", im, "frame", lock=False)
                n += 1
    store.close()
    return n


# ------------------------------------------------------------------------------------------------------------
# quickstart: the embedded default end to end

def quickstart(out, preset: str = "tiny", datasets=("h1", "m2"), progress: bool = True, seed: int = 0,
               baselines=("wiener", "lstm", "poyo")) -> list[dict]:
    """synth → build → train-policy (stage B) → train-encoder (stage C) → rollout on held-out → report,
    plus the Table 1 baselines (default Wiener filter, LSTM, POYO; ``baselines="all"`` adds CycleGAN+WF,
    NDT2-style, NoMAD-inspired, SPINT, NDT3-style) on the same test sessions.

    preset "tiny" runs the pipeline presets tiny-d1 / tiny-d2 on the simulator's tiny tree; "debug" is the
    seconds-scale version the tests run. Writes ``table1.md/.csv``, ``report.json`` and per-stage folders.
    """
    from brainvla_jax import evaluate
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data import synthetic

    if preset not in ("tiny", "debug"):
        raise ValueError(f"quickstart preset must be 'tiny' or 'debug', got {preset!r} (paper-scale runs use "
                         "the individual commands with --preset paper-d1/paper-d2 and real data)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.time()
    timings: dict[str, float] = {}

    def tick(name, t0):
        timings[name] = round(time.time() - t0, 1)
        if progress:
            print(f"[quickstart] {name}: {timings[name]:.1f} s", flush=True)

    t0 = time.time()
    synth_preset = "debug" if preset == "debug" else "tiny"
    data = out / "data"
    if not (data / "brainvla_synthetic.json").exists():
        synthetic.write_synthetic(data, preset=synth_preset, datasets=tuple(datasets), seed=seed, progress=progress)
    tick("synth", t0)
    rows = []
    for ds in datasets:
        name = {"h1": "tiny-d1", "m2": "tiny-d2"}[ds] if preset == "tiny" else {"h1": "debug", "m2": "debug-d2"}[ds]
        cfg = get_pipeline(name)
        d = out / ds
        t0 = time.time()
        store = d / "episodes.h5"
        import warnings

        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*sessions not found.*")  # tiny trees hold a subset
            build_store(data, ds, store, progress=progress)
        tick(f"{ds} build", t0)
        t0 = time.time()
        rows += run_baselines(cfg, store, d / "baselines", which=baselines, progress=progress)
        tick(f"{ds} baselines", t0)
        t0 = time.time()
        train_policy(cfg, store, d / "policy", progress=progress)
        tick(f"{ds} stage B", t0)
        t0 = time.time()
        stage_c(cfg, store, d / "encoder", d / "policy", objective="both", progress=progress)
        tick(f"{ds} stage C", t0)
        t0 = time.time()
        rows += rollout_report(cfg, store, d / "policy", d / "encoder", d / "rollout", split="test",
                               modality="full", videos=1, progress=progress)
        tick(f"{ds} causal rollout", t0)
    timings["total"] = round(time.time() - t_all, 1)
    for r in rows:
        r["dataset"] = {"h1": "D1", "m2": "D2"}.get(r["dataset"], r["dataset"])
    md, csv = evaluate.write_table(rows, out, "table1", title="Table 1 on the embedded default (synthetic FALCON, tiny VLA)")
    evaluate.save_json(dict(rows=rows, timings=timings, preset=preset), out / "report.json")
    plot_table1(rows, out / "table1.png")
    print(md.read_text())
    print(f"[quickstart] total {timings['total']:.0f} s; outputs in {out}")
    return rows


def plot_table1(rows: list[dict], path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dsets = sorted({r["dataset"] for r in rows})
    fig, axs = plt.subplots(1, 2 * len(dsets), figsize=(4.5 * len(dsets) * 2, 3))
    axs = np.atleast_1d(axs)
    for i, ds in enumerate(dsets):
        rr = [r for r in rows if r["dataset"] == ds]
        for j, (key, lab) in enumerate((("r2", "R²"), ("sr", "SR"))):
            ax = axs[2 * i + j]
            ax.bar(range(len(rr)), [r[f"{key}_mean"] for r in rr], yerr=[r[f"{key}_std"] for r in rr], capsize=3)
            ax.set_xticks(range(len(rr)), [r["method"].replace(" ", "\n") for r in rr], fontsize=7)
            ax.set_title(f"{ds} {lab}")
            ax.axhline(0, color="k", lw=0.5)
    fig.tight_layout()
    outputs.save_figure(fig, path, dpi=120)
    plt.close(fig)
