"""Stage B (LoRA adaptation of the OFT policy, torch) and stage C (JAX encoder ⇄ DLPack ⇄ frozen torch policy).

Stage B (paper "VLA Adaptation Details"): peft LoRA r 32, α 16, dropout 0 on every Linear of the backbone + both
patch-embed convs; trainable = LoRA + action head + proprio projector (``lora=False``: frozen backbone + heads);
AdamW lr 5e-4 constant (torch defaults otherwise, as OFT), batch 8, L1 on normalised action chunks, bf16
autocast on CUDA, OFT's image augmentation (random 90 % crop + brightness/contrast/saturation/hue).
Training runs through the one loop (:func:`brainvla_jax.train.run.run_loop`, which owns resume, logs, early
stopping and which checkpoints exist) with a host-side step (the torch optimizer step) and the OFT checkpoint
hooks :class:`OFTCheckpoints`: every ``save_every`` steps ``checkpoint-{step:06d}/`` (the newest
``keep_checkpoints`` and the best-evaluated one are kept) in the OFT layout plus
``trainer_state.pt`` (optimizer, step, RNG), ``loop_state.json`` (early-stopping state) and ``checksums.json``
(sha256 of every file + the run id), written under a temporary name and renamed; the output directory records
the run fingerprint (``brainvla_jax.train.rundir``): another run's directory is refused, and ``resume=True``
continues from the newest checkpoint of this run whose checksums match and whose weights load and are finite
(skipped ones are reported); CSV logs ``log.csv`` and ``eval.csv``; tqdm bar.

Batches come from ``batch_fn(step) -> dict``:
    images        uint8 [B, H, W, 3]   torch, numpy or JAX (DLPack)  — full frames when ``image_crop="random"``
    proprio       float [B, P] raw  (or ``proprio_norm`` already normalised)
    actions       float [B, chunk, A] raw  (or ``actions_norm``)
    instructions  list[str] of length B
    state         float [B, S] z-scored scene state (only with ``StageBConfig.vision_probe`` > 0; ours, tiny presets)

Stage C: :func:`stage_c_step` — JAX encoder forward under ``jax.vjp`` → Z [B, 38, D] → DLPack → frozen policy,
L1 loss, backward to dL/dZ → DLPack → JAX pullback (+ λ_align × alignment gradient, through the same vjp) →
optax update. :func:`make_stage_c_step` is the same step with both JAX halves jitted once;
``brainvla_jax.stages.encoder`` wraps it as a step of the one loop (``run_loop``), like stage B's torch step.

JAX and torch on one GPU: set ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` (or ``XLA_PYTHON_CLIENT_MEM_FRACTION``)
before JAX initialises, or JAX takes 75 % of the memory the 7B policy needs.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Literal, Mapping

import torch
import torch.nn.functional as F

from brainvla_jax.config import OMIT_AT_DEFAULT
from vla_bridge.checkpoint import RootWeights
from vla_bridge.dlpack import to_torch, torch_to_jax
from vla_bridge.oft_checkpoints import CHECKSUMS, LOOP_STATE, TRAINER_STATE, OFTCheckpoints  # noqa: F401
from vla_bridge.oft import OFTPolicyModel, apply_lora, drop_instructions, stage_b_batch, trainable_parameter_count
from vla_bridge.policy import BoundsQ99, TorchVLAPolicy, select_statistics
from vla_bridge.prismatic import preprocess_images
from vla_bridge.tokenizer import PromptTokenizer

#: Batch entries read by the torch policy in stage C; the encoder / alignment functions get the rest.
TORCH_KEYS = ("images", "proprio", "actions", "proprio_norm", "actions_norm", "instructions", "vision")


@dataclass(frozen=True)
class StageBConfig:
    """Stage-B hyper-parameters (paper defaults). ``image_crop``: "random" = OFT's random 90 % crop of full
    frames; "none" if the frames are already cropped (then only the colour jitter is applied when augment)."""

    steps: int = 50_000
    batch_size: int = 8
    lr: float = 5e-4
    weight_decay: float = 0.01
    lora: bool = True
    augment: bool = True
    image_crop: Literal["random", "none"] = "random"
    bf16: bool = True
    save_every: int = 5_000
    log_every: int = 10
    seed: int = 7
    checkpoint_root: RootWeights | Literal["auto"] = "auto"
    dataset_name: str = "brainvla"
    # (ours, tiny presets) train every backbone weight instead of LoRA: a random tiny backbone has no pretrained
    # knowledge for LoRA to preserve, and LoRA on random weights leaves its language pathway weak (docs/method.md)
    full_backbone: bool = False
    # "l1": OFT's L1 on normalised actions (the paper). "mse" (ours, tiny presets): mostly-zero velocities pull an
    # L1 model that cannot yet tell holding from moving to the conditional median 0 (R² 0); MSE's conditional
    # mean is informative from the start (docs/method.md, "L1 vs MSE")
    loss: Literal["l1", "mse"] = "l1"
    # the newest checkpoints kept on disk (the best-evaluated one is kept besides; None: every checkpoint). Each
    # holds the trainables and the optimizer state, plus the whole model where no base directory is referenced
    # (``checkpoint_root``): all of a 1,500-step tiny run's were 533 MB
    keep_checkpoints: int | None = 3
    # (ours, tiny presets) weight of the vision probe's loss: a linear read-out of the projected patch tokens
    # regresses the batch's scene state (``batch["state"]``, z-scored: item/target positions and joints) beside
    # the action loss. A random tiny ViT trained by the action loss alone learns to ignore the frames (shuffling
    # them changed no prediction; docs/method.md, "the tiny policies ignored their frames"); the paper's pretrained
    # SigLIP/DINOv2 features carry this spatial information. 0 = the paper's recipe (no probe).
    vision_probe: float = 0.0
    # "constant": OFT's constant learning rate (the paper). "cosine" (ours, tiny presets): cosine decay from ``lr``
    # to 0.1·lr over ``steps`` — a function of the step alone, so a resumed run continues it exactly
    lr_schedule: Literal["constant", "cosine"] = "constant"
    # (ours) probability that a training sample's instruction is replaced by the empty one (the prompt without
    # instruction words), drawn per sample from (seed, step): the policy must then find the goal in its frame
    # and proprio, as a pretrained VLA would; 0 = the paper (every sample keeps its instruction)
    instruction_dropout: float = field(default=0.0, metadata=OMIT_AT_DEFAULT)

    def __post_init__(self):
        for k in ("steps", "batch_size", "save_every", "log_every"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"StageBConfig.{k} must be >= 1, got {getattr(self, k)!r}.")
        if self.keep_checkpoints is not None and int(self.keep_checkpoints) < 1:
            raise ValueError(f"StageBConfig.keep_checkpoints must be >= 1 or None (keep all), got "
                             f"{self.keep_checkpoints!r}.")
        if self.full_backbone and not self.lora:
            raise ValueError("StageBConfig: full_backbone=True trains the backbone, lora=False freezes it; pick one "
                             "(full_backbone=True with the default lora=True means: no adapters, all weights train).")
        if self.loss not in ("l1", "mse"):
            raise ValueError(f"StageBConfig.loss must be 'l1' or 'mse', got {self.loss!r}.")
        if self.image_crop not in ("random", "none"):
            raise ValueError(f"StageBConfig.image_crop must be 'random' or 'none', got {self.image_crop!r}.")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"StageBConfig.lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}.")
        if not (0.0 <= self.instruction_dropout < 1.0):
            raise ValueError(f"StageBConfig.instruction_dropout must be in [0, 1), got {self.instruction_dropout!r}.")
        if not (math.isfinite(self.vision_probe) and self.vision_probe >= 0):
            raise ValueError(f"StageBConfig.vision_probe must be a finite weight >= 0, got {self.vision_probe!r}.")


def prepare_for_stage_b(model: OFTPolicyModel, *, lora: bool = True, full_backbone: bool = False) -> OFTPolicyModel:
    """Freeze the backbone; add LoRA (``lora=True``) — trainable = LoRA + action head + proprio projector.
    ``full_backbone=True`` (ours, tiny presets): no adapters, every weight trains."""
    if full_backbone:
        if model.has_lora:
            raise ValueError("full_backbone=True but the model has LoRA adapters; build a fresh policy.")
        model.requires_grad_(True)
        return model
    if lora and not model.has_lora:
        apply_lora(model)
    if not lora:
        if model.has_lora:
            raise ValueError("lora=False but the model has LoRA adapters; load it with lora='ignore'.")
        model.vla.requires_grad_(False)
    model.action_head.requires_grad_(True)
    if model.proprio_projector is not None:
        model.proprio_projector.requires_grad_(True)
    return model


def _batch_tensors(batch: Mapping, act_norm: BoundsQ99, prop_norm: BoundsQ99 | None, device, cfg):
    missing = [k for k in ("images", "instructions") if k not in batch]
    if "actions" not in batch and "actions_norm" not in batch:
        missing.append("actions")
    if missing:
        raise ValueError(f"batch_fn returned a dict without {missing}; expected images, proprio, actions, "
                         "instructions (see vla_bridge.train docstring).")
    images = to_torch(batch["images"], device=device)
    if images.dtype != torch.uint8:
        raise ValueError(f"batch images must be uint8 [B, H, W, 3], got {images.dtype}.")
    if "actions_norm" in batch:
        an = to_torch(batch["actions_norm"], device=device, dtype=torch.float32)
    else:
        an = act_norm.normalize(to_torch(batch["actions"], device=device, dtype=torch.float32))
    pn = None
    if cfg.use_proprio:
        if "proprio_norm" in batch:
            pn = to_torch(batch["proprio_norm"], device=device, dtype=torch.float32)
        elif "proprio" in batch:
            pn = prop_norm.normalize(to_torch(batch["proprio"], device=device, dtype=torch.float32))
        else:
            raise ValueError("batch_fn must return proprio (raw) or proprio_norm for a policy with proprio.")
    b = images.shape[0]
    if an.shape != (b, cfg.chunk, cfg.action_dim):
        raise ValueError(f"batch actions: expected [{b}, {cfg.chunk}, {cfg.action_dim}], got {tuple(an.shape)}.")
    if len(batch["instructions"]) != b:
        raise ValueError(f"batch has {b} images but {len(batch['instructions'])} instructions.")
    return images, pn, an, list(batch["instructions"])


class VisionProbe(torch.nn.Module):
    """(ours, tiny presets) Linear read-out of the scene state [B, S] from the projected patch tokens [B, N, D]
    (flattened: a linear map can use where each patch is). Trained beside stage B and discarded afterwards: it is
    not part of the policy, only of the trainer's state (``trainer_state.pt``)."""

    def __init__(self, n_tokens: int, width: int, state_dim: int):
        super().__init__()
        self.linear = torch.nn.Linear(n_tokens * width, state_dim)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.linear(patches.float().flatten(1))


def stage_b_loss(model: OFTPolicyModel, tokenizer: PromptTokenizer, images: torch.Tensor,
                 proprio_norm: torch.Tensor | None, actions_norm: torch.Tensor, instructions, *,
                 crop: str = "random", augment: bool = True, generator=None, autocast: bool = True,
                 loss: str = "l1", probe: VisionProbe | None = None, state: torch.Tensor | None = None,
                 probe_weight: float = 0.0, parts: dict | None = None) -> torch.Tensor:
    """L1 (or, tiny presets, MSE; ours) loss of one stage-B batch (language-conditioned), differentiable w.r.t.
    the trainable parameters; plus ``probe_weight`` × the vision probe's MSE on ``state`` when a probe is given.
    ``parts`` (a dict) receives the two terms as floats ("action", "probe")."""
    dev = images.device
    px = preprocess_images(images, model.cfg.image_size, crop=crop if augment else "none", augment=augment,
                           generator=generator)
    prompt = stage_b_batch(tokenizer, instructions, model.cfg).to(dev)
    on = autocast and dev.type == "cuda"
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=on) if on else torch.autocast("cpu", enabled=False):
        pred = model(px, prompt, proprio_norm, None, return_vision=probe is not None)
    if probe is not None:
        pred, patches = pred
    act = F.mse_loss(pred.float(), actions_norm) if loss == "mse" else F.l1_loss(pred.float(), actions_norm)
    if parts is not None:
        parts["action"] = float(act.detach())
    if probe is None:
        return act
    if state is None or state.shape != (pred.shape[0], probe.linear.out_features):
        got = None if state is None else tuple(state.shape)
        raise ValueError(f"vision probe: expected batch state [B={pred.shape[0]}, {probe.linear.out_features}], "
                         f"got {got}.")
    aux = F.mse_loss(probe(patches), state.float())
    if parts is not None:
        parts["probe"] = float(aux.detach())
    return act + probe_weight * aux


class _Trainer:
    """The mutable torch state stage B's step carries through the loop: model, optimizer, augmentation RNG and
    the last step's loss."""

    def __init__(self, model: OFTPolicyModel, cfg: StageBConfig, probe: VisionProbe | None = None):
        self.model, self.cfg, self.probe = model, cfg, probe
        self.new_optimizer()
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.loss = float("nan")
        self.probe_loss = float("nan")

    def new_optimizer(self):
        params = [p for _, p in self.model.named_parameters() if p.requires_grad]
        if self.probe is not None:
            params += list(self.probe.parameters())
        self.opt = torch.optim.AdamW(params, lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)

    def restore_backbone_(self, ck: Path):
        """full_backbone: the whole backbone trained; load it, then an optimizer over its new Parameters."""
        from vla_bridge.checkpoint import load_backbone_weights_

        dev = next(self.model.parameters()).device
        load_backbone_weights_(self.model.vla, ck, device=dev)
        self.model.backbone.rebuild_rotary_(dev)
        prepare_for_stage_b(self.model, lora=self.cfg.lora, full_backbone=True)
        self.new_optimizer()


def stage_b_lr(cfg: StageBConfig, s: int) -> float:
    """The learning rate of step ``s`` (0-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "constant":
        return float(cfg.lr)
    frac = min(max(s / max(cfg.steps - 1, 1), 0.0), 1.0)
    return float(cfg.lr) * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * frac)))


def _stage_b_step(tokenizer, act_norm, prop_norm, history: list):
    """The loop's step for stage B: one AdamW step of the torch policy on ``batch`` (host-side)."""

    def step(tr: _Trainer, batch, s: int):
        cfg, model = tr.cfg, tr.model
        dev = next(model.parameters()).device
        images, pn, an, instr = _batch_tensors(batch, act_norm, prop_norm, dev, model.cfg)
        instr = drop_instructions(instr, cfg.instruction_dropout, cfg.seed, s)
        state = None if tr.probe is None else to_torch(_batch_state(batch), device=dev, dtype=torch.float32)
        parts: dict = {}
        loss = stage_b_loss(model, tokenizer, images, pn, an, instr, crop=cfg.image_crop, augment=cfg.augment,
                            generator=tr.gen, autocast=cfg.bf16, loss=cfg.loss, probe=tr.probe, state=state,
                            probe_weight=cfg.vision_probe, parts=parts)
        if not math.isfinite(loss.item()):
            raise FloatingPointError(f"stage B loss is {loss.item()} at step {s}; check the batch (NaN in "
                                     "actions/proprio?) or lower the learning rate.")
        tr.opt.zero_grad(set_to_none=True)
        loss.backward()
        for g in tr.opt.param_groups:
            g["lr"] = stage_b_lr(cfg, s)
        tr.opt.step()
        tr.loss = parts["action"]  # the logged loss stays the action loss, with or without a probe
        tr.probe_loss = parts.get("probe", float("nan"))
        history.append((s + 1, tr.loss))
        return tr, {"loss": tr.loss, "batch": images.shape[0]}

    return step


def _batch_state(batch: Mapping):
    """``batch["state"]`` (float [B, S]) for the vision probe, or the error that says where it comes from."""
    state = batch.get("state")
    if state is None or getattr(state, "ndim", 0) != 2:
        raise ValueError("StageBConfig.vision_probe > 0 needs batch['state'] (float [B, S], z-scored scene state) "
                         "from batch_fn; brainvla_jax.stages.policy.stage_b_batches(with_state=True) gives it.")
    return state


def _vision_probe(model: OFTPolicyModel, cfg: StageBConfig, batch_fn) -> VisionProbe | None:
    """The probe for ``cfg.vision_probe > 0`` (its width from the first batch's ``state``), else None."""
    if not cfg.vision_probe:
        return None
    width = int(_batch_state(batch_fn(0)).shape[1])
    mc = model.cfg
    with torch.random.fork_rng(devices=[]):  # its initial weights follow cfg.seed, not the caller's RNG state
        torch.manual_seed(cfg.seed + 1)
        probe = VisionProbe(mc.n_patches * mc.n_images, mc.hidden_size, width)
    return probe.to(next(model.parameters()).device)


def _log_row(cfg: StageBConfig):
    """log.csv's row (step, loss, lr, seconds since the last row, samples/s) from the loop's row."""
    t_last = [time.time()]

    def row(r: dict) -> dict:
        dt, t_last[0] = time.time() - t_last[0], time.time()
        return {"step": r["step"], "loss": f"{r['loss']:.6f}", "lr": f"{stage_b_lr(cfg, r['step'] - 1):.6g}",
                "seconds": f"{dt:.3f}", "samples_per_s": f"{cfg.log_every * r['batch'] / max(dt, 1e-9):.2f}"}

    return row


def train_stage_b(model: OFTPolicyModel, tokenizer: PromptTokenizer, batch_fn: Callable[[int], Mapping],
                  stats: Mapping, out_dir: str | Path, cfg: StageBConfig = StageBConfig(), *,
                  resume: bool = False, base_dir: str | Path | None = None, progress: bool = True,
                  dataset_key: str | None = None, eval_fn: Callable[[OFTPolicyModel], Mapping] | None = None,
                  patience: int | None = None, inputs: Mapping | None = None, force: bool = False) -> dict:
    """Run stage B through the one loop (:func:`brainvla_jax.train.run.run_loop`); returns {"step", "loss" (last
    step), "history": [(step, loss)] of this call, "checkpoint": path, "best_checkpoint", "best_step", "evals"}.

    eval_fn (ours): called on every checkpoint step with the model (in eval mode, no grad) and returns metrics,
    ``"val_loss"`` (lower is better) among them; rows go to ``eval.csv``. The checkpoint with the lowest
    val_loss is ``best_checkpoint``; with ``patience`` training stops after that many evaluations without
    improvement (early stopping on validation, as the paper does for its baselines). A resume restores the
    early-stopping state (best, patience count) and trims log.csv and eval.csv to the resumed step.

    model: a policy on its training device (backbone typically bf16 on GPU; trainable parts are kept float32 —
    peft casts LoRA weights to float32, ours for the heads); stats: dataset statistics (dict as in
    dataset_statistics.json, or one entry) used to normalise proprio/actions and saved with every checkpoint.
    base_dir: the OpenVLA directory the backbone came from; checkpoints then hold adapter + heads only
    (``checkpoint_root="auto"``) and point back to it. Without it the (random) base is saved unmerged.
    inputs: what else identifies the run (the caller's preset, the store's identity...), added to the run
    fingerprint; force: discard the outputs of another (or this) run in ``out_dir`` instead of refusing.
    """
    from brainvla_jax.train import rundir
    from brainvla_jax.train.run import LoopConfig, run_loop

    out = Path(out_dir)
    base = None if base_dir is None else str(Path(base_dir).resolve())
    fp = rundir.fingerprint("stage_b", stage_b=rundir.config_without(cfg, "steps", "save_every", "log_every",
                                                                     "keep_checkpoints"),
                            model=model.cfg, base_dir=base, stats=rundir.digest(stats), dataset_key=dataset_key,
                            inputs=dict(inputs or {}))
    run = rundir.prepare_run_dir(out, fp, resume=resume, force=force, budget={"steps": cfg.steps},
                                 artifacts=("checkpoint-*", "log.csv", "eval.csv", "final"))
    prepare_for_stage_b(model, lora=cfg.lora, full_backbone=cfg.full_backbone)
    for mod in (model.action_head, model.proprio_projector):
        if mod is not None:
            mod.float()
    entry = select_statistics(stats, dataset_key)
    full_stats = stats if "action" not in stats else {cfg.dataset_name: dict(stats)}
    act_norm = BoundsQ99(entry["action"], "action")
    prop_norm = BoundsQ99(entry["proprio"], "proprio") if model.cfg.use_proprio else None
    tr = _Trainer(model, cfg, _vision_probe(model, cfg, batch_fn))
    torch.manual_seed(cfg.seed)
    root = cfg.checkpoint_root
    if root == "auto":
        root = "none" if base_dir is not None else "unmerged"
    ckpts = OFTCheckpoints(out, run.run_id, tokenizer, dict(stats=full_stats, root=root, extra_meta={
        "base_dir": base, "stage_b": asdict(cfg)}))
    evaluate = None
    if eval_fn is not None:
        def evaluate(t: _Trainer) -> dict:
            t.model.eval()
            with torch.no_grad():
                m = dict(eval_fn(t.model))
            t.model.train()
            if "val_loss" not in m:
                raise ValueError(f"eval_fn must return a dict with 'val_loss'; got keys {sorted(m)}.")
            probe = {} if t.probe is None else {"train_probe_mse": t.probe_loss}
            return {"train_loss": t.loss, **probe, **{k: float(v) for k, v in m.items()}}

    loop = LoopConfig(total_steps=cfg.steps, ckpt_every=cfg.save_every, eval_every=cfg.save_every if evaluate else 0,
                      eval_at_end=True, patience=patience if evaluate else None, log_path=str(out / "log.csv"),
                      ckpt_dir=str(out), resume=run.resume, keep=cfg.keep_checkpoints, log_every=cfg.log_every, monitor="val_loss",
                      progress=progress, desc=f"stage B ({trainable_parameter_count(model) / 1e6:.2f}M trainable)")
    history: list = []
    model.train()
    tr, hist = run_loop(tr, _stage_b_step(tokenizer, act_norm, prop_norm, history), batch_fn, loop,
                        eval_fn=evaluate, ckpts=ckpts, run_id=run.run_id, strict_resume=True,
                        eval_log_path=out / "eval.csv", eval_prefix="",
                        log_header=["step", "loss", "lr", "seconds", "samples_per_s"], log_row=_log_row(cfg),
                        report=run.report, where="")
    step = history[-1][0] if history else hist.start_step
    if hist.stopped_early and history and progress:
        print(f"stage B: early stop at step {step} (best val_loss {hist.best_value:.4f} at step {hist.best_step})")
    last = ckpts.last or (ckpts.path(max(ckpts.steps())) if ckpts.steps() else None)
    best = ckpts.path(hist.best_step) if hist.best_step is not None else last
    return {"step": step, "loss": tr.loss, "history": history, "checkpoint": last, "best_checkpoint": best,
            "best_step": hist.best_step, "evals": hist.evals}


# ---------------------------------------------------------------------------------------------------------------
# stage C

def policy_action_loss_and_grad(policy: TorchVLAPolicy, z, images, proprio_norm, actions_norm, vision=None):
    """Torch half of stage C: (L1 loss, dL/dZ) of the frozen policy; see
    :meth:`TorchVLAPolicy.action_loss_and_grad`. The policy must be frozen (eval, no parameter grads)."""
    if policy.model.training or any(p.requires_grad for p in policy.model.parameters()):
        raise ValueError("stage C needs a frozen policy (eval mode, requires_grad False); construct "
                         "TorchVLAPolicy(..., freeze=True).")
    return policy.action_loss_and_grad(z, images, proprio_norm, actions_norm, vision=vision)


def _norm_inputs(policy: TorchVLAPolicy, batch: Mapping):
    pn = batch.get("proprio_norm")
    if pn is None and policy.cfg.use_proprio:
        pn = policy.normalize_proprio(batch["proprio"])
    an = batch.get("actions_norm")
    if an is None:
        an = policy.normalize_actions(batch["actions"])
    return pn, an


def _torch_half(policy, z, batch):
    import jax
    pn, an = _norm_inputs(policy, batch)
    loss_a, dz = policy_action_loss_and_grad(policy, z, batch.get("images"), pn, an, vision=batch.get("vision"))
    dz_j = torch_to_jax(dz.contiguous())
    zdev = next(iter(z.devices()))
    if next(iter(dz_j.devices())) != zdev:
        dz_j = jax.device_put(dz_j, zdev)
    return float(loss_a), dz_j.astype(z.dtype)


def stage_c_step(encoder_apply: Callable, params, opt_state, batch: Mapping, policy: TorchVLAPolicy,
                 align_loss_fn: Callable, lambda_align: float = 0.01, optimizer=None):
    """One stage-C step across the boundary (eager; see :func:`make_stage_c_step` for the jitted version).

    encoder_apply(params, enc_batch) -> Z [B, 38, D] (JAX); align_loss_fn(params, Z, enc_batch) -> scalar (it may
    use learnable parameters in ``params``, e.g. the logit scale), where enc_batch is ``batch`` without the
    torch-side entries :data:`TORCH_KEYS`; batch holds the encoder inputs plus ``images``
    uint8 [B, H, W, 3], ``proprio`` raw [B, P] (or ``proprio_norm``) and ``actions`` raw [B, chunk, A] (or
    ``actions_norm``). optimizer: an optax GradientTransformation. Total loss L = L_action + λ L_align; its
    gradient is one pullback of the encoder vjp with cotangents (dL_action/dZ, λ).
    Returns (params, opt_state, {"loss", "action_loss", "align_loss"}).
    """
    import jax
    import jax.numpy as jnp
    import optax

    if optimizer is None:
        raise ValueError("stage_c_step needs optimizer= (an optax GradientTransformation, e.g. optax.adamw(1e-4)).")
    enc_batch = {k: v for k, v in batch.items() if k not in TORCH_KEYS}

    def fwd(p):
        z = encoder_apply(p, enc_batch)
        return z, align_loss_fn(p, z, enc_batch)

    (z, l_align), pullback = jax.vjp(fwd, params)
    loss_a, dz = _torch_half(policy, z, batch)
    (grads,) = pullback((dz, jnp.asarray(lambda_align, dtype=l_align.dtype)))
    updates, opt_state = optimizer.update(grads, opt_state, params)
    la = float(l_align)
    return optax.apply_updates(params, updates), opt_state, {"loss": loss_a + lambda_align * la,
                                                             "action_loss": loss_a, "align_loss": la}


def make_stage_c_step(encoder_apply: Callable, align_loss_fn: Callable, optimizer, policy: TorchVLAPolicy,
                      lambda_align: float = 0.01):
    """``step(params, opt_state, batch) -> (params, opt_state, metrics)``: :func:`stage_c_step` with the JAX
    forward (returning the vjp closure as a pytree) and the pullback + optax update each jitted once.

    ``batch`` entries used by the encoder must have static shapes (bucketed tokens) to avoid recompiles; the
    torch-side entries (images, proprio, actions) are read outside jit.
    """
    import jax
    import jax.numpy as jnp
    import optax

    @jax.jit
    def fwd(params, enc_batch):
        def f(p):
            z = encoder_apply(p, enc_batch)
            return z, align_loss_fn(p, z, enc_batch)

        (z, l_align), pullback = jax.vjp(f, params)
        return z, l_align, pullback

    @jax.jit
    def bwd(params, opt_state, pullback, dz, l_align):
        (grads,) = pullback((dz, jnp.asarray(lambda_align, dtype=l_align.dtype)))
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    dev = jax.devices()[0]  # a fresh state is uncommitted, the step's outputs are not: fwd/bwd compiled twice

    def step(params, opt_state, batch):
        params, opt_state = jax.device_put((params, opt_state), dev)  # (≈ 6 s of XLA:CPU per stage C)
        enc_batch = {k: v for k, v in batch.items() if k not in TORCH_KEYS}
        z, l_align, pullback = fwd(params, enc_batch)
        loss_a, dz = _torch_half(policy, z, batch)
        params, opt_state = bwd(params, opt_state, pullback, dz, l_align)
        la = float(l_align)
        return params, opt_state, {"loss": loss_a + lambda_align * la, "action_loss": loss_a, "align_loss": la}

    step.fwd, step.bwd = fwd, bwd
    return step
