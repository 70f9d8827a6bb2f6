"""Causal closed-loop rollouts of the brain-conditioned (or oracle) policy on held-out episodes, their scoring
(:func:`score_rollouts`, shared with the experiments' cached rollouts) and the `brainvla rollout` report.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from brainvla_jax import outputs
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.report import loss_curves, plot_report, save_videos
from brainvla_jax import datasets, envs
from brainvla_jax.stages.build import limit_episodes
from brainvla_jax.stages.encoder import load_encoder
from brainvla_jax.stages.policy import load_trained_policy


def causal_rollout(store: EpisodeStore, eps: np.ndarray, policy, encode=None, enc_params=None,
                   modalities=("full",), batch_size: int = 64, progress: bool = True, env: envs.Env | None = None,
                   spike_norm_s: float = 0.0):
    """Roll out ``policy`` (host-called, e.g. TorchVLAPolicy) on episodes ``eps`` for each modality variant.

    All variants of all episodes run in the same batched passes (episodes are replicated per variant and the
    modality flags ride along in the batch). A policy whose ``empty_holds`` is True (trained on the holds:
    :func:`brainvla_jax.stages.policy.load_trained_policy`) gets the empty instruction there. ``spike_norm_s``:
    the encoder's spike-rate normalisation (``PipelineConfig.spike_norm_s``, as it was trained; only read with an
    encoder). Returns {variant:
    (episodes, rollout output dict)} with numpy arrays trimmed to the real episodes.
    """
    from brainvla_jax import rollout
    from brainvla_jax.policy import get_modality

    env = env or datasets.store_env(store)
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
                                         max_spikes=max_spikes, n_units=store.n_units,
                                         spike_norm_s=spike_norm_s if encode is not None else 0.0,
                                         empty_holds=bool(getattr(policy, "empty_holds", False)))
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
                                  "meas": datasets.get_dataset(store.dataset).store_meas({k: x[sel] for k, x in merged["meas"].items()})})
    return res


def jax_tree_numpy(tree, n: int):
    import jax

    return jax.tree.map(lambda x: np.asarray(x)[:n], tree)


def load_models(cfg, store: EpisodeStore, policy_dir, encoder_dir=None):
    """(frozen stage B policy, encode_fn, encoder params) for :func:`causal_rollout`; no encoder directory: the
    oracle (language-conditioned) policy, ``encode_fn = params = None``."""
    policy = load_trained_policy(policy_dir, store, cfg=cfg)
    encode = enc_params = None
    if encoder_dir is not None:
        encode, enc_params = load_encoder(encoder_dir, cfg, store)
    return policy, encode, enc_params


def score_rollouts(dataset: str, results: dict, label: str) -> dict:
    """Score :func:`causal_rollout`'s ``{variant: (episodes, out)}`` with the paper's metrics
    (:func:`brainvla_jax.evaluate.score`): ``{variant: EvalResult}``, in the same order. The "full" variant is
    named ``label``, the modality ablations ``"label [variant]"``. ``out["bad"]`` absent (an open-loop replay):
    the non-finite actions are the bad ones."""
    from brainvla_jax import evaluate

    return {name: evaluate.score(dataset, episodes, o["action"], o.get("meas"), o.get("bad"),
                                 method=label if name == "full" else f"{label} [{name}]")
            for name, (episodes, o) in results.items()}


def safe_name(variant: str) -> str:
    """A modality variant as a file name part ("neural+vision" -> "neural_vision")."""
    return variant.replace("+", "_")


def rollout_report(cfg, store_path, policy_dir, encoder_dir, out, split="test", modality="full", videos=2,
                   progress=True, method=None):
    """`brainvla rollout`: causal rollouts on ``split``, scored; tables, plots and videos into ``out``."""
    from brainvla_jax import evaluate
    from brainvla_jax.policy import MODALITIES

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = EpisodeStore(store_path)
    policy, encode, enc_params = load_models(cfg, store, policy_dir, encoder_dir)
    mods = list(MODALITIES) if modality == "all" else [modality]
    if encoder_dir is None:
        mods = [m for m in mods if m == "full"] or ["full"]  # oracle: language-conditioned, no neural slot
    eps = limit_episodes(store, store.episode_ids(split), cfg.max_test_episodes)
    t0 = time.time()
    env = datasets.store_env(store, cfg)
    results = causal_rollout(store, eps, policy, encode, enc_params, mods, cfg.rollout_batch, progress, env=env,
                             spike_norm_s=cfg.spike_norm_s)
    elapsed = time.time() - t0
    label = method or ("BrainVLA" if encoder_dir is not None else "Oracle (language)")
    full = score_rollouts(store.dataset, results, label)
    rows = [r.row() for r in full.values()]
    for name, r in full.items():
        evaluate.save_json(r.to_json(), out / f"rollout_{safe_name(name)}.json")
    evaluate.write_table(rows, out, "rollout", title=f"Causal rollouts on {store.dataset} {split} sessions")
    evaluate.write_task_table(full, out)
    outputs.write_json(out / "timing.json", dict(seconds=elapsed, episodes=len(eps) * len(mods)), "report")
    try:
        plot_report(store, full, results, out)
        loss_curves({"stage B": policy_dir, **({"stage C": encoder_dir} if encoder_dir is not None else {})},
                    out / "loss_curves.png", title=f"training curves ({store.dataset})")
        if videos:
            save_videos(store, results["full"] if "full" in results else next(iter(results.values())), out, videos,
                        env=env)
    except Exception as exc:  # plots never lose the numbers
        print(f"warning: plotting failed: {exc}")
    store.close()
    return rows
