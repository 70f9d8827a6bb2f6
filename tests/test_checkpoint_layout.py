"""An OpenVLA HF directory written **without our writer** (no ``save_backbone`` / ``to_file_key``): the
released naming (timm LayerScale ``gamma`` stored as ``scale_factor``) is spelled out here, tensors are spread
over three shards round-robin (shard membership is not contiguous in key order), and the index is written by
hand. ``load_openvla_dir`` must rebuild the in-memory backbone exactly."""

from __future__ import annotations

import json
import re

import pytest
import torch
from safetensors.torch import save_file

import vla_bridge  # noqa: F401
from vla_bridge.checkpoint import load_openvla_dir
from vla_bridge.config import get_config, to_hf_config
from vla_bridge.oft import build_policy
from vla_bridge.tokenizer import build_tiny_tokenizer

torch.set_num_threads(1)


def _released_name(key: str) -> str:
    # OpenVLA's checkpoints (timm < 1.0): "...blocks.N.ls1.scale_factor" for timm's "...blocks.N.ls1.gamma"
    return re.sub(r"\.ls([12])\.gamma$", r".ls\1.scale_factor", key)


def test_hand_written_openvla_directory_loads_exactly(tmp_path):
    model = build_policy(get_config("tiny-d1"), seed=3).eval()
    with torch.no_grad():
        for n, p in model.named_parameters():
            if n.endswith("gamma"):
                p.uniform_(0.5, 1.5)
    tok = build_tiny_tokenizer()
    d = tmp_path / "openvla"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(to_hf_config(model.cfg)))
    state = {k: v for k, v in model.backbone.state_dict().items() if "rotary_emb" not in k}
    names = [_released_name(k) for k in state]
    assert any(n.endswith(".ls1.scale_factor") for n in names)
    n_sh = 3
    files = [f"model-{i + 1:05d}-of-{n_sh:05d}.safetensors" for i in range(n_sh)]
    shards = [{} for _ in range(n_sh)]
    weight_map = {}
    for i, (k, v) in enumerate(state.items()):
        name = _released_name(k)
        shards[i % n_sh][name] = v.detach().clone().contiguous()
        weight_map[name] = files[i % n_sh]
    for f, sh in zip(files, shards):
        save_file(sh, str(d / f), metadata={"format": "pt"})
    total = sum(v.numel() * v.element_size() for v in state.values())
    (d / "model.safetensors.index.json").write_text(json.dumps({"metadata": {"total_size": total},
                                                               "weight_map": weight_map}))
    tok.save(d)
    try:
        loaded = load_openvla_dir(d).vla
    except ValueError as e:  # the loader's own "does not match" error: the released layout was not understood
        pytest.fail(f"a directory in the released OpenVLA layout did not load: {e}")
    ref = model.backbone.state_dict()
    got = loaded.state_dict()
    assert set(got) == set(ref)
    for k, v in got.items():
        assert torch.equal(v, ref[k]), k
