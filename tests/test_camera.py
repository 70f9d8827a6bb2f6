"""``PipelineConfig.camera`` (issue 11, session 16; ours): D1's CPU presets render the ``workspace`` camera — the
paper's front camera re-aimed at the board's working region, fovy 21 deg instead of 45 — so that at the tiny
presets' 112 px the hand, the item and the target are large enough for the tiny policy to servo to (the front view
at 112 px put the hand-to-item offset of a reach under one 14-px patch). The camera reaches every frame the policy
sees (stage B, stage C, rollouts), a policy is refused frames of another camera than it trained on, and a store
whose hand leaves the camera's view warns. Its pixels against MuJoCo's renderer: tests/test_render.py.
"""

from __future__ import annotations

import dataclasses
import json
import warnings

import jax
import mujoco
import numpy as np
import pytest

from brainvla_jax import datasets, envs
from brainvla_jax.config import get_pipeline
from brainvla_jax.envs import d1_hand
from test_frames import _RecordingPolicy


def _seg(store, camera: str, qpos, mocap, res: int = 96) -> np.ndarray:
    """Segmentation (geom id per pixel) of D1 states seen by ``camera``, with the store's pose map."""
    from brainvla_jax.envs import render, render_params

    env = datasets.store_env(store, camera=camera)
    rp = render_params.scene_render_params("d1", camera, res, res, backend="jax")
    fn = jax.jit(jax.vmap(lambda q, m: render.render_qpos_state(env.params.env, rp, q, m)[1]))
    return np.asarray(fn(np.asarray(qpos, np.float32), np.asarray(mocap, np.float32)))


def _training_states(store, n: int):
    from brainvla_jax.data.samples import StoreSampler

    sampler = StoreSampler(store, "train", 8, seed=0)
    rows = np.linspace(0, len(sampler) - 1, n).astype(int)
    return sampler.arrays(rows, ("qpos", "mocap_pos"))


def test_the_workspace_camera_magnifies_the_hand_and_the_item_and_keeps_the_hand_in_view(debug_stores):
    """Over the debug D1 store's training states: the active item and the hand cover at least 3.5x as many
    pixels in the workspace view as in the front view (the zoom is tan 22.5 / tan 10.5 = 2.2 in length), and the
    hand stays inside the workspace view's crop in at least 95 % of the states (the first reach from the home
    position is what leaves it)."""
    from brainvla_jax.data.episodes import EpisodeStore

    m = d1_hand.mj_model()
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    hand = [gid(n) for n in ("palm", "index")]
    with EpisodeStore(debug_stores["h1"]) as store:
        st = _training_states(store, 24)
        seg = {c: _seg(store, c, st["qpos"], st["mocap_pos"]) for c in ("front", "workspace")}
        many = _training_states(store, 200)["qpos"]
    item = {c: (s == gid("item")).sum((1, 2)) for c, s in seg.items()}
    palm = {c: np.isin(s, hand).sum((1, 2)) for c, s in seg.items()}
    assert np.median(item["front"]) > 0 and np.median(palm["front"]) > 0  # both in the front view too
    assert np.median(item["workspace"]) >= 3.5 * np.median(item["front"]), item
    assert np.median(palm["workspace"]) >= 3.5 * np.median(palm["front"]), palm
    inside = np.mean([d1_hand.hand_in_front_view(q, camera="workspace") < 1.0 for q in many])
    assert inside >= 0.95, inside


def test_the_configured_camera_reaches_stage_b_and_the_rollouts(debug_stores):
    """``cfg.camera`` is what ``datasets.store_env(store, cfg)`` renders: stage B's batches and a rollout's first
    observation are the workspace camera's frames of those states, not the front camera's."""
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.data.samples import StoreSampler
    from brainvla_jax.envs.sim import FrameRenderer
    from brainvla_jax.stages import policy as policy_stage
    from brainvla_jax.stages import rollout as rollout_stage

    cfg = dataclasses.replace(get_pipeline("debug"), camera="workspace")
    assert get_pipeline("debug").camera == "front"

    class Recorder(_RecordingPolicy):  # test_frames' recording policy, with D1's 7 action dimensions
        action_dim = 7

    with EpisodeStore(debug_stores["h1"]) as store:
        ref = {c: FrameRenderer(envs.make_env("d1", pose_map=store.pose_map, camera=c, render_size=cfg.render_size,
                                              obs_size=cfg.obs_size), crop=True) for c in ("front", "workspace")}
        imgs = np.asarray(policy_stage.stage_b_batches(store, 4, cfg=cfg, crop=True, seed=3)(0)["images"])
        # the batch's states: the sampler's own draw (stage_b_batches' sampler, same seed and batch size)
        raw = StoreSampler(store, "train", 4, seed=3).batch(0, with_tokens=False, names=("qpos", "mocap_pos"))
        np.testing.assert_array_equal(imgs, np.asarray(ref["workspace"](raw["qpos"], raw["mocap_pos"])))
        e = store.episode(int(store.episode_ids("test")[0]))
        rec = Recorder()
        rollout_stage.causal_rollout(store, [int(store.episode_ids("test")[0])], rec, modalities=["full"],
                                     batch_size=1, progress=False, env=datasets.store_env(store, cfg))
        first = rec.images[0][0]
        want = {c: np.asarray(r(e["qpos"][:1], e["mocap_pos"][:1]))[0] for c, r in ref.items()}
        front_b = policy_stage.stage_b_batches(store, 4, cfg=get_pipeline("debug"), crop=True, seed=3)(0)["images"]
    assert np.abs(first.astype(int) - want["workspace"].astype(int)).max() <= 1
    assert np.abs(first.astype(int) - want["front"].astype(int)).mean() > 10  # the two views differ
    assert np.abs(imgs.astype(int) - np.asarray(front_b).astype(int)).mean() > 10


def test_a_policy_is_refused_the_frames_of_another_camera(debug_stores, debug_policy_m2, tmp_path):
    """The rollout and stage C read the camera from the policy's record and refuse a config that renders another
    one (the policy would see a scene it never saw, silently); a record without the field means "front"."""
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import encoder as encoder_stage
    from brainvla_jax.stages import policy as policy_stage
    from brainvla_jax.stages import rollout as rollout_stage

    assert policy_stage.trained_camera(debug_policy_m2) == "front"
    assert policy_stage.trained_camera(debug_policy_m2 / "final") == "front"
    assert policy_stage.trained_camera(tmp_path) is None  # no record: nothing to check
    other = dataclasses.replace(get_pipeline("debug-d2"), camera="top")
    with EpisodeStore(debug_stores["m2"]) as store:
        with pytest.raises(ValueError, match="trained on the 'front' camera but the config .* renders 'top'"):
            rollout_stage.load_models(other, store, debug_policy_m2)
        rollout_stage.load_models(get_pipeline("debug-d2"), store, debug_policy_m2)  # its own camera: loads
    with pytest.raises(ValueError, match="trained on the 'front' camera"):
        encoder_stage.train_encoder(other, debug_stores["m2"], tmp_path / "enc", policy_dir=debug_policy_m2,
                                    steps=1, progress=False)
    rec = json.loads((debug_policy_m2 / "record.json").read_text())
    rec["config"]["inputs"]["preset"]["camera"] = "workspace"
    (tmp_path / "record.json").write_text(json.dumps(rec))
    assert policy_stage.trained_camera(tmp_path) == "workspace"
    for bad in ('{"config": {"inputs"', '["not", "a", "record"]'):  # cut short by a kill; another JSON file
        (tmp_path / "record.json").write_text(bad)
        with pytest.raises(ValueError, match="not a readable run record .* camera the policy trained on is unknown"):
            policy_stage.trained_camera(tmp_path)


class _FakeStore:
    """What ``datasets.store_env`` reads of a D1 store: its dataset, pose map, training rows and joint positions."""

    dataset, pose_map = "h1", None

    def __init__(self, qpos, name):
        self.qpos, self.path, self.content_id = np.asarray(qpos, np.float32), name, name

    def training_rows(self, split):
        return np.arange(len(self.qpos))

    def column(self, table, name):
        return self.qpos


def test_a_store_whose_hand_leaves_the_workspace_view_warns(debug_stores, monkeypatch):
    """``datasets.store_env`` warns when more than ``MAX_OUT_OF_VIEW`` of the training frames put the hand outside
    a non-front camera's crop, once per store and camera; the debug store (the synthetic reaches) does not."""
    from brainvla_jax.data.episodes import EpisodeStore

    monkeypatch.setattr(datasets, "_CHECKED_D1", set())
    rng = np.random.default_rng(0)
    tr = d1_hand.TARGET_RANGES
    wide = rng.uniform(tr[:, 0], tr[:, 1], (400, 7))  # slides anywhere in the front-view box
    with EpisodeStore(debug_stores["h1"]) as store:
        real = store.column("bins", "qpos")[np.sort(store.training_rows("train"))]
    for qpos, cam, n_warn in ((wide, "workspace", 1), (wide, "front", 0), (real, "workspace", 0)):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            for _ in range(2):
                datasets.store_env(_FakeStore(qpos, f"{cam}{len(qpos)}"), camera=cam)
        hits = [x for x in w if f"outside the {cam!r} camera's view" in str(x.message)]
        assert len(hits) == n_warn, (cam, len(qpos), [str(x.message) for x in w])


def test_d1_cpu_presets_render_the_workspace_camera_and_the_rest_the_front_one():
    for name in ("tiny-d1", "small-d1"):
        assert get_pipeline(name).camera == "workspace"
    for name in ("debug", "debug-d2", "tiny-d2", "small-d2", "paper-d1", "paper-d2"):
        assert get_pipeline(name).camera == "front", name
    with pytest.raises(ValueError, match="camera 'nope' not found"):
        envs.make_env("d1", camera="nope")
