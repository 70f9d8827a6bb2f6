"""``TorchVLAPolicy``: the OpenVLA-OFT policy behind the JAX ``Policy`` protocol (``brainvla_jax.policy``).

``infer(obs)`` takes a batched ``Observation`` (JAX arrays, numpy or torch): image uint8 [B, 224, 224, 3],
proprio float [B, P] raw, latents [B, 38, D] or None, instruction_ids int [B] or None; it normalises proprio
(``bounds_q99``), runs the policy conditioned either on the neural latents (fixed-slot prompt) or on the
instruction (stage-B prompt, "oracle"), un-normalises the chunk and returns a JAX float32 [B, chunk, A] array in
raw units on the policy's device (DLPack both ways).

Normalisation (spec, ``bounds_q99``; applied where the statistics' ``mask`` is True, identity elsewhere as OFT
does): ``x_n = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)``; inverse
``x = 0.5 (x_n + 1)(q99 - q01 + 1e-8) + q01``. Written here in torch because ``brainvla_jax.data.normalize``
(the JAX side's copy) did not exist when this module was written; both follow the same formula.

On a GPU shared with JAX set ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` before JAX initialises.
"""

from __future__ import annotations

from typing import Any, Literal, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from vla_bridge.dlpack import to_torch, torch_to_jax
from vla_bridge.oft import OFTPolicyModel, PromptBatch, build_prompt_batch, fixed_slot_batch
from vla_bridge.prismatic import preprocess_images
from vla_bridge.tokenizer import PromptTokenizer, stage_b_prompt_ids

EPS = 1e-8
Conditioning = Literal["auto", "instruction", "neural"]


# ---------------------------------------------------------------------------------------------------------------
# bounds_q99 normalisation (torch)

def select_statistics(stats: Mapping, dataset_key: str | None = None) -> Mapping:
    """One dataset's entry {action: {...}, proprio: {...}} of a ``dataset_statistics.json`` dict (or the entry)."""
    if "action" in stats:
        return stats
    if dataset_key is not None:
        if dataset_key not in stats:
            raise ValueError(f"dataset statistics have no {dataset_key!r}; available: {', '.join(stats)}.")
        return stats[dataset_key]
    if len(stats) != 1:
        raise ValueError(f"dataset statistics hold several datasets ({', '.join(stats)}); pass dataset_key=.")
    return next(iter(stats.values()))


class BoundsQ99:
    """Per-dimension ``bounds_q99`` normaliser of one quantity (q01, q99, mask as float tensors [D])."""

    def __init__(self, entry: Mapping, name: str = "action"):
        try:
            q01, q99 = np.asarray(entry["q01"], np.float64), np.asarray(entry["q99"], np.float64)
        except (KeyError, TypeError) as e:
            raise ValueError(f"{name} statistics need q01 and q99 lists, got keys {list(entry)}.") from e
        if q01.shape != q99.shape or q01.ndim != 1:
            raise ValueError(f"{name} statistics: q01 {q01.shape} and q99 {q99.shape} must be equal 1-D shapes.")
        mask = np.asarray(entry.get("mask", [True] * len(q01)), bool)
        self.q01 = torch.tensor(q01, dtype=torch.float32)
        self.q99 = torch.tensor(q99, dtype=torch.float32)
        self.mask = torch.tensor(mask)
        self.dim, self.name = len(q01), name
        self._cache: dict = {}

    def _check(self, x: torch.Tensor):
        if x.shape[-1] != self.dim:
            raise ValueError(f"{self.name}: expected last dim {self.dim} (statistics), got shape {tuple(x.shape)}.")

    def _p(self, x):
        key = (x.device, x.dtype)  # cached per device: no host->device copy per call (CUDA-graph capturable)
        if key not in self._cache:
            self._cache[key] = (self.q01.to(x.device, x.dtype), self.q99.to(x.device, x.dtype),
                                self.mask.to(x.device))
        return self._cache[key]

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        q01, q99, m = self._p(x)
        xn = torch.clamp(2 * (x - q01) / (q99 - q01 + EPS) - 1, -1, 1)
        return torch.where(m, xn, x)

    def unnormalize(self, xn: torch.Tensor) -> torch.Tensor:
        self._check(xn)
        q01, q99, m = self._p(xn)
        return torch.where(m, 0.5 * (xn + 1) * (q99 - q01 + EPS) + q01, xn)


# ---------------------------------------------------------------------------------------------------------------

def _instruction_table(instructions) -> tuple[str, ...] | None:
    if instructions is None:
        return None
    if isinstance(instructions, str):
        from brainvla_jax.data.instructions import instructions as by_dataset

        return tuple(by_dataset(instructions))
    return tuple(instructions)


class TorchVLAPolicy:
    """The OFT policy as a batched ``Policy`` (``chunk``, ``action_dim``, ``infer``).

    model: an :class:`OFTPolicyModel` already on its device (frozen here: eval mode, no grads, unless
    ``freeze=False``); tokenizer: its prompt tokenizer; stats: ``dataset_statistics.json`` dict (or one
    entry; ``dataset_key`` picks one); instructions: id → string table (a sequence, or "d1"/"d2" for the
    paper's tables) for ``obs.instruction_ids``; image_crop: "none" when observations are already the model's
    view (the env's ``observation_transform`` crops 90 %), "center" to apply OFT's evaluation centre crop here;
    conditioning: "auto" uses latents when present, else instruction ids; autocast: bf16 autocast on CUDA.
    """

    def __init__(self, model: OFTPolicyModel, tokenizer: PromptTokenizer, stats: Mapping, *,
                 instructions: Sequence[str] | str | None = None, dataset_key: str | None = None,
                 image_crop: Literal["none", "center"] = "none", conditioning: Conditioning = "auto",
                 autocast: bool = True, freeze: bool = True, action_loss: Literal["l1", "mse"] = "l1"):
        if image_crop not in ("none", "center"):
            raise ValueError(f"image_crop must be 'none' or 'center', got {image_crop!r}.")
        if conditioning not in ("auto", "instruction", "neural"):
            raise ValueError(f"conditioning must be 'auto', 'instruction' or 'neural', got {conditioning!r}.")
        self.model, self.tokenizer, self.cfg = model, tokenizer, model.cfg
        entry = select_statistics(stats, dataset_key)
        self.action_norm = BoundsQ99(entry["action"], "action")
        if self.action_norm.dim != self.cfg.action_dim:
            raise ValueError(f"action statistics have {self.action_norm.dim} dims, the policy {self.cfg.action_dim}.")
        self.proprio_norm = None
        if self.cfg.use_proprio:
            if "proprio" not in entry:
                raise ValueError("the policy uses proprio but the statistics have no 'proprio' entry.")
            self.proprio_norm = BoundsQ99(entry["proprio"], "proprio")
            if self.proprio_norm.dim != self.cfg.proprio_dim:
                raise ValueError(f"proprio statistics have {self.proprio_norm.dim} dims, the policy "
                                 f"{self.cfg.proprio_dim}.")
        self.instructions = _instruction_table(instructions)
        # the oracle rollout gives a policy trained on the holds (PipelineConfig.stage_b_holds) the empty
        # instruction there (brainvla_jax.rollout.pack_episodes); set by the loader from the run's record
        self.empty_holds = False
        if action_loss not in ("l1", "mse"):
            raise ValueError(f"action_loss must be 'l1' or 'mse', got {action_loss!r}.")
        # stage C's action loss: the objective the policy was trained with (L1, the paper; MSE, tiny presets)
        self.action_loss = action_loss
        self.image_crop, self.conditioning, self.autocast = image_crop, conditioning, autocast
        self.chunk, self.action_dim = self.cfg.chunk, self.cfg.action_dim
        self._prompt_cache: dict[str, list[int]] = {}
        if freeze:
            model.eval()
            model.requires_grad_(False)

    # plumbing -----------------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _autocast(self):
        on = self.autocast and self.device.type == "cuda"
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=on) if on else torch.autocast("cpu", enabled=False)

    def pixels(self, images: Any) -> torch.Tensor:
        """uint8 [B, H, W, 3] (any array type) -> normalised pixels [B·n, 6, S, S] on the policy device."""
        img = to_torch(images, device=self.device)
        return preprocess_images(img, self.cfg.image_size, crop=self.image_crop)

    @torch.no_grad()
    def vision_tokens(self, images: Any, chunk: int = 64) -> torch.Tensor:
        """The frozen policy's projected patch tokens of uint8 images [B, H, W, 3] -> [B, n_patches·n_images, D]
        on the policy device (``chunk`` observations at a time), for ``vision=`` of :meth:`predict` and
        :meth:`action_loss_and_grad`: with a frozen policy they are a function of the image alone, so a fixed
        set of frames (stage C's pool and validation batches) runs its vision backbone once (ours)."""
        n = len(images)
        out = []
        for i in range(0, n, chunk):
            with self._autocast():
                out.append(self.model.vision_tokens(self.pixels(images[i:i + chunk])))
        return torch.cat(out) if out else torch.empty(0)

    def normalize_proprio(self, proprio: Any) -> torch.Tensor:
        return self.proprio_norm.normalize(to_torch(proprio, device=self.device, dtype=torch.float32))

    def normalize_actions(self, actions: Any) -> torch.Tensor:
        return self.action_norm.normalize(to_torch(actions, device=self.device, dtype=torch.float32))

    def unnormalize_actions(self, actions_norm: torch.Tensor) -> torch.Tensor:
        return self.action_norm.unnormalize(actions_norm.float())

    def instruction_prompts(self, instructions: Sequence[str]) -> PromptBatch:
        ids = []
        for s in instructions:
            if s not in self._prompt_cache:
                self._prompt_cache[s] = stage_b_prompt_ids(self.tokenizer, s)
            ids.append(self._prompt_cache[s])
        return build_prompt_batch(ids, self.cfg).to(self.device)

    def _instruction_strings(self, instruction_ids: Any) -> list[str]:
        if self.instructions is None:
            raise ValueError("observation has instruction_ids but the policy has no instruction table; pass "
                             "instructions=('d1' | 'd2' | a list of strings) to TorchVLAPolicy.")
        ids = np.asarray(to_torch(instruction_ids).cpu()).reshape(-1)
        bad = [int(i) for i in ids if not (-1 <= int(i) < len(self.instructions))]
        if bad:
            raise ValueError(f"instruction ids {bad} outside the table of {len(self.instructions)} instructions "
                             "(-1: no instruction, the empty prompt).")
        # -1 (the stores' "no task instruction"): the empty instruction, what a stage-B policy trained on the
        # holds (PipelineConfig.stage_b_holds) saw there
        from brainvla_jax.data.instructions import instruction_texts

        return instruction_texts(self.instructions, ids)

    # inference -------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, images: Any, proprio: Any, *, instructions: Sequence[str] | None = None,
                latents: Any = None, vision: torch.Tensor | None = None) -> torch.Tensor:
        """Raw action chunk float32 [B, chunk, A] (torch) from raw inputs; exactly one conditioning.
        vision: :meth:`vision_tokens` of ``images`` computed earlier (then ``images`` is not read; may be None)."""
        if (instructions is None) == (latents is None):
            raise ValueError("predict: pass exactly one of instructions= (stage B / oracle) or latents= (neural).")
        px = None if vision is not None else self.pixels(images)
        b = len(vision) if vision is not None else px.shape[0] // self.cfg.n_images
        pn = self.normalize_proprio(proprio) if self.cfg.use_proprio else None
        if latents is not None:
            z = to_torch(latents, device=self.device)
            prompt = fixed_slot_batch(self.tokenizer, b, self.cfg).to(self.device)
        else:
            if len(instructions) != b:
                raise ValueError(f"got {len(instructions)} instructions for {b} observations.")
            z, prompt = None, self.instruction_prompts(instructions)
        with self._autocast():
            a_n = self.model(px, prompt, pn, z, patches=vision)
        return self.unnormalize_actions(a_n)

    def infer(self, obs) -> "Any":
        """``Policy.infer``: Observation -> JAX float32 [B, chunk, A] raw actions (same device as the policy)."""
        use_neural = {"auto": obs.latents is not None, "neural": True, "instruction": False}[self.conditioning]
        if use_neural:
            if obs.latents is None:
                raise ValueError("conditioning='neural' but obs.latents is None.")
            out = self.predict(obs.image, obs.proprio, latents=obs.latents)
        else:
            if obs.instruction_ids is None:
                raise ValueError("observation has neither latents nor instruction_ids; set one (neural or "
                                 "instruction conditioning).")
            out = self.predict(obs.image, obs.proprio, instructions=self._instruction_strings(obs.instruction_ids))
        return torch_to_jax(out.float().contiguous())

    # stage C ---------------------------------------------------------------------------------------------------
    def action_loss_and_grad(self, z: Any, images: Any, proprio_norm: Any, actions_norm: Any,
                             vision: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """L1 (``action_loss="mse"``: MSE) action loss of the frozen policy conditioned on neural slots ``z`` and its gradient w.r.t. ``z``.

        z [B, 38, D] (JAX/torch; any float dtype), images uint8 [B, H, W, 3], proprio_norm [B, P] and
        actions_norm [B, chunk, A] normalised. Returns (loss scalar float32, dL/dz with z's shape and dtype).
        Only ``z`` receives a gradient (policy parameters are frozen; torch.autograd.grad touches no .grad).
        vision: :meth:`vision_tokens` of ``images`` computed earlier (then ``images`` is not read).
        """
        zt = to_torch(z, device=self.device).detach()
        if not zt.is_floating_point():
            raise ValueError(f"z must be floating point, got {zt.dtype}.")
        zt = zt.clone().requires_grad_(True)  # own buffer: JAX's memory is never written by autograd
        px = None if vision is not None else self.pixels(images)
        b = zt.shape[0]
        pn = to_torch(proprio_norm, device=self.device, dtype=torch.float32) if self.cfg.use_proprio else None
        an = to_torch(actions_norm, device=self.device, dtype=torch.float32)
        if an.shape != (b, self.cfg.chunk, self.cfg.action_dim):
            raise ValueError(f"actions_norm: expected [{b}, {self.cfg.chunk}, {self.cfg.action_dim}], got "
                             f"{tuple(an.shape)}.")
        prompt = fixed_slot_batch(self.tokenizer, b, self.cfg).to(self.device)
        with torch.enable_grad(), self._autocast():
            pred = self.model(px, prompt, pn, zt, patches=vision)
        dt = torch.promote_types(pred.dtype, torch.float32)  # float32 for bf16, float64 kept (gradient checks)
        lf = F.mse_loss if self.action_loss == "mse" else F.l1_loss
        loss = lf(pred.to(dt), an.to(dt))
        (dz,) = torch.autograd.grad(loss, zt)
        return loss.detach(), dz

    # alignment targets -----------------------------------------------------------------------------------------
    def language_targets(self, instructions: Sequence[str] | None = None,
                         target: Literal["token_mean", "contextual_whitened"] = "token_mean"):
        """JAX float32 [N, D]: the alignment targets of the instructions (default: the whole table).

        ``"token_mean"`` (the paper): masked-mean frozen token embeddings. ``"contextual_whitened"`` (ours, tiny
        presets): masked-mean last hidden states of the frozen LLM (order-sensitive), ZCA-whitened over the
        instructions passed (``brainvla_jax.align.whiten_targets``) — pass the dataset's whole table, so training
        and retrieval see the same targets. docs/method.md "Why retrieval was low" has the measurements.
        """
        strs = list(instructions) if instructions is not None else list(self.instructions or ())
        if not strs:
            raise ValueError("language_targets: no instructions (pass them or construct with instructions=).")
        if target == "token_mean":
            return torch_to_jax(self.model.language_embeddings(self.tokenizer, strs).contiguous())
        if target == "contextual_whitened":
            from brainvla_jax.align import whiten_targets

            return whiten_targets(torch_to_jax(
                self.model.contextual_language_embeddings(self.tokenizer, strs).contiguous()))
        raise ValueError(f"language_targets: target must be 'token_mean' (the paper) or 'contextual_whitened' "
                         f"(tiny presets), got {target!r}.")
