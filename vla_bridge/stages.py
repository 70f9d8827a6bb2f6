"""The torch halves of the pipeline stages (``brainvla_jax.stages`` call these; the JAX core never
imports torch itself).

- :func:`default_device` — CUDA when available, else CPU; bf16 weights on CUDA.
- :func:`initial_policy` — the policy stage B starts from: a local OpenVLA directory with fresh OFT heads, or a
  randomly initialised policy of the configured shapes (tiny presets).
- :func:`load_frozen_policy` — a trained stage B directory as a frozen :class:`TorchVLAPolicy`.
- :func:`validation_action_l1` — stage C's validation action loss for given latents.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import vla_bridge  # noqa: F401  (timm stand-in where torchvision is unusable)
from vla_bridge import checkpoint as vck
from vla_bridge.config import VLAConfig
from vla_bridge.oft import OFTPolicyModel, build_policy
from vla_bridge.policy import TorchVLAPolicy
from vla_bridge.tokenizer import PromptTokenizer, build_tiny_tokenizer


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _weight_dtype(dev: torch.device):
    return torch.bfloat16 if dev.type == "cuda" else None


def initial_policy(vcfg: VLAConfig, base=None, dev: torch.device | None = None
                   ) -> tuple[OFTPolicyModel, PromptTokenizer]:
    """(model, tokenizer) stage B starts from. ``base``: a local OpenVLA HF directory (required for the paper
    preset; nothing is downloaded), whose backbone gets randomly initialised OFT heads (the trainer keeps them
    float32); without it a random policy of ``vcfg`` with the offline tiny tokenizer."""
    dev = dev or default_device()
    if base is not None:
        loaded = vck.load_openvla_dir(base, device=dev, dtype=_weight_dtype(dev),
                                      action_dim=vcfg.action_dim, proprio_dim=vcfg.proprio_dim)
        return OFTPolicyModel(loaded.cfg, vla=loaded.vla).to(dev), loaded.tokenizer
    if vcfg.needs_base:
        raise ValueError("the paper preset needs --base: a local OpenVLA-7B HF directory (config.json, "
                         "model.safetensors.index.json + shards, tokenizer files); nothing is downloaded")
    return build_policy(vcfg, device=dev, seed=0), build_tiny_tokenizer()


def load_frozen_policy(policy_dir, stats, instructions: str, conditioning="auto") -> TorchVLAPolicy:
    """A frozen policy from a stage B directory (its ``final`` if present); ``stats`` is the fallback when
    the directory holds no dataset_statistics.json."""
    d = Path(policy_dir)
    if (d / "final").exists():
        d = d / "final"
    dev = default_device()
    lp = vck.load_policy(d, device=dev, dtype=_weight_dtype(dev))
    loss = (lp.meta.get("stage_b") or {}).get("loss", "l1")  # stage C reuses the stage-B objective
    return TorchVLAPolicy(lp.model, lp.tokenizer, lp.stats or stats, instructions=instructions,
                          image_crop="none", conditioning=conditioning, action_loss=loss)


def validation_action_l1(policy: TorchVLAPolicy, images, proprio, actions, latents, vision=None) -> float:
    """Mean L1 between the policy's (re-normalised) predicted chunk and the normalised target chunk
    (vision: the images' :meth:`TorchVLAPolicy.vision_tokens`, computed earlier)."""
    with torch.no_grad():
        pred = policy.predict(images, np.asarray(proprio, np.float32), latents=latents, vision=vision)
    an = policy.normalize_actions(np.asarray(actions, np.float32))
    pn = policy.normalize_actions(pred.float())  # a torch tensor on the policy's device (np.asarray fails on CUDA)
    return float((pn - an).abs().mean())


def stage_b_eval_fn(tokenizer, stats, batches_by_split: dict, dataset_key: str | None = None):
    """(ours) ``eval_fn(model) -> metrics`` for :func:`vla_bridge.train.train_stage_b`: teacher-forced (GT frame,
    GT proprio, true instruction) predictions on fixed batches of each split.

    batches_by_split: {split: [batch, ...]} with the evaluation view (centre-cropped frames, uint8
    [B, H, W, 3]), raw ``proprio`` and ``actions`` chunks and ``instructions``. Metrics per split: ``{split}_l1``
    (normalised L1 over the chunk), ``{split}_mse`` and ``{split}_r2`` (R² of the first action of the chunk, per
    dimension, averaged over dimensions, in normalised units); ``val_loss`` = ``val_mse``, the early-stopping
    monitor (MSE, not L1: R² is what is reported, and a model leaving the median-0 plateau first raises its L1).
    """
    from vla_bridge.oft import stage_b_batch
    from vla_bridge.policy import BoundsQ99, select_statistics
    from vla_bridge.dlpack import to_torch

    entry = select_statistics(stats, dataset_key)
    act_norm, prop_norm = BoundsQ99(entry["action"], "action"), BoundsQ99(entry["proprio"], "proprio")

    def fn(model):
        from vla_bridge.prismatic import preprocess_images

        dev = next(model.parameters()).device
        out = {}
        for split, batches in batches_by_split.items():
            preds, tgts = [], []
            for b in batches:
                im = to_torch(b["images"], device=dev)
                px = preprocess_images(im, model.cfg.image_size, crop="none", augment=False)
                pn = prop_norm.normalize(to_torch(b["proprio"], device=dev, dtype=torch.float32))
                an = act_norm.normalize(to_torch(b["actions"], device=dev, dtype=torch.float32))
                pred = model(px, stage_b_batch(tokenizer, list(b["instructions"]), model.cfg).to(dev),
                             pn if model.cfg.use_proprio else None, None).float()
                preds.append(pred.cpu().numpy())
                tgts.append(an.cpu().numpy())
            p, t = np.concatenate(preds), np.concatenate(tgts)
            out[f"{split}_l1"] = float(np.abs(p - t).mean())
            out[f"{split}_mse"] = float(((p - t) ** 2).mean())
            p0, t0 = p[:, 0], t[:, 0]
            ss_res = ((p0 - t0) ** 2).sum(0)
            ss_tot = ((t0 - t0.mean(0)) ** 2).sum(0) + 1e-12
            out[f"{split}_r2"] = float(np.mean(1 - ss_res / ss_tot))
        out["val_loss"] = out.get("val_mse", next(iter(out.values())))
        return out

    return fn
