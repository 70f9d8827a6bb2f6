"""``PipelineConfig.frames`` (issue 14, the component ablation's "w/o vision": white images in training and in
rollouts): with ``frames="white"`` every image that reaches the policy — stage B's training batches, the images
stage C's step feeds the frozen policy, the observations of a causal rollout — is constant white (uint8 255);
with the default ``"rendered"`` they are the rendered scene. The images are captured where they enter the
policy (spies on the torch steps, a recording policy in the rollout), not where they are made.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from brainvla_jax import datasets
from brainvla_jax.config import get_pipeline


class _Stop(Exception):
    pass


class _RecordingPolicy:
    """A host-called policy (the ``Policy`` protocol) that keeps every image it is shown and returns zeros."""

    chunk, action_dim = 8, 2

    def __init__(self):
        self.images = []

    def infer(self, obs):
        self.images.append(np.asarray(obs.image))
        return np.zeros((obs.image.shape[0], self.chunk, self.action_dim), np.float32)


def _cfg(frames: str):
    return dataclasses.replace(get_pipeline("debug-d2"), frames=frames)


def _is_white(img) -> bool:
    img = np.asarray(img)
    return img.dtype == np.uint8 and img.ndim == 4 and bool((img == 255).all())


def _is_rendered(img) -> bool:
    img = np.asarray(img)
    return img.dtype == np.uint8 and img.ndim == 4 and not (img == 255).all() and float(img.std()) > 1.0


def _rollout_images(store, cfg) -> np.ndarray:
    from brainvla_jax.stages import rollout as rollout_stage

    pol = _RecordingPolicy()
    eps = store.episode_ids("test")[:1]
    rollout_stage.causal_rollout(store, eps, pol, modalities=["full"], batch_size=1, progress=False,
                                 env=datasets.store_env(store, cfg))
    assert len(pol.images) > 1  # one image per query
    return np.concatenate(pol.images)


def _stage_c_images(monkeypatch, store_path, policy_dir, out, cfg) -> np.ndarray:
    """The images stage C's first step hands the frozen torch policy (captured inside ``stage_c``)."""
    import vla_bridge.train as vt

    from brainvla_jax.stages import encoder as encoder_stage

    got = {}

    def spy(*args, **kw):
        def step(params, opt_state, batch):
            got["images"] = np.asarray(batch["images"])
            raise _Stop

        return step

    monkeypatch.setattr(vt, "make_stage_c_step", spy)
    with pytest.raises(_Stop):
        encoder_stage.stage_c(cfg, store_path, out, policy_dir, objective="both", steps=1, progress=False)
    return got["images"]


def _stage_b_images(monkeypatch, store_path, out, cfg) -> np.ndarray:
    """The images of stage B's first training batch, as ``train_policy`` hands its batches to the trainer."""
    import vla_bridge.train as vt

    from brainvla_jax.stages import policy as policy_stage

    got = {}

    def spy(model, tok, batch_fn, *args, **kw):
        got["images"] = np.asarray(batch_fn(0)["images"])
        raise _Stop

    monkeypatch.setattr(vt, "train_stage_b", spy)
    with pytest.raises(_Stop):
        policy_stage.train_policy(cfg, store_path, out, steps=1, progress=False)
    return got["images"]


def test_white_frames_reach_the_policy_in_training_and_in_rollouts(debug_stores, debug_policy_m2, tmp_path,
                                                                   monkeypatch):
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import policy as policy_stage

    white = _cfg("white")
    assert _is_white(_stage_b_images(monkeypatch, debug_stores["m2"], tmp_path / "b", white))
    # stage B's pre-rendered frame pool (the tiny presets) is white too
    store = EpisodeStore(debug_stores["m2"])
    try:
        pooled = policy_stage.stage_b_batches(store, 4, cfg=dataclasses.replace(white, stage_b_pool=8))(0)
        assert _is_white(pooled["images"])
        assert _is_white(_stage_c_images(monkeypatch, debug_stores["m2"], debug_policy_m2, tmp_path / "c", white))
        assert _is_white(_rollout_images(store, white))
    finally:
        store.close()


def test_rendered_frames_reach_the_policy_by_default(debug_stores):
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import policy as policy_stage

    rendered = _cfg("rendered")
    assert get_pipeline("debug-d2").frames == "rendered"
    store = EpisodeStore(debug_stores["m2"])
    try:
        assert _is_rendered(policy_stage.stage_b_batches(store, 4, cfg=rendered)(0)["images"])
        # (stage C's rendered frames: tests/test_stage_c.py::test_stage_c_feeds_the_policy_rendered_frames_by_default)
        assert _is_rendered(_rollout_images(store, rendered))
    finally:
        store.close()


def test_frames_mode_is_validated_and_in_the_run_fingerprint():
    from brainvla_jax import envs
    from brainvla_jax.train import rundir

    with pytest.raises(ValueError, match="frames must be 'rendered' or 'white'"):
        _cfg("black")
    with pytest.raises(ValueError, match="frames must be one of"):
        envs.make_env("d2", frames="grey")
    # stage B and stage C fingerprint the whole config: a white-frame run never resumes a rendered one
    a, b = (rundir.config_without(_cfg(m), "stage_c_steps") for m in ("rendered", "white"))
    assert a["frames"] == "rendered" and b["frames"] == "white"
    assert rundir.digest(rundir.fingerprint("stage_c", config=a)) != rundir.digest(rundir.fingerprint("stage_c", config=b))


def test_d1_training_frames_show_the_hand_and_differ_between_samples(debug_stores):
    """D1's rendered frames carry state: the hand (every geom) lies inside the policy's centre crop in at least
    95 % of the training samples' states, and frames of different states differ. With the old pose map (the
    slides' middle 90 %) the hand was in view in 3 % of the samples and the frames were nearly identical."""
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.data.samples import StoreSampler
    from brainvla_jax.envs import d1_hand
    from brainvla_jax.stages import policy as policy_stage

    store = EpisodeStore(debug_stores["h1"])
    try:
        sampler = StoreSampler(store, "train", 8, seed=0)
        rows = np.linspace(0, len(sampler) - 1, 64).astype(int)
        qpos = sampler.arrays(rows, ("qpos",))["qpos"]
        inside = np.mean([d1_hand.hand_in_front_view(q) < 1.0 for q in qpos])
        assert inside >= 0.95, inside
        images = np.asarray(policy_stage.stage_b_batches(store, 16, cfg=get_pipeline("debug"), crop=True)(0)["images"])
    finally:
        store.close()
    changed = (np.abs(images.astype(int) - images[:1]).max(-1) > 10).sum(axis=(1, 2))  # pixels unlike frame 0
    assert np.median(changed[1:]) >= 50, changed


def test_a_d1_store_built_with_the_old_pose_map_warns_when_its_env_is_made(debug_stores, tmp_path, monkeypatch):
    """Stores built before the front-view box (their frames show no hand) are reused silently by --out caches;
    ``datasets.store_env`` warns about them, once per store, and not about a store built today."""
    import warnings

    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.envs import d1_hand, d1_pose_map
    from brainvla_jax.stages import build

    monkeypatch.setattr(datasets, "_CHECKED_D1", set())  # this session may have made the debug store's env
    old = d1_hand.TARGET_RANGES.copy()
    old[:3] = [[-0.495, 0.495], [-0.315, 0.315], [-0.315, 0.315]]  # the slides' middle 90 %
    with monkeypatch.context() as m:
        m.setattr(d1_pose_map, "TARGET_RANGES", old)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            build.build_store(debug_stores["data"], "h1", tmp_path / "old.h5", progress=False)
    for path, n_warn in ((tmp_path / "old.h5", 1), (debug_stores["h1"], 0)):
        with EpisodeStore(path) as s, warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            datasets.store_env(s)
            datasets.store_env(s)
        hits = [x for x in w if "outside the front camera's view" in str(x.message)]
        assert len(hits) == n_warn, (path, [str(x.message) for x in w])
    assert np.all(d1_hand.TARGET_RANGES[:3] != old[:3])
