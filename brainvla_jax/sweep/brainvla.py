"""A registered per-cell runner for BrainVLA in a sweep (:func:`brainvla_jax.sweep.run.register_runner`):
stage B (LoRA) and stage C (objective "both") trained on the cell's ``fraction`` of the training episodes with
the cell's resolved config, then scored by causal closed-loop rollouts on the test sessions.

The cell's ``seed`` does not reach stage B/C: their public signatures fix the initialisation and data-order
seeds (``stages.policy.train_policy``, ``stages.encoder.stage_c``), so cells differing only in seed would be
replicates; callers should sweep BrainVLA over one seed (``experiments/data_efficiency.py`` does).
"""

from __future__ import annotations

from pathlib import Path

VARIANT = "brainvla"


def make_runner(base=None, progress: bool = False):
    """``runner(cell, store_path, cell_dir) -> [{"session", "r2", "sr", "n_bins"}]`` (one test session a row).
    ``base``: local OpenVLA-7B directory (paper presets); the cell's folder keeps the trained stages."""

    def runner(cell, store_path, cell_dir) -> list[dict]:
        from brainvla_jax import datasets
        from brainvla_jax.data.episodes import EpisodeStore
        from brainvla_jax.stages import build, encoder, policy, rollout

        cfg, d = cell.config, Path(cell_dir)
        pol, enc = d / "policy", d / "encoder"
        if not (pol / "final").exists():
            policy.train_policy(cfg, store_path, pol, base=base, fraction=cell.fraction, progress=progress,
                                resume=any(pol.glob("checkpoint-*")))
        if not (enc / "encoder.json").exists():
            encoder.stage_c(cfg, store_path, enc, pol, objective="both", fraction=cell.fraction, progress=progress,
                            resume=(enc / "ckpt").exists())
        store = EpisodeStore(store_path)
        try:
            p, encode, params = rollout.load_models(cfg, store, pol, enc)
            eps = build.limit_episodes(store, store.episode_ids("test"), cfg.max_test_episodes)
            raw = rollout.causal_rollout(store, eps, p, encode, params, ["full"], cfg.rollout_batch, progress,
                                         env=datasets.store_env(store, cfg))
            res = rollout.score_rollouts(store.dataset, raw, "BrainVLA")["full"]
        finally:
            store.close()
        return [dict(session=s, r2=v["r2"], sr=v["sr"], n_bins=v["n_bins"]) for s, v in sorted(res.per_session.items())]

    return runner
