"""BrainVLA as a sweep variant (:func:`brainvla_jax.sweep.run.register_runner`): stage B (LoRA) and stage C
(objective "both") trained on the cell's training episodes, scored by causal closed-loop rollouts on the sweep's
test episodes (``trainers.test_episodes``: the same for every cell of the store and preset).

The cell's ``fraction`` and, with ``Sweep(subset="seeded")``, its ``subset_seed`` reach both stages
(``stages.policy.train_policy(fraction=, fraction_seed=)``, ``stages.encoder.stage_c(...)``; their run
fingerprints record both). The cell's seed reaches nothing else: stage B/C fix their initialisation and data
order, so the trained models are keyed by (config, fraction, subset) and shared by the cells that agree on
them (at fraction 1 every seed's cell reads one model: its rows are the same test sessions scored once).

Layout: ``models_dir/<key digest>/{policy,encoder,rollout.json}`` (default: the sweep's cell folder).
"""

from __future__ import annotations

from pathlib import Path

VARIANT = "brainvla"


def model_key(cell) -> dict:
    """What the cell's trained stages depend on: its key without the seed (the subset seed stays)."""
    return {k: v for k, v in cell.key.items() if k != "seed"}


def make_runner(base=None, progress: bool = False, models_dir=None):
    """``runner(cell, store_path, cell_dir) -> [{"session", "r2", "sr", "n_bins"}]`` (one test session a row).
    ``base``: local OpenVLA-7B directory (paper presets)."""

    def runner(cell, store_path, cell_dir) -> list[dict]:
        import json

        from brainvla_jax import evaluate
        from brainvla_jax.train import rundir

        d = Path(cell_dir) if models_dir is None else Path(models_dir) / rundir.digest(model_key(cell))[:16]
        done = d / "rollout.json"
        if done.exists():
            rec = json.loads(done.read_text())
            if rec.get("key") == json.loads(json.dumps(model_key(cell))):
                return rec["rows"]
        rows = train_and_score(cell, store_path, d, base, progress)
        evaluate.save_json({"key": model_key(cell), "rows": rows}, done)
        return rows

    return runner


def train_and_score(cell, store_path, d: Path, base=None, progress: bool = False) -> list[dict]:
    """Stage B + stage C on the cell's episodes in ``d/policy``, ``d/encoder`` (resumed when there), then the
    causal rollouts of the test episodes: one row per test session."""
    from brainvla_jax import datasets
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import encoder, policy, rollout
    from brainvla_jax.sweep.trainers import test_episodes

    cfg, pol, enc = cell.config, d / "policy", d / "encoder"
    frac = dict(fraction=cell.fraction, fraction_seed=cell.subset_seed)
    if not (pol / "final").exists():
        policy.train_policy(cfg, store_path, pol, base=base, progress=progress, resume=any(pol.glob("checkpoint-*")),
                            **frac)
    if not (enc / "encoder.json").exists():
        encoder.stage_c(cfg, store_path, enc, pol, objective="both", progress=progress, resume=(enc / "ckpt").exists(),
                        **frac)
    store = EpisodeStore(store_path)
    try:
        p, encode, params = rollout.load_models(cfg, store, pol, enc)
        raw = rollout.causal_rollout(store, test_episodes(store, cfg), p, encode, params, ["full"], cfg.rollout_batch,
                                     progress, env=datasets.store_env(store, cfg), spike_norm_s=cfg.spike_norm_s)
        res = rollout.score_rollouts(store.dataset, raw, "BrainVLA")["full"]
    finally:
        store.close()
    return [dict(session=s, r2=float(v["r2"]), sr=float(v["sr"]), n_bins=int(v["n_bins"]))
            for s, v in sorted(res.per_session.items())]
