"""The method learns at tiny scale (issue 11, docs/method.md): the diagnosed failure of the tiny stage-B policy
(zeroed placeholders collapse every chunk step after the first), its fix (learned action queries, whole tiny
backbone trained), and a POYO baseline that beats a constant predictor on held-out synthetic sessions."""

import dataclasses

import numpy as np
import pytest
import torch

from vla_bridge.config import get_config
from vla_bridge.oft import build_policy, stage_b_batch
from vla_bridge.tokenizer import build_tiny_tokenizer
from vla_bridge.train import prepare_for_stage_b, stage_b_loss

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def tok():
    return build_tiny_tokenizer()


def _head_inputs(model, tok, px, pn, instr):
    """Hidden states the action head reads, [B, chunk, A·D]."""
    cfg = model.cfg
    seen = {}
    orig = model.action_head.forward

    def spy(h):
        seen["h"] = h.reshape(h.shape[0], cfg.chunk, -1)
        return orig(h)

    model.action_head.forward = spy
    try:
        model(px, stage_b_batch(tok, instr, cfg), pn, None)
    finally:
        del model.action_head.forward
    return seen["h"]


def _fixed_batch(cfg, b=8, seed=0):
    """One image for every sample (the scene barely changes between bins), distinct proprio and instructions,
    targets that vary along the chunk (a velocity ramp set by the proprio)."""
    g = torch.Generator().manual_seed(seed)
    img = torch.randint(0, 255, (1, cfg.image_size, cfg.image_size, 3), generator=g, dtype=torch.uint8)
    from vla_bridge.prismatic import preprocess_images

    px = preprocess_images(img.repeat(b, 1, 1, 1), cfg.image_size)
    pn = torch.rand(b, cfg.proprio_dim, generator=g) * 2 - 1
    ramp = torch.linspace(0, 1, cfg.chunk)[None, :, None]
    target = (torch.tanh(2 * pn[:, None, :]) * ramp).clamp(-1, 1)  # [B, chunk, A]
    instr = [f"move finger {i} toward the target" for i in range(b)]
    return px, pn, target, instr


@torch.no_grad()
def test_zeroed_placeholders_collapse_the_chunk_steps_of_a_tiny_decoder(tok):
    """With OFT's zeroed placeholders, RMSNorm(0) = 0 gives every placeholder q = k = v = 0 in the first layer:
    the head inputs of chunk steps 1..7 are (nearly) one vector. Learned action queries separate them."""
    spread = {}
    for q in (False, True):
        cfg = get_config("tiny-d2", image_size=112, action_queries=q)
        m = build_policy(cfg, seed=0).eval()
        px, pn, _, instr = _fixed_batch(cfg)
        h = _head_inputs(m, tok, px, pn, instr)[:, 1:]  # chunk steps after the first
        spread[q] = float((h - h.mean(1, keepdim=True)).norm() / h.norm())
    assert spread[False] < 1e-3, spread
    assert spread[True] > 100 * max(spread[False], 1e-6), spread


def test_paper_preset_keeps_zeroed_placeholders():
    assert get_config("paper").action_queries is False and get_config("paper-d2").action_queries is False
    assert get_config("tiny").action_queries is True


def _overfit(cfg, tok, full: bool, steps: int, lr: float = 1e-3):
    torch.manual_seed(0)
    m = build_policy(cfg, seed=0)
    prepare_for_stage_b(m, lora=True, full_backbone=full)
    px, pn, target, instr = _fixed_batch(cfg)
    opt = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=lr, weight_decay=0.01)
    from vla_bridge.oft import stage_b_batch as sb

    prompt = sb(tok, instr, cfg)
    m.train()
    first = None
    for _ in range(steps):
        loss = torch.nn.functional.l1_loss(m(px, prompt, pn, None), target)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    median_l1 = float((target - target.reshape(-1, target.shape[-1]).median(0).values).abs().mean())
    return first, float(loss), median_l1


def test_tiny_stage_b_policy_overfits_a_fixed_batch(tok):
    """The tiny recipe (action queries + whole backbone trained) drives the L1 of one fixed batch of 8 far below
    the per-dimension median (what an L1 model that ignores its inputs converges to)."""
    cfg = get_config("tiny-d2", image_size=56)
    first, last, median_l1 = _overfit(cfg, tok, full=True, steps=150)
    assert last < 0.3 * median_l1, (first, last, median_l1)
    assert last < 0.2 * first, (first, last, median_l1)


def test_stage_b_eval_fn_reports_per_split_metrics(tok):
    from vla_bridge.stages import stage_b_eval_fn

    cfg = get_config("tiny-d2", image_size=56)
    m = build_policy(cfg, seed=0).eval()
    stats = {"action": {"q01": [-1, -1], "q99": [1, 1]}, "proprio": {"q01": [-1, -1], "q99": [1, 1]}}
    rng = np.random.default_rng(0)
    b = dict(images=rng.integers(0, 255, (4, 56, 56, 3), dtype=np.uint8), proprio=rng.uniform(-1, 1, (4, 2)),
             actions=rng.uniform(-1, 1, (4, 8, 2)), instructions=["flex the index finger"] * 4)
    with torch.no_grad():
        out = stage_b_eval_fn(tok, stats, {"train": [b], "val": [b]})(m)
    assert set(out) == {"train_l1", "train_mse", "train_r2", "val_l1", "val_mse", "val_r2", "val_loss"}
    assert out["val_loss"] == out["val_mse"] == pytest.approx(out["train_mse"])
    assert np.isfinite(list(out.values())).all()


def test_stage_b_full_backbone_trains_and_resumes(tmp_path, tok):
    """full_backbone: no adapters, every weight moves; a resumed run restores the backbone it trained."""
    from vla_bridge.checkpoint import load_policy
    from vla_bridge.train import StageBConfig, train_stage_b

    cfg = get_config("tiny-d2", image_size=56)
    stats = {"action": {"q01": [-1, -1], "q99": [1, 1]}, "proprio": {"q01": [-1, -1], "q99": [1, 1]}}
    rng = np.random.default_rng(0)
    batch = dict(images=rng.integers(0, 255, (2, 56, 56, 3), dtype=np.uint8),
                 proprio=rng.uniform(-1, 1, (2, 2)).astype(np.float32),
                 actions=rng.uniform(-1, 1, (2, 8, 2)).astype(np.float32), instructions=["flex", "extend"])
    m = build_policy(cfg, seed=0)
    w0 = m.backbone.language_model.model.layers[0].mlp.up_proj.weight.detach().clone()
    sc = StageBConfig(steps=2, batch_size=2, save_every=1, augment=False, full_backbone=True, bf16=False)
    calls = []

    def ev(model):
        calls.append(1)
        return {"val_loss": 1.0 / len(calls)}

    res = train_stage_b(m, tok, lambda s: batch, stats, tmp_path / "p", sc, progress=False, eval_fn=ev, patience=3)
    assert not m.has_lora and res["best_step"] == 2 and len(res["evals"]) == 2
    assert (tmp_path / "p" / "eval.csv").read_text().count("\n") == 3
    w1 = m.backbone.language_model.model.layers[0].mlp.up_proj.weight.detach()
    assert not torch.equal(w0, w1)
    lp = load_policy(tmp_path / "p" / "checkpoint-000002")
    assert lp.cfg.action_queries and torch.equal(lp.model.action_head.queries, m.action_head.queries)
    assert torch.equal(lp.model.backbone.language_model.model.layers[0].mlp.up_proj.weight, w1)
    m2 = build_policy(cfg, seed=1)
    res2 = train_stage_b(m2, tok, lambda s: batch, stats, tmp_path / "p",
                         dataclasses.replace(sc, steps=3), resume=True, progress=False)
    assert res2["step"] == 3
    with pytest.raises(ValueError, match="pick one"):
        StageBConfig(lora=False, full_backbone=True)


def test_poyo_beats_a_constant_predictor_on_held_out_sessions(debug_stores, tmp_path):
    """POYO (debug encoder, the pipeline's recipe with a step budget) decodes held-out test sessions better
    than the training mean."""
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.stages import baselines as baselines_stage
    from brainvla_jax.stages import build

    # batch 16 (stage_c_batch): at the debug preset's batch 4 the encoder sits on its mean-prediction plateau
    cfg = dataclasses.replace(get_pipeline("debug-d2"), poyo_steps=600, poyo_eval_every=100, baseline_patience=10,
                              stage_c_batch=16)
    store = EpisodeStore(debug_stores["m2"])
    test = build.sessions_of(store, "test")
    pred = baselines_stage._poyo_predict(cfg, store, test, tmp_path / "poyo", progress=False)
    tr = [build.session_arrays(store, s) for s in build.sessions_of(store, "train")]
    mean = np.nanmean(np.concatenate([a["velocity"][a["mask"]] for a in tr]), 0)
    ys, ps = [], []
    for s in test:
        a = build.session_arrays(store, s)
        ys.append(a["velocity"][a["mask"]])
        ps.append(pred[s][a["mask"]])
    y, p = np.concatenate(ys), np.concatenate(ps)
    assert np.isfinite(p).all()
    mse_poyo, mse_const = float(np.mean((p - y) ** 2)), float(np.mean((mean - y) ** 2))
    assert mse_poyo < 0.95 * mse_const, (mse_poyo, mse_const)
    store.close()


def test_tiny_recipe_pipeline_path_at_debug_size(debug_stores, tmp_path):
    """The tiny presets' recipe end to end at debug size: frame pool, whole backbone, MSE, stage-B validation with
    early stopping (final = best checkpoint), the vision probe on the pool's scene state, stage C on the pool with
    the policy's objective, retrieval."""
    import json
    from pathlib import Path

    from brainvla_jax.config import get_pipeline
    from brainvla_jax.stages import encoder as encoder_stage
    from brainvla_jax.stages import policy as policy_stage

    cfg = dataclasses.replace(get_pipeline("debug-d2"), stage_b_backbone="full", stage_b_loss="mse", stage_b_pool=16,
                              stage_b_eval_batches=1, stage_b_patience=1, ckpt_every=1, stage_b_vision_probe=1.0)
    res = policy_stage.train_policy(cfg, debug_stores["m2"], tmp_path / "policy", steps=3, progress=False)
    rows = (tmp_path / "policy" / "eval.csv").read_text().splitlines()
    assert rows[0].startswith("step,train_loss,train_probe_mse,train_l1,train_mse,train_r2,val_l1")
    assert 2 <= len(rows) - 1 <= 3 and res["best_step"] is not None
    assert Path(tmp_path / "policy" / "final").resolve().name == f"checkpoint-{res['best_step']:06d}"
    meta = json.loads((tmp_path / "policy" / "final" / "brainvla_policy.json").read_text())
    assert meta["stage_b"]["loss"] == "mse" and meta["stage_b"]["full_backbone"] and not meta["lora"]
    assert meta["stage_b"]["vision_probe"] == 1.0
    from brainvla_jax.data.episodes import EpisodeStore

    with EpisodeStore(debug_stores["m2"]) as st:
        assert policy_stage.load_trained_policy(tmp_path / "policy", st).action_loss == "mse"
    out = encoder_stage.stage_c(cfg, debug_stores["m2"], tmp_path / "enc", tmp_path / "policy", steps=2,
                                progress=False)
    assert out["step"] == 2 and np.isfinite(out["action_loss"])
    r = encoder_stage.instruction_retrieval(cfg, debug_stores["m2"], tmp_path / "enc", tmp_path / "policy",
                                            n_batches=2, batch_size=8)
    assert r["n"] == 16 and r["n_instructions"] == 17
    assert 0 <= r["top1"] <= r["top5"] <= 1
