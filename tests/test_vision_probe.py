"""Stage B's vision probe (ours, tiny presets; docs/method.md "The tiny policies ignored their frames"): a linear
read-out of the patch tokens regresses the scene state beside the action loss. Its gradient reaches the ViT, it
makes the patch tokens carry where things are, it resumes exactly, and the store batches carry the state."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from vla_bridge.config import get_config
from vla_bridge.oft import build_policy, stage_b_batch
from vla_bridge.prismatic import preprocess_images
from vla_bridge.tokenizer import build_tiny_tokenizer
from vla_bridge.train import StageBConfig, VisionProbe, prepare_for_stage_b, stage_b_loss, train_stage_b

pytestmark = pytest.mark.timeout(600)
torch.set_num_threads(1)
STATS = {"action": {"q01": [-1.0, -1.0], "q99": [1.0, 1.0]}, "proprio": {"q01": [-1.0, -1.0], "q99": [1.0, 1.0]}}
SIZE = 56


@pytest.fixture(scope="module")
def tok():
    return build_tiny_tokenizer()


def _square_batch(g: np.random.Generator, b: int):
    """Grey frames with one white 10-px square at a random place; state = the square's centre (z-scored:
    uniform on [-1, 1] has std 0.58); the action is the state (what a policy must read from the frame)."""
    images = np.full((b, SIZE, SIZE, 3), 90, np.uint8)
    xy = g.uniform(-1, 1, (b, 2)).astype(np.float32)
    for i, (x, y) in enumerate(xy):
        cx, cy = int((x + 1) / 2 * (SIZE - 12)) + 1, int((y + 1) / 2 * (SIZE - 12)) + 1
        images[i, cy:cy + 10, cx:cx + 10] = 255
    return dict(images=images, proprio=np.zeros((b, 2), np.float32),
                actions=np.repeat(xy[:, None], 8, 1) * 0.8, instructions=["flex the index finger"] * b,
                state=xy / 0.58)


def _tensors(b, cfg):
    return (torch.as_tensor(b["images"]), torch.zeros(len(b["images"]), 2), torch.as_tensor(b["actions"]),
            b["instructions"], torch.as_tensor(b["state"]))


def test_probe_loss_adds_its_weighted_term_and_reaches_the_vision_backbone(tok):
    """loss = action + w·probe; the probe's term alone has a gradient on the ViT's patch embedding (planting
    a probe on detached patch tokens makes it zero), and a wrongly shaped state is refused."""
    cfg = get_config("tiny-d2", image_size=SIZE)
    m = prepare_for_stage_b(build_policy(cfg, seed=0), full_backbone=True)
    probe = VisionProbe(cfg.n_patches * cfg.n_images, cfg.hidden_size, 2)
    im, pn, an, instr, st = _tensors(_square_batch(np.random.default_rng(0), 4), cfg)
    kw = dict(augment=False, autocast=False, loss="mse")
    parts = {}
    total = stage_b_loss(m, tok, im, pn, an, instr, probe=probe, state=st, probe_weight=0.5, parts=parts, **kw)
    assert float(total) == pytest.approx(parts["action"] + 0.5 * parts["probe"], rel=1e-5)
    act_only = stage_b_loss(m, tok, im, pn, an, instr, **kw)
    assert float(act_only) == pytest.approx(parts["action"], rel=1e-5)
    m.zero_grad()
    (total - stage_b_loss(m, tok, im, pn, an, instr, **kw)).backward()  # the probe's term only
    conv = [p for n, p in m.named_parameters() if "patch_embed" in n and p.grad is not None]
    assert conv and max(float(p.grad.abs().max()) for p in conv) > 0
    with pytest.raises(ValueError, match="vision probe: expected batch state"):
        stage_b_loss(m, tok, im, pn, an, instr, probe=probe, state=st[:, :1], probe_weight=1.0, **kw)


def test_probe_makes_the_patch_tokens_carry_where_the_square_is(tok):
    """Trained with the probe for 150 steps, the patch tokens of *held-out* frames give the square's position to
    the probe (MSE on the z-scored state well below the 1.0 of predicting the mean); with a probe weight of 0 the
    probe learns nothing (its MSE stays near 1). (The action head starts to read the frames later, after a
    plateau of ~300 steps with or without the probe; docs/method.md.)"""
    cfg = get_config("tiny-d2", image_size=SIZE)
    held = _square_batch(np.random.default_rng(99), 64)

    def run(weight: float):
        g = np.random.default_rng(1)
        torch.manual_seed(0)
        m = prepare_for_stage_b(build_policy(cfg, seed=0), full_backbone=True)
        probe = VisionProbe(cfg.n_patches * cfg.n_images, cfg.hidden_size, 2)
        opt = torch.optim.AdamW(list(m.parameters()) + list(probe.parameters()), lr=1e-3)
        m.train()
        for _ in range(150):
            im, pn, an, instr, st = _tensors(_square_batch(g, 16), cfg)
            loss = stage_b_loss(m, tok, im, pn, an, instr, augment=False, autocast=False, loss="mse", probe=probe,
                                state=st, probe_weight=weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
        m.eval()
        im, pn, an, instr, st = _tensors(held, cfg)
        with torch.no_grad():
            _, patches = m(preprocess_images(im, SIZE), stage_b_batch(tok, instr, cfg), pn, None, return_vision=True)
            return float(((probe(patches) - st) ** 2).mean())

    trained, untrained = run(1.0), run(0.0)
    assert trained < 0.35 and untrained > 0.7, (trained, untrained)


def _store_like_batch(step: int):
    g = np.random.default_rng(0)
    b = _square_batch(g, 2)
    return {**b, "proprio": g.uniform(-1, 1, (2, 2)).astype(np.float32)}


def test_stage_b_with_a_probe_resumes_exactly_and_refuses_batches_without_state(tmp_path, tok):
    """3 steps then a resume to 6 equal 6 straight steps only if the probe (and its optimizer state) is restored
    from trainer_state.pt: a fresh probe after the resume sends different gradients into the backbone."""
    cfg = StageBConfig(steps=6, batch_size=2, save_every=3, log_every=1, lr=1e-3, full_backbone=True,
                       augment=False, bf16=False, loss="mse", vision_probe=1.0)
    mk = lambda: build_policy(get_config("tiny-d2", image_size=SIZE), seed=5)  # noqa: E731
    m_a = mk()
    train_stage_b(m_a, tok, _store_like_batch, STATS, tmp_path / "a", cfg, progress=False)
    st = torch.load(tmp_path / "a" / "checkpoint-000006" / "trainer_state.pt", weights_only=True)
    assert set(st["vision_probe"]) == {"linear.weight", "linear.bias"}
    m_b = mk()
    train_stage_b(m_b, tok, _store_like_batch, STATS, tmp_path / "b", dataclasses.replace(cfg, steps=3),
                  progress=False)
    m_c = mk()
    res = train_stage_b(m_c, tok, _store_like_batch, STATS, tmp_path / "b", cfg, resume=True, progress=False)
    assert [s for s, _ in res["history"]] == [4, 5, 6]
    a, c = dict(m_a.named_parameters()), dict(m_c.named_parameters())
    for n in a:
        torch.testing.assert_close(c[n], a[n], rtol=0, atol=0, msg=n)
    no_state = lambda s: {k: v for k, v in _store_like_batch(s).items() if k != "state"}  # noqa: E731
    with pytest.raises(ValueError, match="needs batch\\['state'\\]"):
        train_stage_b(mk(), tok, no_state, STATS, tmp_path / "c", cfg, progress=False)
    with pytest.raises(ValueError, match="vision_probe must be a finite weight"):
        StageBConfig(vision_probe=-1.0)


def test_store_batches_carry_the_z_scored_scene_state(debug_stores):
    """stage_b_batches(with_state=True): state = [mocap positions, joints] of the same samples, z-scored with
    the training split's statistics, in the pooled and the per-step paths; without it, no state."""
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import policy as ps

    for ds, nq in (("h1", 7), ("m2", 2)):
        with EpisodeStore(debug_stores[ds]) as s:
            cfg = get_pipeline("debug" if ds == "h1" else "debug-d2")
            mean, sd = ps.scene_state_norm(s)
            assert mean.shape == sd.shape == (6 + nq,) and np.all(sd > 0)
            pooled = ps.stage_b_batches(s, 4, cfg=dataclasses.replace(cfg, stage_b_pool=64), with_state=True)
            per_step = ps.stage_b_batches(s, 4, cfg=cfg, with_state=True)
            for b in (pooled(0), pooled(1), per_step(0)):
                assert b["state"].shape == (4, 6 + nq) and b["state"].dtype == np.float32
                assert np.all(np.isfinite(b["state"]))
            # the per-step batch's state is scene_state of its own samples
            from brainvla_jax.data.samples import StoreSampler

            raw = StoreSampler(s, "train", 4).batch(0, with_tokens=False, names=("qpos", "mocap_pos"))
            np.testing.assert_allclose(per_step(0)["state"], ps.scene_state(raw, (mean, sd)), rtol=1e-6)
            assert "state" not in ps.stage_b_batches(s, 4, cfg=cfg)(0)
            big = ps.stage_b_batches(s, 256, cfg=dataclasses.replace(cfg, stage_b_pool=4096), with_state=True)
            x = np.concatenate([big(k)["state"] for k in range(8)])
            assert np.abs(x.mean(0)).max() < 0.5 and 0.3 < np.median(x.std(0)) < 2.0


def test_presets_use_the_probe_only_at_tiny_scale():
    """The paper presets keep the paper's recipe (pretrained vision, no probe); tiny and small train with it."""
    from brainvla_jax.config import get_pipeline

    for ds in ("d1", "d2"):
        assert get_pipeline(f"paper-{ds}").stage_b_vision_probe == 0.0
        assert get_pipeline(f"tiny-{ds}").stage_b_vision_probe > 0
        assert get_pipeline(f"small-{ds}").stage_b_vision_probe > 0
