"""Stage B's checkpoint hooks for the one training loop (:class:`brainvla_jax.train.run.Checkpoints`):
``checkpoint-{step:06d}/`` in the OpenVLA-OFT layout (``vla_bridge.checkpoint.save_policy``) plus
``trainer_state.pt`` (optimizer, step, RNG), ``loop_state.json`` (the loop's early-stopping state) and
``checksums.json`` (sha256 of every file + the run id). The loop decides when and which; these hooks only write,
verify, restore and delete one checkpoint.

The trainer state they save and restore is ``vla_bridge.train``'s ``_Trainer`` (``model``, ``opt``, ``gen``,
``cfg`` and ``restore_backbone_``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from vla_bridge.checkpoint import _find_extra, _load_module_strict, _read_extra, save_policy
from vla_bridge.oft import OFTPolicyModel

TRAINER_STATE = "trainer_state.pt"
LOOP_STATE = "loop_state.json"
CHECKSUMS = "checksums.json"


def _checkpoints(out_dir: Path) -> dict[int, Path]:
    return {int(p.name.split("-")[1]): p for p in out_dir.glob("checkpoint-*")
            if p.is_dir() and p.name.split("-")[1].isdigit() and (p / TRAINER_STATE).is_file()}


def _file_hashes(ck: Path) -> dict[str, str]:
    import hashlib

    out = {}
    for f in sorted(ck.rglob("*")):
        if f.is_file() and f.name != CHECKSUMS:
            h = hashlib.sha256()
            with open(f, "rb") as fh:
                for blk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(blk)
            out[str(f.relative_to(ck))] = h.hexdigest()
    return out


def _check_checkpoint(ck: Path, run_id: str) -> str | None:
    """Why checkpoint ``ck`` must not be resumed from (None: its checksums and run id are right)."""
    import json

    try:
        rec = json.loads((ck / CHECKSUMS).read_text())
    except (OSError, ValueError) as e:
        return f"no readable {CHECKSUMS} ({type(e).__name__})"
    if rec.get("run_id") != run_id:
        return "it belongs to another run"
    now = _file_hashes(ck)
    bad = sorted(k for k in set(rec.get("files", {})) | set(now) if rec.get("files", {}).get(k) != now.get(k))
    return f"checksum mismatch in {', '.join(bad[:3])}" if bad else None


def _finite_trainables(model) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in model.parameters() if p.requires_grad)


def _load_trainables_(model: OFTPolicyModel, ckpt: Path) -> None:
    from peft.utils import set_peft_model_state_dict
    from safetensors.torch import load_file

    dev = next(model.parameters()).device
    for kind in ("action_head", "proprio_projector"):
        mod = getattr(model, kind)
        if mod is not None:
            sd = _read_extra(_find_extra(ckpt, kind, None), dev)
            own = mod.state_dict()
            _load_module_strict(mod, {k: v.to(own[k].dtype) if k in own else v for k, v in sd.items()}, kind,
                                assign=False)  # in place: the optimizer already holds these Parameters
    if model.has_lora:
        sd = load_file(str(ckpt / "lora_adapter" / "adapter_model.safetensors"), device=str(dev))
        res = set_peft_model_state_dict(model.vla, sd)
        if getattr(res, "unexpected_keys", None):
            raise ValueError(f"resume: adapter keys not in the model: {res.unexpected_keys[:5]}")


class OFTCheckpoints:
    """The loop's checkpoint hooks (:class:`brainvla_jax.train.run.Checkpoints`) for stage B: ``checkpoint-{step:06d}/``
    in the OpenVLA-OFT layout + ``trainer_state.pt`` (optimizer, step, RNG) + ``loop_state.json`` (the loop's
    early-stopping state) + ``checksums.json`` (sha256 of every file + the run id), written under a temporary
    name and renamed. A checkpoint without ``loop_state.json`` (written before the one loop) restores with a
    fresh early-stopping state."""

    def __init__(self, out: Path, run_id: str, tokenizer, save_kw: dict):
        self.out, self.run_id, self.tokenizer, self.save_kw = out, run_id, tokenizer, save_kw
        self.last: Path | None = None

    def path(self, step: int) -> Path:
        return self.out / f"checkpoint-{step:06d}"

    def label(self, step: int) -> str:
        return self.path(step).name

    def steps(self) -> list[int]:
        return sorted(_checkpoints(self.out))

    def save(self, step: int, tr, meta: dict) -> None:
        import json
        import shutil

        from brainvla_jax import outputs

        ck, dev = self.path(step), next(tr.model.parameters()).device
        with outputs.atomic_write(ck, "checkpoint") as tmp:  # complete (with checksums) before it has its name
            save_policy(tmp, tr.model, self.tokenizer, step=step, **self.save_kw)
            st = {"step": step, "optimizer": tr.opt.state_dict(), "rng_aug": tr.gen.get_state(),
                  "rng_torch": torch.get_rng_state()}
            if dev.type == "cuda":
                st["rng_cuda"] = torch.cuda.get_rng_state(dev)
            if getattr(tr, "probe", None) is not None:
                st["vision_probe"] = {k: v.detach().cpu() for k, v in tr.probe.state_dict().items()}
            torch.save(st, tmp / TRAINER_STATE)
            (tmp / LOOP_STATE).write_text(json.dumps(meta, indent=1))
            (tmp / CHECKSUMS).write_text(json.dumps({"run_id": self.run_id, "files": _file_hashes(tmp)}, indent=1))
            if ck.is_dir() and not ck.is_symlink():
                shutil.rmtree(ck)  # an earlier save of this same step of this run
        self.last = ck

    def delete(self, step: int) -> None:
        import shutil

        shutil.rmtree(self.path(step))

    def restore(self, step: int, tr) -> tuple[Any, dict]:
        import json

        from brainvla_jax.train.run import Rejected

        ck, model = self.path(step), tr.model
        why = _check_checkpoint(ck, self.run_id)
        if why is not None:
            raise Rejected(why)
        dev = next(model.parameters()).device
        if tr.cfg.full_backbone:
            tr.restore_backbone_(ck)
        _load_trainables_(model, ck)
        st = torch.load(ck / TRAINER_STATE, map_location="cpu", weights_only=True)
        if not _finite_trainables(model):
            raise Rejected("non-finite weights")
        probe = getattr(tr, "probe", None)
        if probe is not None:
            if "vision_probe" not in st:
                raise Rejected("no vision probe in trainer_state.pt (saved by a run without one)")
            probe.load_state_dict(st["vision_probe"])
        tr.opt.load_state_dict(st["optimizer"])
        tr.gen.set_state(st["rng_aug"])
        torch.set_rng_state(st["rng_torch"])
        if dev.type == "cuda" and "rng_cuda" in st:
            torch.cuda.set_rng_state(st["rng_cuda"], dev)
        meta = json.loads((ck / LOOP_STATE).read_text()) if (ck / LOOP_STATE).is_file() else {}
        return tr, {**meta, "run_id": self.run_id}
