"""Checkpoints in the real layouts (vla_bridge.checkpoint): an OpenVLA HF directory (config.json, index + 3
shards, tokenizer), OFT extras with the DDP ``module.`` prefix, a peft ``lora_adapter/``, dataset_statistics.json;
outputs against the in-memory model, exact save → load round trips, and the errors for bad files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import vla_bridge  # noqa: F401
from vla_bridge.checkpoint import (INDEX_NAME, base_state_dict, load_dataset_statistics, load_openvla_dir,
                                   load_policy, save_backbone, save_policy, to_file_key)
from vla_bridge.config import get_config, to_hf_config
from vla_bridge.oft import apply_lora, build_policy, stage_b_batch
from vla_bridge.prismatic import preprocess_images
from vla_bridge.tokenizer import build_tiny_tokenizer

torch.set_num_threads(1)
INSTR = ["pinch the red item", "move the thumb inward"]
STATS = {"brainvla_d1": {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 7,
                                    "mean": [0.0] * 7, "std": [1.0] * 7, "min": [-2.0] * 7, "max": [2.0] * 7},
                         "proprio": {"q01": [0.0] * 7, "q99": [1.0] * 7, "mask": [True] * 7,
                                     "mean": [0.5] * 7, "std": [0.2] * 7, "min": [0.0] * 7, "max": [1.0] * 7},
                         "num_transitions": 100, "num_trajectories": 4}}
SHARD = 1_500_000  # bytes: the tiny backbone (~17 MB float32) then spans several shards


@pytest.fixture(scope="module")
def tok():
    return build_tiny_tokenizer()


@pytest.fixture(scope="module")
def model():
    m = build_policy(get_config("tiny-d1"), seed=2).eval()
    with torch.no_grad():
        for n, p in m.named_parameters():
            if n.endswith("gamma"):
                p.uniform_(0.5, 1.5)  # LayerScale far from its 1e-5 init: the rename must be right
    return m


@pytest.fixture(scope="module")
def inputs(tok, model):
    g = torch.Generator().manual_seed(0)
    imgs = torch.randint(0, 256, (2, 224, 224, 3), dtype=torch.uint8, generator=g)
    return preprocess_images(imgs, 224), stage_b_batch(tok, INSTR, model.cfg), torch.rand(2, 7, generator=g)


def write_openvla_dir(d: Path, model, tok, n_shards_max=SHARD):
    """An OpenVLA HF directory exactly as released: config.json, index, model-0000k-of-0000n shards, tokenizer."""
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps(to_hf_config(model.cfg, norm_stats=STATS)))
    save_backbone(d, base_state_dict(model, merged=False), max_shard_bytes=n_shards_max)
    tok.save(d)
    return d


def write_oft_extras(d: Path, model, step=5000):
    torch.save({"module." + k: v for k, v in model.action_head.state_dict().items()},
               d / f"action_head--{step}_checkpoint.pt")
    torch.save({"module." + k: v for k, v in model.proprio_projector.state_dict().items()},
               d / f"proprio_projector--{step}_checkpoint.pt")
    (d / "dataset_statistics.json").write_text(json.dumps(STATS))


@torch.no_grad()
def test_openvla_directory_layout_and_load(tmp_path, model, tok, inputs):
    d = write_openvla_dir(tmp_path / "openvla", model, tok)
    idx = json.loads((d / INDEX_NAME).read_text())
    shards = sorted(set(idx["weight_map"].values()))
    assert len(shards) >= 3 and all(s.startswith("model-") and s.endswith(f"-of-{len(shards):05d}.safetensors")
                                    for s in shards)
    keys = set(idx["weight_map"])
    assert "vision_backbone.featurizer.blocks.0.ls1.scale_factor" in keys
    assert "vision_backbone.featurizer.blocks.3.ls2.scale_factor" in keys
    assert not any("gamma" in k for k in keys)
    assert {"projector.fc2.weight", "language_model.lm_head.weight",
            "language_model.model.layers.1.mlp.down_proj.weight"} <= keys
    assert not any("rotary" in k for k in keys)  # rotary buffers are not stored
    with safe_open(str(d / shards[0]), "pt") as f:  # key stored where the index says
        k0 = next(iter(f.keys()))
        assert idx["weight_map"][k0] == shards[0]
    cj = json.loads((d / "config.json").read_text())
    assert cj["model_type"] == "openvla" and cj["text_config"]["vocab_size"] == 32064
    loaded = load_openvla_dir(d)
    lv = loaded.vla
    assert loaded.tokenizer.encode("pinch the red item") == tok.encode("pinch the red item")
    assert not any(p.is_meta for p in lv.parameters()) and not any(b.is_meta for b in lv.buffers())
    # rotary buffers rebuilt identically
    torch.testing.assert_close(lv.language_model.model.rotary_emb.inv_freq,
                               model.backbone.language_model.model.rotary_emb.inv_freq, rtol=0, atol=0)
    ref = model.backbone.state_dict()
    for k, v in lv.state_dict().items():
        assert torch.equal(v, ref[k]), k
    # outputs: same heads on the loaded backbone reproduce the in-memory model exactly
    model2 = build_policy(loaded.cfg.replace(action_dim=7, proprio_dim=7), device="meta")
    model2.vla = lv
    model2.action_head.load_state_dict(model.action_head.state_dict(), assign=True)
    model2.proprio_projector.load_state_dict(model.proprio_projector.state_dict(), assign=True)
    px, pb, pr = inputs
    torch.testing.assert_close(model2.eval()(px, pb, pr), model(px, pb, pr), rtol=0, atol=0)


@torch.no_grad()
def test_oft_directory_with_extras_and_adapter(tmp_path, model, tok, inputs):
    """An OFT fine-tuning directory: merged root weights + module.-prefixed heads + lora_adapter/ + stats."""
    m = build_policy(get_config("tiny-d1"), seed=2).eval()
    m.load_state_dict(model.state_dict())
    apply_lora(m)
    for n, p in m.named_parameters():
        if "lora_B" in n:
            p.normal_(0, 0.05)
    px, pb, pr = inputs
    want = m(px, pb, pr)
    d = tmp_path / "oft"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(to_hf_config(m.cfg)))
    save_backbone(d, base_state_dict(m, merged=True), max_shard_bytes=SHARD)  # OFT saves the merged model
    tok.save(d)
    write_oft_extras(d, m)
    from vla_bridge.checkpoint import save_lora_adapter

    save_lora_adapter(d / "lora_adapter", m)
    with safe_open(str(d / "lora_adapter" / "adapter_model.safetensors"), "pt") as f:
        ak = list(f.keys())
    assert "base_model.model.language_model.model.layers.0.self_attn.q_proj.lora_A.weight" in ak
    assert "base_model.model.language_model.lm_head.lora_B.weight" in ak
    assert not any("embed_tokens" in k or k.endswith("lm_head.weight") for k in ak)  # LoRA weights only
    ac = json.loads((d / "lora_adapter" / "adapter_config.json").read_text())
    assert (ac["r"], ac["lora_alpha"], ac["lora_dropout"]) == (8, 4, 0.0)
    # no brainvla_policy.json: an OFT directory, root taken as merged, adapter not applied twice
    lp = load_policy(d)
    assert not lp.model.has_lora and lp.cfg.action_dim == 7 and lp.cfg.proprio_dim == 7 and lp.cfg.chunk == 8
    assert lp.stats == STATS and lp.tokenizer.pad_id == 32000
    torch.testing.assert_close(lp.model.eval()(px, pb, pr), want, rtol=1e-4, atol=1e-5)
    # forcing the adapter on an unmerged base (another directory) gives the same model
    base = write_openvla_dir(tmp_path / "base", model, tok)
    write_oft_extras(base, m)
    import shutil

    shutil.copytree(d / "lora_adapter", base / "lora_adapter")
    lp2 = load_policy(base, lora="apply")
    assert lp2.model.has_lora
    torch.testing.assert_close(lp2.model.eval()(px, pb, pr), want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("root", ["unmerged", "merged", "none"])
@torch.no_grad()
def test_save_load_round_trip(tmp_path, model, tok, inputs, root):
    m = build_policy(get_config("tiny-d1"), seed=2).eval()
    m.load_state_dict(model.state_dict())
    apply_lora(m)
    for n, p in m.named_parameters():
        if "lora_" in n:
            p.normal_(0, 0.05)
    px, pb, pr = inputs
    want = m(px, pb, pr)
    d = save_policy(tmp_path / root, m, tok, step=12, stats=STATS, root=root, max_shard_bytes=SHARD)
    assert (d / "action_head--12_checkpoint.pt").is_file() and (d / "proprio_projector--12_checkpoint.pt").is_file()
    sd = torch.load(d / "action_head--12_checkpoint.pt", weights_only=True)
    # OFT's keys; plus, on the tiny presets only (ours), the learned placeholder embeddings
    assert all(k.startswith("module.model.") for k in sd if k != "module.queries")
    assert ("module.queries" in sd) == m.cfg.action_queries
    base = None
    if root == "none":
        assert not (d / INDEX_NAME).exists()
        with pytest.raises(ValueError, match="base_dir"):
            load_policy(d)
        base = write_openvla_dir(tmp_path / "base", model, tok)
    lp = load_policy(d, base_dir=base)
    assert lp.step == 12 and lp.stats == STATS
    got = lp.model.eval()(px, pb, pr)
    if root == "merged":
        assert not lp.model.has_lora
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    else:  # exact: same tensors, same modules
        assert lp.model.has_lora
        a, b = m.state_dict(), lp.model.state_dict()
        assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert load_dataset_statistics(d) == STATS


def _rewrite_shard(d: Path, edit):
    idx = json.loads((d / INDEX_NAME).read_text())
    shard = sorted(set(idx["weight_map"].values()))[0]
    with safe_open(str(d / shard), "pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    tensors = edit(tensors)
    save_file(tensors, str(d / shard))
    idx["weight_map"] = {k: v for k, v in idx["weight_map"].items() if v != shard} | {k: shard for k in tensors}
    (d / INDEX_NAME).write_text(json.dumps(idx))
    return tensors


def test_bad_checkpoints_are_clear_errors(tmp_path, model, tok):
    d = write_openvla_dir(tmp_path / "missing", model, tok)
    removed = {}

    def drop(t):
        k = sorted(t)[0]
        removed["k"] = k
        return {kk: v for kk, v in t.items() if kk != k}

    _rewrite_shard(d, drop)
    with pytest.raises(ValueError, match="missing keys") as e:
        load_openvla_dir(d)
    assert removed["k"] in str(e.value)

    d = write_openvla_dir(tmp_path / "unexpected", model, tok)
    _rewrite_shard(d, lambda t: t | {"vision_backbone.featurizer.extra.weight": torch.zeros(3)})
    with pytest.raises(ValueError, match="unexpected keys.*featurizer.extra.weight"):
        load_openvla_dir(d)

    d = write_openvla_dir(tmp_path / "shape", model, tok)
    key = {}

    def reshape(t):
        k = next(k for k in sorted(t) if t[k].ndim == 2)
        key["k"] = k
        return t | {k: torch.zeros(t[k].shape[0] + 1, t[k].shape[1])}

    _rewrite_shard(d, reshape)
    with pytest.raises(ValueError, match="mis-shaped") as e:
        load_openvla_dir(d)
    assert key["k"] in str(e.value)

    d = write_openvla_dir(tmp_path / "trunc", model, tok)
    shard = sorted(d.glob("model-*.safetensors"))[1]
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_openvla_dir(d)

    d = write_openvla_dir(tmp_path / "noshard", model, tok)
    sorted(d.glob("model-*.safetensors"))[-1].unlink()
    with pytest.raises(ValueError, match="missing from"):
        load_openvla_dir(d)

    # OFT extras: wrong keys, and a pickle that weights_only refuses
    d = write_openvla_dir(tmp_path / "extras", model, tok)
    write_oft_extras(d, model)
    torch.save({"module.bogus": torch.zeros(1)}, d / "proprio_projector--5000_checkpoint.pt")
    with pytest.raises(ValueError, match="missing keys.*fc1.weight"):
        load_policy(d)
    torch.save({"module.fc1.weight": _NotATensor()}, d / "proprio_projector--5000_checkpoint.pt")
    with pytest.raises(ValueError, match="cannot read"):
        load_policy(d)


class _NotATensor:
    pass


def test_layerscale_key_mapping():
    assert to_file_key("vision_backbone.featurizer.blocks.3.ls1.gamma") == \
        "vision_backbone.featurizer.blocks.3.ls1.scale_factor"
    assert to_file_key("language_model.model.norm.weight") == "language_model.model.norm.weight"
