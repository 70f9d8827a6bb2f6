"""The OpenVLA-OFT policy (vla_bridge.prismatic / oft / tokenizer / config / policy): paper parameter counts,
checkpoint key layout, sequence layout and the shifted slice, bidirectional + padding-only attention, vision
features, prompts, image pipeline, normalisation and TorchVLAPolicy.infer."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

import vla_bridge  # noqa: F401  (before timm)
from vla_bridge.checkpoint import to_file_key
from vla_bridge.config import from_hf_config, get_config, to_hf_config
from vla_bridge.oft import (apply_lora, build_policy, fixed_slot_batch, lora_target_modules, stage_b_batch,
                            trainable_parameter_count)
from vla_bridge.policy import BoundsQ99, TorchVLAPolicy
from vla_bridge.prismatic import (CROP_SCALE, DINO_MEAN, DINO_STD, _hsv_to_rgb, _rgb_to_hsv, color_jitter,
                                  crop_and_resize, crop_boxes, normalize_pixels, preprocess_images)
from vla_bridge.tokenizer import build_tiny_tokenizer, fixed_slot_layout, stage_b_prompt_ids

torch.set_num_threads(1)
INSTR = ["reach toward the red item", "carry the red item toward the green target while pinching it"]


@pytest.fixture(scope="module")
def tok():
    return build_tiny_tokenizer()


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    m = build_policy(get_config("tiny-d2"), seed=1).eval()
    with torch.no_grad():  # non-trivial LayerScale and norms so that every parameter matters
        for n, p in m.named_parameters():
            if n.endswith("gamma"):
                p.uniform_(0.5, 1.5)
    return m


def _inputs(b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    imgs = torch.randint(0, 256, (b, 224, 224, 3), dtype=torch.uint8, generator=g)
    return imgs, torch.rand(b, 2, generator=g) * 2 - 1


# ---------------------------------------------------------------------------------------------------------------
# paper shapes on the meta device

@pytest.mark.parametrize("preset,expected,head,proprio", [
    ("paper-d1", 278_760_199, 151_117_831, 16_814_080),
    ("paper-d2", 194_792_194, None, None),
])
def test_paper_trainable_parameters_exact(preset, expected, head, proprio):
    m = build_policy(get_config(preset), device="meta")
    sd = m.vla.state_dict()
    assert len(sd) == 982  # the OpenVLA-7B checkpoint's tensor count
    keys = {to_file_key(k) for k in sd}
    assert "vision_backbone.featurizer.blocks.0.ls1.scale_factor" in keys
    assert "vision_backbone.fused_featurizer.attn_pool.kv.weight" in keys
    assert {"projector.fc1.weight", "projector.fc3.bias", "language_model.lm_head.weight",
            "language_model.model.embed_tokens.weight", "language_model.model.norm.weight"} <= keys
    assert not any(k.endswith("gamma") for k in keys)
    assert tuple(sd["projector.fc1.weight"].shape) == (8704, 2176)
    if head is not None:
        assert sum(p.numel() for p in m.action_head.parameters()) == head
        assert sum(p.numel() for p in m.proprio_projector.parameters()) == proprio
    targets = lora_target_modules(m.vla)
    assert "language_model.lm_head" in targets and "vision_backbone.fused_featurizer.patch_embed.proj" in targets
    apply_lora(m)
    n = trainable_parameter_count(m)
    assert n == expected
    assert abs(n - round(expected, -4)) / expected < 0.005  # the paper's rounded 278.76M / 194.79M


@torch.no_grad()
def test_paper_forward_on_meta_device(tok):
    """The whole paper-size forward (shapes only, no memory): stage C sequence of 367 tokens, [B, 8, 7] out."""
    cfg = get_config("paper-d1")
    m = build_policy(cfg, device="meta").eval()
    seen = {}
    orig = m.backbone.decoder_hidden
    m.backbone.decoder_hidden = lambda e, mask: seen.setdefault("shape", tuple(e.shape)) and orig(e, mask)
    px = torch.empty(2, 6, 224, 224, device="meta")
    out = m(px, fixed_slot_batch(tok, 2, cfg).to("meta"), torch.empty(2, 7, device="meta"),
            torch.empty(2, 38, 4096, device="meta"))
    assert tuple(out.shape) == (2, 8, 7)
    assert seen["shape"] == (2, 1 + 256 + 1 + 52 + 56 + 1, 4096)


def test_presets_and_config_json_round_trip():
    with pytest.raises(ValueError, match="Did you mean 'tiny'"):
        get_config("tinny")
    with pytest.raises(ValueError, match="positive int"):
        get_config("tiny", chunk=0)
    for name in ("tiny", "paper-d2"):
        cfg = get_config(name)
        back = from_hf_config(to_hf_config(cfg), action_dim=cfg.action_dim, proprio_dim=cfg.proprio_dim,
                              name=cfg.name, lora_rank=cfg.lora_rank, lora_alpha=cfg.lora_alpha)  # LoRA: adapter
        assert back == cfg
    # the released checkpoint's minimal text_config resolves to Llama-2-7B through LlamaConfig defaults
    paper = from_hf_config({"model_type": "openvla", "timm_model_ids": list(get_config().timm_model_ids),
                            "image_sizes": [224, 224], "use_fused_vision_backbone": True,
                            "text_config": {"model_type": "llama", "pad_token_id": 32000, "vocab_size": 32064}})
    assert (paper.hidden_size, paper.num_layers, paper.intermediate_size, paper.vocab_size) == (4096, 32, 11008, 32064)
    with pytest.raises(ValueError, match="model_type 'openvla'"):
        from_hf_config({"model_type": "llama"})


# ---------------------------------------------------------------------------------------------------------------
# tokenizer and prompts

def test_tiny_tokenizer_ids_and_fixed_slot_counts(tok):
    assert (tok.bos_id, tok.eos_id, tok.pad_id) == (1, 2, 32000)
    assert tok.token_to_id("<PAD>") == 32000
    prefix, suffix = fixed_slot_layout(tok)
    assert (len(prefix), len(suffix)) == (10, 5)  # 10 + 38 + 5 = 53
    assert prefix[0] == 1 and suffix[-1] == tok.space_id
    assert tok.decode(suffix[:-1]).strip() == "?\nOut:"
    from brainvla_jax.data.instructions import D1_INSTRUCTIONS, D2_INSTRUCTIONS

    for s in D1_INSTRUCTIONS + D2_INSTRUCTIONS:  # every paper instruction is in-vocabulary
        ids = stage_b_prompt_ids(tok, s)
        assert 0 not in ids, s
        assert ids[:10] == prefix and ids[-5:] == suffix
    fb = fixed_slot_batch(tok, 3, get_config("tiny"))
    assert fb.input_ids.shape == (3, 53 + 56 + 1) and int(fb.prompt_len[0]) == 52 and fb.slot_start == 10


# ---------------------------------------------------------------------------------------------------------------
# vision

def test_vision_features_are_block_depth_minus_2_without_norm_or_prefix(tiny):
    vb = tiny.backbone.vision_backbone
    x = torch.randn(2, 6, 224, 224)
    out = vb(x)
    assert out.shape == (2, 256, 32 + 48)
    for vit, sl, part in ((vb.featurizer, slice(0, 3), out[..., :32]), (vb.fused_featurizer, slice(3, 6), out[..., 32:])):
        d = len(vit.blocks)
        ref = vit.get_intermediate_layers(x[:, sl], n={d - 2})[0]
        torch.testing.assert_close(part, ref, rtol=0, atol=0)
        normed = vit.get_intermediate_layers(x[:, sl], n={d - 2}, norm=True)[0]
        assert (part - normed).abs().max() > 1e-3  # the final norm is not applied
        # manual: blocks 0..d-2 after the prefix tokens, prefix dropped
        h = vit.norm_pre(vit.patch_drop(vit._pos_embed(vit.patch_embed(x[:, sl]))))
        for blk in vit.blocks[: d - 1]:
            h = blk(h)
        torch.testing.assert_close(part, h[:, vit.num_prefix_tokens:], rtol=1e-6, atol=1e-6)
    assert vb.featurizer.num_prefix_tokens == 5 and vb.fused_featurizer.num_prefix_tokens == 0


# ---------------------------------------------------------------------------------------------------------------
# sequence layout, shifted slice, attention

def _reference_forward(m, px, ids_list, proprio, z=None, slot_start=None):
    """Independent assembly of one sample per call: [BOS, patches, proprio, prompt[1:], 0 x chunk*A, EOS]."""
    cfg = m.cfg
    bb = m.backbone
    outs = []
    for i, ids in enumerate(ids_list):
        e = bb.embed_tokens(torch.tensor([ids]))
        if z is not None:
            e = torch.cat([e[:, :slot_start], z[i:i + 1], e[:, slot_start + cfg.n_neural_slots:]], 1)
        q = m.action_head.queries  # tiny presets (ours): learned placeholder embeddings; paper: zeros
        zeros = torch.zeros(1, cfg.n_action_tokens, cfg.hidden_size) if q is None else q[None]
        eos = bb.embed_tokens(torch.tensor([[cfg.eos_token_id]]))
        vis = torch.cat([bb.patch_embeddings(px[i:i + 1]), m.proprio_projector(proprio[i:i + 1])[:, None]], 1)
        seq = torch.cat([e[:, :1], vis, e[:, 1:], zeros, eos], 1)
        h = bb.language_model.model(inputs_embeds=seq).last_hidden_state  # bidirectional, no padding
        n_vis, p = vis.shape[1], len(ids) - 1
        assert seq.shape[1] == 1 + n_vis + p + cfg.n_action_tokens + 1
        outs.append(m.action_head(h[:, n_vis + p: n_vis + p + cfg.n_action_tokens]))
        # the unshifted slice (the placeholders' own states) gives something else
        assert (outs[-1] - m.action_head(h[:, n_vis + p + 1: n_vis + p + 1 + cfg.n_action_tokens])).abs().max() > 1e-4
    return torch.cat(outs)


@torch.no_grad()
def test_stage_b_forward_matches_reference_layout_and_padding(tiny, tok):
    imgs, prop = _inputs()
    px = preprocess_images(imgs, 224)
    pb = stage_b_batch(tok, INSTR, tiny.cfg)
    assert pb.prompt_len[0] != pb.prompt_len[1]  # different lengths: right padding is exercised
    out = tiny(px, pb, prop)
    assert out.shape == (2, 8, 2)
    ids = [stage_b_prompt_ids(tok, s) for s in INSTR]
    ref = _reference_forward(tiny, px, ids, prop)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
    # placeholder ids do not matter (their embeddings are zeroed)
    pb2 = stage_b_batch(tok, INSTR, tiny.cfg)
    for i in range(2):
        s = 1 + int(pb2.prompt_len[i])
        pb2.input_ids[i, s: s + 16] = torch.randint(3, 60, (16,))
    torch.testing.assert_close(tiny(px, pb2, prop), out, rtol=0, atol=0)


@torch.no_grad()
def test_fixed_slot_forward_uses_latents(tiny, tok):
    imgs, prop = _inputs()
    px = preprocess_images(imgs, 224)
    z = torch.randn(2, 38, 64)
    fb = fixed_slot_batch(tok, 2, tiny.cfg)
    out = tiny(px, fb, prop, z)
    prefix, suffix = fixed_slot_layout(tok)
    ids = prefix + [7] * 38 + suffix  # slot ids are irrelevant: their embeddings are replaced
    torch.testing.assert_close(out, _reference_forward(tiny, px, [ids, ids], prop, z, 10), rtol=1e-4, atol=1e-5)
    z2 = z.clone()
    z2[1, 20] += 1.0
    out2 = tiny(px, fb, prop, z2)
    torch.testing.assert_close(out2[0], out[0], rtol=0, atol=0)  # samples are independent
    assert (out2[1] - out[1]).abs().max() > 1e-5
    with pytest.raises(ValueError, match="neural latents"):
        tiny(px, fb, prop, torch.randn(2, 37, 64))


@torch.no_grad()
def test_attention_is_bidirectional_and_padding_only(tiny):
    bb = tiny.backbone
    torch.manual_seed(3)
    e = torch.randn(1, 12, 64)
    h = bb.decoder_hidden(e, None)
    e2 = e.clone()
    e2[0, 9] += 1.0  # a later token changes an earlier position
    assert (bb.decoder_hidden(e2, None)[0, 2] - h[0, 2]).abs().max() > 1e-4
    mask = torch.ones(1, 12, dtype=torch.bool)
    mask[0, 8:] = False
    hm = bb.decoder_hidden(e, mask)
    e3 = e.clone()
    e3[0, 8:] = torch.randn(4, 64) * 5  # padded positions change nothing valid
    torch.testing.assert_close(bb.decoder_hidden(e3, mask)[0, :8], hm[0, :8], rtol=0, atol=1e-6)
    torch.testing.assert_close(hm[0, :8], bb.decoder_hidden(e[:, :8], None)[0], rtol=1e-5, atol=1e-6)


@torch.no_grad()
def test_two_images_per_observation(tok):
    m = build_policy(get_config("tiny-d2", n_images=2), seed=9).eval()
    g = torch.Generator().manual_seed(1)
    imgs = torch.randint(0, 256, (2, 2, 224, 224, 3), dtype=torch.uint8, generator=g)
    px = preprocess_images(imgs, 224)
    assert px.shape == (4, 6, 224, 224) and m.cfg.n_vision_tokens == 2 * 256 + 1
    prop = torch.rand(2, 2, generator=g)
    out = m(px, stage_b_batch(tok, INSTR, m.cfg), prop)
    imgs2 = imgs.clone()
    imgs2[1, 1] = 255 - imgs2[1, 1]  # the second image of sample 1 matters, and only for sample 1
    out2 = m(preprocess_images(imgs2, 224), stage_b_batch(tok, INSTR, m.cfg), prop)
    assert out.shape == (2, 8, 2)
    torch.testing.assert_close(out2[0], out[0], rtol=0, atol=1e-6)
    assert (out2[1] - out[1]).abs().max() > 1e-5


def test_lora_starts_as_identity_and_targets(tok):
    m = build_policy(get_config("tiny-d2"), seed=4).eval()
    imgs, prop = _inputs()
    px = preprocess_images(imgs, 224)
    pb = stage_b_batch(tok, INSTR, m.cfg)
    with torch.no_grad():
        base = m(px, pb, prop)
        apply_lora(m)
        torch.testing.assert_close(m(px, pb, prop), base, rtol=0, atol=1e-6)  # lora_B = 0 at init
    names = {n for n, p in m.named_parameters() if p.requires_grad}
    assert any("lm_head.lora_A" in n for n in names) and any("patch_embed.proj.lora_B" in n for n in names)
    assert any(n.startswith("action_head.") for n in names) and any(n.startswith("proprio_projector.") for n in names)
    assert not any(("lora_" not in n) and n.startswith("vla.") for n in names)
    with pytest.raises(ValueError, match="already has LoRA"):
        apply_lora(m)


def test_language_embedding_is_masked_mean(tiny, tok):
    e = tiny.language_embeddings(tok, INSTR)
    assert e.shape == (2, 64)
    torch.testing.assert_close(tiny.language_embedding(tok, INSTR[1]), e[1])
    table = tiny.backbone.embed_tokens.weight
    for i, s in enumerate(INSTR):
        ids = tok.encode(s, add_bos=False)
        torch.testing.assert_close(e[i], table[ids].mean(0), rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# image pipeline

def test_crop_and_resize_semantics():
    x = torch.rand(1, 3, 20, 30)
    full = crop_and_resize(x, torch.tensor([[0.0, 0.0, 1.0, 1.0]]), 20)
    assert full.shape == (1, 3, 20, 20)
    torch.testing.assert_close(full[..., 0, 0], x[..., 0, 0])  # box corners are sampled exactly
    torch.testing.assert_close(full[..., -1, -1], x[..., -1, -1])
    # identity on a square image
    sq = torch.rand(2, 3, 16, 16)
    torch.testing.assert_close(crop_and_resize(sq, torch.tensor([[0.0, 0, 1, 1]] * 2), 16), sq, rtol=0, atol=1e-5)
    b = crop_boxes(4, CROP_SCALE)
    side = math.sqrt(0.9)
    torch.testing.assert_close(b[:, 2] - b[:, 0], torch.full((4,), side))
    torch.testing.assert_close(b[:, 0], torch.full((4,), (1 - side) / 2))
    r = crop_boxes(64, random=True, generator=torch.Generator().manual_seed(0))
    assert (r[:, :2] >= 0).all() and (r[:, 2:] <= 1 + 1e-6).all() and r[:, 0].std() > 0.005
    # a linear ramp: centre crop of 90 % area maps the ramp [0,1] to [(1-s)/2, (1+s)/2]
    ramp = torch.linspace(0, 1, 101)[None, None, None].expand(1, 3, 101, 101)
    c = crop_and_resize(ramp, crop_boxes(1), 101)
    torch.testing.assert_close(c[0, 0, 0, [0, -1]], torch.tensor([(1 - side) / 2, (1 + side) / 2]), rtol=0, atol=1e-5)


def test_normalization_channels_and_jitter():
    v = torch.full((1, 3, 224, 224), 0.3)
    px = normalize_pixels(v, 224)
    assert px.shape == (1, 6, 224, 224)
    torch.testing.assert_close(px[0, :3, 0, 0], (0.3 - torch.tensor(DINO_MEAN)) / torch.tensor(DINO_STD))
    torch.testing.assert_close(px[0, 3:, 0, 0], torch.full((3,), (0.3 - 0.5) / 0.5))
    assert normalize_pixels(torch.rand(1, 3, 256, 256), 224).shape == (1, 6, 224, 224)  # bicubic resize
    big = torch.randint(0, 256, (1, 256, 256, 3), dtype=torch.uint8)  # a 256² render, cropped straight to 224²
    assert preprocess_images(big, 224, crop="random", generator=torch.Generator().manual_seed(0)).shape == (1, 6, 224, 224)
    x = torch.rand(3, 3, 8, 8)
    torch.testing.assert_close(_hsv_to_rgb(_rgb_to_hsv(x)), x, rtol=0, atol=1e-5)
    same = color_jitter(x, brightness=0.0, contrast=(1, 1), saturation=(1, 1), hue=0.0)
    torch.testing.assert_close(same, x, rtol=0, atol=1e-5)
    red = torch.zeros(1, 3, 2, 2)
    red[:, 0] = 1
    hsv = _rgb_to_hsv(red)
    hsv[:, 0] = (hsv[:, 0] + 1 / 3) % 1
    torch.testing.assert_close(_hsv_to_rgb(hsv)[0, :, 0, 0], torch.tensor([0.0, 1.0, 0.0]), rtol=0, atol=1e-6)
    j = color_jitter(x, generator=torch.Generator().manual_seed(1))
    assert j.min() >= 0 and j.max() <= 1 and (j - x).abs().max() > 1e-3
    imgs = torch.randint(0, 256, (2, 224, 224, 3), dtype=torch.uint8)
    assert not torch.equal(preprocess_images(imgs, crop="center"), preprocess_images(imgs))
    with pytest.raises(ValueError, match="crop must be"):
        preprocess_images(imgs, crop="middle")


# ---------------------------------------------------------------------------------------------------------------
# normalisation and the Policy

STATS = {"toy": {"action": {"q01": [-2.0, 0.0], "q99": [2.0, 10.0], "mask": [True, True]},
                 "proprio": {"q01": [0.0, -1.0], "q99": [1.0, 1.0], "mask": [True, False]},
                 "num_transitions": 10, "num_trajectories": 1}}


def test_bounds_q99_formula():
    n = BoundsQ99(STATS["toy"]["action"])
    x = torch.tensor([[0.0, 5.0], [-3.0, 20.0], [1.0, 2.5]])
    xn = n.normalize(x)
    exp = np.clip(2 * (x.numpy() - [-2, 0]) / (np.array([4.0, 10.0]) + 1e-8) - 1, -1, 1)
    np.testing.assert_allclose(xn.numpy(), exp, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(n.unnormalize(xn)[[0, 2]].numpy(), x[[0, 2]].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(n.unnormalize(torch.tensor([-1.0, 1.0])).numpy(), [-2.0, 10.0], atol=1e-6)
    p = BoundsQ99(STATS["toy"]["proprio"], "proprio")
    out = p.normalize(torch.tensor([0.5, 7.0]))
    np.testing.assert_allclose(out.numpy(), [0.0, 7.0], atol=1e-6)  # mask False: identity
    with pytest.raises(ValueError, match="last dim 2"):
        n.normalize(torch.zeros(3))


def test_bounds_q99_matches_the_jax_side():
    from brainvla_jax.data.normalize import normalize_bounds_q99, unnormalize_bounds_q99

    x = np.random.default_rng(0).normal(size=(5, 2)).astype(np.float32) * 3
    for entry in (STATS["toy"]["action"], STATS["toy"]["proprio"]):
        n = BoundsQ99(entry)
        np.testing.assert_allclose(n.normalize(torch.tensor(x)).numpy(), normalize_bounds_q99(x, entry), rtol=1e-6,
                                   atol=1e-6)
        np.testing.assert_allclose(n.unnormalize(torch.tensor(x)).numpy(), unnormalize_bounds_q99(x, entry),
                                   rtol=1e-6, atol=1e-6)


def test_torch_policy_infer_instruction_and_neural(tiny, tok):
    from brainvla_jax.policy import Observation, Policy

    pol = TorchVLAPolicy(tiny, tok, STATS, instructions=INSTR)
    assert isinstance(pol, Policy) and (pol.chunk, pol.action_dim) == (8, 2)
    imgs, _ = _inputs()
    raw_p = jnp.asarray([[0.2, 0.5], [0.9, -0.3]], jnp.float32)
    obs = Observation(image=jnp.asarray(imgs.numpy()), proprio=raw_p, instruction_ids=jnp.array([1, 0], jnp.int32))
    a = pol.infer(obs)
    assert isinstance(a, jax.Array) and a.shape == (2, 8, 2) and a.dtype == jnp.float32
    with torch.no_grad():
        pn = torch.tensor([[2 * 0.2 / (1 + 1e-8) - 1, 0.5], [2 * 0.9 / (1 + 1e-8) - 1, -0.3]])
        ref_n = tiny(preprocess_images(imgs, 224), stage_b_batch(tok, [INSTR[1], INSTR[0]], tiny.cfg), pn)
        ref = 0.5 * (ref_n + 1) * (torch.tensor([4.0, 10.0]) + 1e-8) + torch.tensor([-2.0, 0.0])
    np.testing.assert_allclose(np.asarray(a), ref.numpy(), rtol=1e-5, atol=1e-5)
    z = jnp.asarray(np.random.default_rng(0).normal(size=(2, 38, 64)), jnp.float32)
    an = pol.infer(Observation(image=obs.image, proprio=raw_p, latents=z))
    assert an.shape == (2, 8, 2) and not np.allclose(np.asarray(an), np.asarray(a))
    # numpy input works too, and a white image (modality switch) changes the output
    white = np.full((2, 224, 224, 3), 255, np.uint8)
    aw = pol.infer(Observation(image=white, proprio=np.asarray(raw_p), latents=np.asarray(z)))
    assert not np.allclose(np.asarray(aw), np.asarray(an))
    with pytest.raises(ValueError, match="neither latents nor instruction_ids"):
        pol.infer(Observation(image=obs.image, proprio=raw_p))
    with pytest.raises(ValueError, match="outside the table"):
        pol.infer(Observation(image=obs.image, proprio=raw_p, instruction_ids=jnp.array([0, 5])))
    lt = pol.language_targets()
    assert isinstance(lt, jax.Array) and lt.shape == (2, 64)


def test_d2_opposite_pairs_are_identical_token_means_but_distinct_contextual_targets(tiny, tok):
    """Issue 11: D2's "opposite" instructions come in pairs with the same bag of tokens ("flex the index ... and
    extend the MRS ..." / "extend the index ... and flex the MRS ..."), so the paper's token-embedding mean makes
    them identical targets; the tiny presets' contextual targets (order-sensitive) tell them apart, and
    whitening makes all 17 equiangular."""
    from brainvla_jax.data.instructions import D2_INSTRUCTIONS

    strs = list(D2_INSTRUCTIONS)
    pairs = [(i, j) for i in range(len(strs)) for j in range(i + 1, len(strs))
             if sorted(strs[i].split()) == sorted(strs[j].split())]
    assert len(pairs) == 2
    e = tiny.language_embeddings(tok, strs)
    c = tiny.contextual_language_embeddings(tok, strs)
    for i, j in pairs:
        torch.testing.assert_close(e[i], e[j], rtol=0, atol=1e-6)
        assert (c[i] - c[j]).norm() > 1e-3 * c[i].norm()
    pol = TorchVLAPolicy(tiny, tok, STATS, instructions=strs)
    w = np.asarray(pol.language_targets(target="contextual_whitened"))
    wn = w / np.linalg.norm(w, axis=1, keepdims=True)
    np.testing.assert_allclose(wn @ wn.T, np.where(np.eye(17, dtype=bool), 1.0, -1.0 / 16), atol=1e-3)
    with pytest.raises(ValueError, match="target must be"):
        pol.language_targets(target="tokens")
