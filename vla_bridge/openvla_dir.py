"""The OpenVLA HF directory: backbone shards, LayerScale key renaming, the loader, dataset statistics.

A local OpenVLA HF directory holds ``config.json`` (model_type "openvla", timm_model_ids, image_sizes,
text_config, norm_stats…), ``model.safetensors.index.json`` (``{"metadata": {"total_size"}, "weight_map":
{key: shard}}``), the ``model-0000k-of-0000n.safetensors`` shards (982 tensors for OpenVLA-7B), the tokenizer
files and ``dataset_statistics.json``. Whole OFT policies (heads, LoRA adapter, our metadata) are
:mod:`vla_bridge.checkpoint`.

Backbone keys are the module names of :class:`~vla_bridge.prismatic.PrismaticVLA`, except LayerScale: files
store ``…ls1.scale_factor`` where timm has ``…ls1.gamma``. Loading builds on the meta device and assigns each
shard's tensors (``load_state_dict(assign=True)``), so memory peaks at one copy on the target device; the rotary
buffers (not stored) are rebuilt. Missing, unexpected or mis-shaped keys raise ``ValueError`` listing them.
No network is ever used.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import torch
from torch import nn

from vla_bridge.config import VLAConfig, from_hf_config
from vla_bridge.prismatic import PrismaticVLA
from vla_bridge.tokenizer import PromptTokenizer

INDEX_NAME = "model.safetensors.index.json"
STATS_NAME = "dataset_statistics.json"
_LS = re.compile(r"\.(ls[12])\.gamma$")
_LS_FILE = re.compile(r"\.(ls[12])\.scale_factor$")


def to_file_key(key: str) -> str:
    """timm name -> checkpoint name (``ls1.gamma`` -> ``ls1.scale_factor``)."""
    return _LS.sub(r".\1.scale_factor", key)


def from_file_key(key: str) -> str:
    """checkpoint name -> timm name (``ls1.scale_factor`` -> ``ls1.gamma``)."""
    return _LS_FILE.sub(r".\1.gamma", key)


def list_keys(keys, n: int = 12) -> str:
    """The first ``n`` of ``keys`` (sorted), comma-separated, with a "(+k more)" tail."""
    keys = sorted(keys)
    more = f" … (+{len(keys) - n} more)" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


def key_problems(missing=(), unexpected=(), misshaped=()) -> list[str]:
    """The parts of a state-dict mismatch report ("missing keys (n): …", "unexpected keys (n): …", "mis-shaped
    keys (n): k (file shape, model shape)"), empty when everything matches; the one wording of every loader."""
    parts = [("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)]
    return [f"{name} keys ({len(keys)}): {list_keys(keys)}" for name, keys in parts if keys]


def read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise ValueError(f"{what}: {str(path)!r} not found.")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{what}: {str(path)!r} is not valid JSON ({e}).") from e


# ---------------------------------------------------------------------------------------------------------------
# dataset statistics

def load_dataset_statistics(path: str | os.PathLike) -> dict:
    """Read ``dataset_statistics.json`` (a file or a checkpoint directory holding one)."""
    p = Path(path)
    if p.is_dir():
        p = p / STATS_NAME
    stats = read_json(p, "dataset statistics")
    for name, s in stats.items():
        if not isinstance(s, dict) or "action" not in s or not {"q01", "q99"} <= set(s["action"]):
            raise ValueError(f"{str(p)!r}: entry {name!r} lacks action.q01/q99 (expected the OpenVLA "
                             "dataset_statistics.json layout {dataset: {action: {q01, q99, …}, proprio: …}}).")
    return stats


def save_dataset_statistics(directory: str | os.PathLike, stats: Mapping) -> Path:
    def plain(x):
        if isinstance(x, Mapping):
            return {k: plain(v) for k, v in x.items()}
        if hasattr(x, "tolist"):
            return x.tolist()
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x

    p = Path(directory) / STATS_NAME
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(plain(stats), indent=2))
    return p


# ---------------------------------------------------------------------------------------------------------------
# the backbone (OpenVLA HF directory)

def _shard_files(d: Path) -> tuple[dict[str, str], list[str]]:
    """weight_map {key: shard file} and the ordered list of shard files."""
    if (d / INDEX_NAME).is_file():
        idx = read_json(d / INDEX_NAME, "safetensors index")
        wm = idx.get("weight_map")
        if not isinstance(wm, dict) or not wm:
            raise ValueError(f"{str(d / INDEX_NAME)!r} has no weight_map.")
        return wm, sorted(set(wm.values()))
    if (d / "model.safetensors").is_file():
        return {}, ["model.safetensors"]
    raise ValueError(f"no weights in {str(d)!r}: expected {INDEX_NAME} + shards (or model.safetensors).")


def _open_shard(path: Path, device):
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise ValueError(f"shard {path.name!r} listed in the index is missing from {str(path.parent)!r}.")
    try:
        return safe_open(str(path), framework="pt", device=str(device))
    except SafetensorError as e:
        raise ValueError(f"shard {str(path)!r} is truncated or corrupt ({e}); copy it again from the source "
                         "checkpoint.") from e


def load_backbone_weights_(vla: nn.Module, directory: str | os.PathLike, device="cpu",
                           dtype: torch.dtype | None = None) -> None:
    """Assign the backbone weights of ``directory`` into ``vla`` (a PrismaticVLA, typically on meta), shard by
    shard. Every key of ``vla.state_dict()`` must be in the files exactly once with the same shape."""
    d = Path(directory)
    weight_map, shards = _shard_files(d)
    expected = {to_file_key(k): v for k, v in vla.state_dict().items()}
    seen: set[str] = set()
    unexpected, misshaped = [], []
    for shard in shards:
        f = _open_shard(d / shard, device)
        with f:
            keys = list(f.keys())
            listed = {k for k, s in weight_map.items() if s == shard}
            if weight_map and listed - set(keys):
                raise ValueError(f"shard {shard!r} lacks keys its index lists: {list_keys(listed - set(keys))}.")
            part = {}
            for k in keys:
                if k not in expected:
                    unexpected.append(k)
                    continue
                try:
                    t = f.get_tensor(k)
                except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
                    raise ValueError(f"shard {str(d / shard)!r}: cannot read {k!r} ({e}); the file is truncated "
                                     "or corrupt.") from e
                if tuple(t.shape) != tuple(expected[k].shape):
                    misshaped.append(f"{k} (file {tuple(t.shape)}, model {tuple(expected[k].shape)})")
                    continue
                part[from_file_key(k)] = t.to(dtype) if dtype is not None else t
                seen.add(k)
        if unexpected or misshaped:
            break
        res = vla.load_state_dict(part, strict=False, assign=True)
        if res.unexpected_keys:  # cannot happen (filtered above); keep the check honest
            unexpected += list(res.unexpected_keys)
    problems = key_problems(set(expected) - seen, unexpected, misshaped)
    if problems:
        raise ValueError(f"checkpoint {str(d)!r} does not match the model built from its config.json: "
                         + "; ".join(problems) + ". Check timm_model_ids/text_config, or the shard files.")


@dataclass
class LoadedVLA:
    vla: PrismaticVLA
    cfg: VLAConfig
    tokenizer: PromptTokenizer
    config_json: dict


def load_openvla_dir(path: str | os.PathLike, device="cpu", *, dtype: torch.dtype | None = None,
                     **cfg_overrides) -> LoadedVLA:
    """Load a local OpenVLA HF directory's backbone and tokenizer onto ``device`` (no network, no remote code).

    ``cfg_overrides`` set OFT fields the OpenVLA config does not hold (action_dim, proprio_dim, chunk, …).
    """
    d = Path(path)
    cj = read_json(d / "config.json", "OpenVLA config")
    cfg = from_hf_config(cj, **cfg_overrides)
    with torch.device("meta"):
        vla = PrismaticVLA(cfg)
    load_backbone_weights_(vla, d, device=device, dtype=dtype)
    vla.rebuild_rotary_(torch.device(device))
    tok = PromptTokenizer.from_dir(d, pad_id=cfg.pad_token_id)
    return LoadedVLA(vla, cfg, tok, cj)


def save_backbone(directory: str | os.PathLike, state: Mapping[str, torch.Tensor], *,
                  max_shard_bytes: int = 5 * 1024 ** 3) -> None:
    """Write backbone tensors (timm names) as ``model-0000k-of-0000n.safetensors`` + index, file key names."""
    from safetensors.torch import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    items = [(to_file_key(k), v.detach().contiguous().cpu()) for k, v in state.items()]
    shards, cur, size = [], [], 0
    for k, v in items:
        nb = v.numel() * v.element_size()
        if cur and size + nb > max_shard_bytes:
            shards.append(cur)
            cur, size = [], 0
        cur.append((k, v))
        size += nb
    if cur:
        shards.append(cur)
    n = len(shards)
    for old in d.glob("model-*-of-*.safetensors"):
        old.unlink()
    weight_map, total = {}, 0
    for i, sh in enumerate(shards, 1):
        name = f"model-{i:05d}-of-{n:05d}.safetensors"
        save_file({k: v for k, v in sh}, str(d / name), metadata={"format": "pt"})
        for k, v in sh:
            weight_map[k] = name
            total += v.numel() * v.element_size()
    (d / INDEX_NAME).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map},
                                           indent=2))
