"""Checkpoints in the real layouts: OpenVLA HF directories, OpenVLA-OFT extras, peft LoRA adapters, statistics.

Directory layout (read and written; OpenVLA-OFT's ``finetune.py`` writes the same)::

    config.json                         model_type "openvla", timm_model_ids, image_sizes, text_config, norm_stats…
    model.safetensors.index.json        {"metadata": {"total_size"}, "weight_map": {key: shard}}
    model-0000k-of-0000n.safetensors    the backbone (982 tensors for OpenVLA-7B)
    tokenizer.json / tokenizer.model …  the tokenizer
    preprocessor_config.json            image processor fields (written for OFT tooling; not read)
    action_head--{step}_checkpoint.pt   L1 head state dict, keys "module.model.*" (saved from DDP)
    proprio_projector--{step}_checkpoint.pt   keys "module.fc1.*", "module.fc2.*"
    lora_adapter/                       peft adapter_config.json + adapter_model.safetensors
    dataset_statistics.json             {dataset: {action: {q01, q99, mask, …}, proprio: {…}, …}}
    brainvla_policy.json                (ours) OFT shapes (chunk, dims) and whether the root weights are the
                                        LoRA-merged model (OFT's convention) or the unmerged base

The backbone's directory (shards, LayerScale key renaming, ``load_openvla_dir``, dataset statistics) is
:mod:`vla_bridge.openvla_dir`; its public names are re-exported here, where callers import them. ``.pt`` files
are read with ``torch.load(..., weights_only=True)``; no network is ever used.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import torch
from torch import nn

from vla_bridge.config import VLAConfig, from_hf_config, to_hf_config
from vla_bridge.oft import OFTPolicyModel, apply_lora
from vla_bridge.openvla_dir import (INDEX_NAME, STATS_NAME, LoadedVLA, from_file_key, key_problems, list_keys,
                                    load_backbone_weights_,
                                    load_dataset_statistics, load_openvla_dir, read_json, save_backbone,
                                    save_dataset_statistics, to_file_key)
from vla_bridge.prismatic import DINO_MEAN, DINO_STD, SIGLIP_MEAN, SIGLIP_STD
from vla_bridge.tokenizer import PromptTokenizer

POLICY_META = "brainvla_policy.json"
ADAPTER_DIR = "lora_adapter"
_EXTRA = re.compile(r"^(action_head|proprio_projector)--(.+)\.pt$")

RootWeights = Literal["merged", "unmerged", "none"]


# ---------------------------------------------------------------------------------------------------------------
# OFT extras

def _find_extra(d: Path, kind: str, step: int | str | None) -> Path | None:
    cands = {}
    for p in d.glob(f"{kind}--*.pt"):
        m = _EXTRA.match(p.name)
        if m:
            cands[m.group(2)] = p
    if not cands:
        return None
    if step is not None:
        for key in (f"{step}_checkpoint", str(step)):
            if key in cands:
                return cands[key]
        raise ValueError(f"no {kind}--{step}_checkpoint.pt in {str(d)!r}; found {list_keys(p.name for p in cands.values())}.")
    if len(cands) == 1:
        return next(iter(cands.values()))
    if "latest_checkpoint" in cands:
        return cands["latest_checkpoint"]
    steps = {int(k.split("_")[0]): p for k, p in cands.items() if k.split("_")[0].isdigit()}
    if steps:
        return steps[max(steps)]
    raise ValueError(f"several {kind} files in {str(d)!r} ({list_keys(p.name for p in cands.values())}); pass step=.")


def _read_extra(path: Path, device) -> dict[str, torch.Tensor]:
    try:
        sd = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"cannot read {str(path)!r} ({e}); expected a torch state dict (truncated file?).") from e
    if not isinstance(sd, Mapping):
        raise ValueError(f"{str(path)!r}: expected a state dict, got {type(sd).__name__}.")
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return dict(sd)


def _load_module_strict(module: nn.Module, sd: Mapping[str, torch.Tensor], what: str, *, assign: bool = True) -> None:
    """Strict load with a listing error; ``assign`` (meta-built modules) replaces the tensors, otherwise they are
    copied in place (keeps Parameter identity, e.g. for an optimizer built beforehand)."""
    own = module.state_dict()
    problems = key_problems(set(own) - set(sd), set(sd) - set(own),
                            [f"{k} (file {tuple(sd[k].shape)}, model {tuple(own[k].shape)})"
                             for k in set(own) & set(sd) if tuple(sd[k].shape) != tuple(own[k].shape)])
    if problems:
        raise ValueError(f"{what}: " + "; ".join(problems) + ".")
    module.load_state_dict(sd, strict=True, assign=assign)


def oft_dims_from_extras(d: Path, step=None) -> dict:
    """Action dim, head width and proprio dim read from the OFT head files' shapes."""
    out: dict[str, Any] = {}
    ah = _find_extra(d, "action_head", step)
    if ah is not None:
        sd = _read_extra(ah, "cpu")
        if "model.fc2.weight" not in sd:
            raise ValueError(f"{str(ah)!r}: missing keys model.fc2.weight (found {list_keys(sd)}); not an OFT "
                             "L1RegressionActionHead state dict.")
        out["action_dim"] = int(sd["model.fc2.weight"].shape[0])
        out["head_hidden"] = int(sd["model.fc1.weight"].shape[0])
        out["action_queries"] = "queries" in sd  # (ours) learned placeholder embeddings of the tiny presets
    pp = _find_extra(d, "proprio_projector", step)
    out["use_proprio"] = pp is not None
    if pp is not None:
        sd = _read_extra(pp, "cpu")
        if "fc1.weight" not in sd:
            raise ValueError(f"{str(pp)!r}: missing keys fc1.weight (found {list_keys(sd)}); not an OFT "
                             "ProprioProjector state dict.")
        out["proprio_dim"] = int(sd["fc1.weight"].shape[1])
    return out


# ---------------------------------------------------------------------------------------------------------------
# LoRA adapter

def _lora_state_dict(model: OFTPolicyModel) -> dict[str, torch.Tensor]:
    from peft.utils import get_peft_model_state_dict

    # save_embedding_layers=False: lm_head is a LoRA *target*; peft's "auto" would also dump the full
    # embedding / lm_head weights into the adapter file (OFT's adapters hold LoRA weights only).
    sd = get_peft_model_state_dict(model.vla, save_embedding_layers=False)
    return {k: v.detach().contiguous().cpu() for k, v in sd.items()}


def save_lora_adapter(directory: str | os.PathLike, model: OFTPolicyModel) -> Path:
    """``lora_adapter/adapter_config.json`` + ``adapter_model.safetensors`` (peft's own format and key names,
    ``base_model.model.<module>.lora_{A,B}.weight``)."""
    from safetensors.torch import save_file

    if not model.has_lora:
        raise ValueError("save_lora_adapter: the model has no LoRA adapters.")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    pc = model.vla.peft_config["default"]
    pc.save_pretrained(str(d))
    save_file(_lora_state_dict(model), str(d / "adapter_model.safetensors"), metadata={"format": "pt"})
    return d


def load_lora_adapter_(model: OFTPolicyModel, directory: str | os.PathLike, device="cpu",
                       dtype: torch.dtype | None = None) -> None:
    """Wrap ``model.vla`` with the adapter in ``directory`` and load its weights.

    The wrapped modules are read off the adapter file's keys (so an adapter trained with older peft's
    ``"all-linear"`` loads exactly); r / alpha / dropout come from ``adapter_config.json``.
    """
    from peft.utils import set_peft_model_state_dict
    from safetensors.torch import load_file

    d = Path(directory)
    ac = read_json(d / "adapter_config.json", "LoRA adapter config")
    f = d / "adapter_model.safetensors"
    if not f.is_file():
        raise ValueError(f"LoRA adapter: {str(f)!r} not found (adapter_model.bin is not read: unsafe pickle).")
    try:
        sd = load_file(str(f), device=str(device))
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"LoRA adapter: {str(f)!r} is truncated or corrupt ({e}).") from e
    pat = re.compile(r"^base_model\.model\.(.+)\.lora_[AB](?:\.default)?\.weight$")
    targets, bad = set(), []
    for k in sd:
        m = pat.match(k)
        (targets.add(m.group(1)) if m else bad.append(k))
    if bad:
        raise ValueError(f"LoRA adapter {str(f)!r}: unexpected keys {list_keys(bad)} (expected "
                         "base_model.model.<module>.lora_A/B.weight; bias/modules_to_save are not supported).")
    modules = dict(model.vla.named_modules())
    absent = [t for t in targets if t not in modules]
    if absent:
        raise ValueError(f"LoRA adapter {str(f)!r} targets modules the model lacks: {list_keys(absent)}.")
    apply_lora(model, rank=int(ac.get("r", model.cfg.lora_rank)), alpha=int(ac.get("lora_alpha", 16)),
               dropout=float(ac.get("lora_dropout", 0.0)), targets=sorted(targets))
    cur = {k: v.shape for k, v in _lora_state_dict(model).items()}
    problems = key_problems(set(cur) - set(sd), (), [f"{k} (file {tuple(v.shape)}, model {tuple(cur[k])})"
                                                    for k, v in sd.items()
                                                    if k in cur and tuple(v.shape) != tuple(cur[k])])
    if problems:
        raise ValueError(f"LoRA adapter {str(f)!r}: " + "; ".join(problems) + ".")
    if dtype is not None:
        sd = {k: v.to(dtype) for k, v in sd.items()}
    res = set_peft_model_state_dict(model.vla, sd)
    if getattr(res, "unexpected_keys", None):
        raise ValueError(f"LoRA adapter {str(f)!r}: peft rejected keys {list_keys(res.unexpected_keys)}.")


def base_state_dict(model: OFTPolicyModel, *, merged: bool) -> dict[str, torch.Tensor]:
    """Backbone state dict with timm names and no LoRA wrappers; ``merged`` adds each adapter's delta
    (W + (alpha / r) B A) without modifying the model."""
    from peft.tuners.lora import LoraLayer

    vla = model.backbone
    deltas = {}
    if merged and model.has_lora:
        for name, m in vla.named_modules():
            if isinstance(m, LoraLayer) and "default" in m.lora_A:
                deltas[name + ".weight"] = m.get_delta_weight("default")
    out = {}
    for k, v in vla.state_dict().items():
        if ".lora_" in k:
            continue
        k2 = k.replace(".base_layer.", ".")
        if k2 in deltas:
            v = (v.float() + deltas[k2].float()).to(v.dtype)
        out[k2] = v
    return out


# ---------------------------------------------------------------------------------------------------------------
# whole policies

@dataclass
class LoadedPolicy:
    model: OFTPolicyModel
    cfg: VLAConfig
    tokenizer: PromptTokenizer
    stats: dict | None
    step: int | None
    meta: dict


def save_policy(directory: str | os.PathLike, model: OFTPolicyModel, tokenizer: PromptTokenizer, *,
                step: int | str = "latest", stats: Mapping | None = None, root: RootWeights = "merged",
                max_shard_bytes: int = 5 * 1024 ** 3, extra_meta: Mapping | None = None) -> Path:
    """Save a policy in the OpenVLA-OFT layout (see module docstring).

    root: "merged" — the root holds the LoRA-merged backbone, as OFT's ``finetune.py`` writes it (loadable by
    OFT tooling; adapter kept in ``lora_adapter/``); "unmerged" — the root holds the frozen base and the adapter
    is applied on load (exact round trip; what training checkpoints use); "none" — no backbone weights (adapter
    + heads only; load with ``base_dir=``).
    """
    if root not in ("merged", "unmerged", "none"):
        raise ValueError(f"root must be 'merged', 'unmerged' or 'none', got {root!r}.")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    suffix = "latest_checkpoint" if step == "latest" else f"{int(step)}_checkpoint"
    cj = to_hf_config(cfg, norm_stats=stats)
    first = next(model.backbone.parameters())
    cj["torch_dtype"] = str(first.dtype).replace("torch.", "")
    (d / "config.json").write_text(json.dumps(cj, indent=2))
    if root != "none":
        save_backbone(d, base_state_dict(model, merged=root == "merged"), max_shard_bytes=max_shard_bytes)
    tokenizer.save(d)
    (d / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "PrismaticImageProcessor", "processor_class": "PrismaticProcessor",
        "image_resize_strategy": "resize-naive", "use_fused_vision_backbone": True,
        "input_sizes": [[3, cfg.image_size, cfg.image_size]] * 2, "interpolations": ["bicubic", "bicubic"],
        "means": [list(DINO_MEAN), list(SIGLIP_MEAN)], "stds": [list(DINO_STD), list(SIGLIP_STD)],
        "tvf_resize_params": [{"antialias": True, "interpolation": 3, "max_size": None,
                               "size": [cfg.image_size, cfg.image_size]}] * 2}, indent=2))
    for kind, mod in (("action_head", model.action_head), ("proprio_projector", model.proprio_projector)):
        for old in d.glob(f"{kind}--{suffix}.pt"):
            old.unlink()
        if mod is not None:
            torch.save({"module." + k: v.detach().cpu() for k, v in mod.state_dict().items()},
                       d / f"{kind}--{suffix}.pt")
    if model.has_lora:
        save_lora_adapter(d / ADAPTER_DIR, model)
    if stats is not None:
        save_dataset_statistics(d, stats)
    meta = {"format": 1, "root_weights": root, "lora": model.has_lora, "step": None if step == "latest" else int(step),
            "chunk": cfg.chunk, "action_dim": cfg.action_dim, "proprio_dim": cfg.proprio_dim,
            "use_proprio": cfg.use_proprio, "n_neural_slots": cfg.n_neural_slots, "preset": cfg.name,
            "head_hidden": cfg.head_width}
    meta.update(extra_meta or {})
    (d / POLICY_META).write_text(json.dumps(meta, indent=2))
    return d


def load_policy(path: str | os.PathLike, device="cpu", *, dtype: torch.dtype | None = None,
                base_dir: str | os.PathLike | None = None, lora: Literal["auto", "apply", "ignore"] = "auto",
                step: int | str | None = None, **cfg_overrides) -> LoadedPolicy:
    """Load a whole policy: backbone (from ``path`` or ``base_dir``), OFT heads, LoRA adapter, statistics.

    lora "auto": apply ``lora_adapter/`` unless the root weights are already LoRA-merged (OFT directories
    without ``brainvla_policy.json`` are taken as merged, as OFT writes them); "apply"/"ignore" force it.
    Action/proprio dims come from the head files; ``chunk`` from ``brainvla_policy.json`` (default 8) or
    ``cfg_overrides``. Missing heads are an error (a bare OpenVLA directory: use :func:`load_openvla_dir`).
    """
    d = Path(path)
    meta = read_json(d / POLICY_META, "policy metadata") if (d / POLICY_META).is_file() else {}
    root = meta.get("root_weights", "merged")
    src = d
    if root == "none" or not ((d / INDEX_NAME).is_file() or (d / "model.safetensors").is_file()):
        base_dir = base_dir if base_dir is not None else meta.get("base_dir")
        if base_dir is None:
            raise ValueError(f"{str(d)!r} holds no backbone weights; pass base_dir= (the OpenVLA directory the "
                             "adapter was trained on).")
        src, root = Path(base_dir), "unmerged"
    dims = oft_dims_from_extras(d, step)
    if "action_dim" not in dims:
        raise ValueError(f"no action_head--*.pt in {str(d)!r}; this is not an OFT policy directory "
                         "(use load_openvla_dir for a bare OpenVLA checkpoint).")
    over = dict(dims)
    for k in ("chunk", "n_neural_slots"):
        if k in meta:
            over[k] = meta[k]
    over.update(cfg_overrides)
    cj = read_json(d / "config.json", "OpenVLA config") if (d / "config.json").is_file() else \
        read_json(src / "config.json", "OpenVLA config")
    cfg = from_hf_config(cj, **over)
    if meta.get("preset"):
        cfg = cfg.replace(name=str(meta["preset"]))
    with torch.device("meta"):
        model = OFTPolicyModel(cfg)
    load_backbone_weights_(model.vla, src, device=device, dtype=dtype)
    model.backbone.rebuild_rotary_(torch.device(device))
    for kind in ("action_head", "proprio_projector"):
        p = _find_extra(d, kind, step)
        mod = getattr(model, kind)
        if mod is None:
            continue
        sd = _read_extra(p, device)
        if dtype is not None:
            sd = {k: v.to(dtype) for k, v in sd.items()}
        _load_module_strict(mod, sd, f"{p.name}")
    apply = {"auto": root == "unmerged", "apply": True, "ignore": False}[lora]
    if apply and (d / ADAPTER_DIR).is_dir():
        load_lora_adapter_(model, d / ADAPTER_DIR, device=device, dtype=dtype)
    elif lora == "apply":
        raise ValueError(f"lora='apply' but {str(d / ADAPTER_DIR)!r} does not exist.")
    tok_dir = d if any((d / n).is_file() for n in ("tokenizer.json", "tokenizer.model")) else src
    tok = PromptTokenizer.from_dir(tok_dir, pad_id=cfg.pad_token_id)
    stats = load_dataset_statistics(d) if (d / STATS_NAME).is_file() else None
    st = meta.get("step")
    return LoadedPolicy(model, cfg, tok, stats, st, meta)


__all__ = ["ADAPTER_DIR", "INDEX_NAME", "POLICY_META", "STATS_NAME", "LoadedPolicy", "LoadedVLA", "RootWeights",
           "base_state_dict", "from_file_key", "load_backbone_weights_", "load_dataset_statistics",
           "load_lora_adapter_", "load_openvla_dir", "load_policy", "oft_dims_from_extras", "save_backbone",
           "save_dataset_statistics", "save_lora_adapter", "save_policy", "to_file_key"]
