"""Stage B: LoRA adaptation of the OpenVLA-OFT policy (language-conditioned) on rendered store frames, and loading
the trained policy back. The torch half lives in :mod:`vla_bridge` (imported inside the functions).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax import datasets


def _vla_config(cfg, store: EpisodeStore):
    from vla_bridge.config import get_config

    A = datasets.get_dataset(store.dataset).action_dim
    return get_config(cfg.vla, action_dim=A, proprio_dim=A, image_size=cfg.obs_size)


def scene_state(arrays: dict, norm: tuple | None = None) -> np.ndarray:
    """(ours) float32 [n, S] scene state of samples for stage B's vision probe: the mocap positions (D1: active
    item and target; D2: the two target markers; metres) then the joints, z-scored with ``norm`` = (mean, std)."""
    x = np.concatenate([np.asarray(arrays["mocap_pos"]).reshape(len(arrays["qpos"]), -1),
                        np.asarray(arrays["qpos"])], 1).astype(np.float32)
    return x if norm is None else ((x - norm[0]) / norm[1]).astype(np.float32)


def scene_state_norm(store: EpisodeStore, n: int = 4096) -> tuple:
    """(mean, std) of :func:`scene_state` over up to ``n`` training samples (a fixed draw); a constant
    coordinate gets std 1 (it then reads 0)."""
    from brainvla_jax.data.samples import StoreSampler

    sampler = StoreSampler(store, "train", 1)
    idx = np.sort(np.random.default_rng(2024).choice(len(sampler), min(n, len(sampler)), replace=False))
    x = scene_state(sampler.arrays(idx, ("qpos", "mocap_pos")))
    sd = x.std(0)
    return x.mean(0), np.where(sd > 1e-6, sd, 1.0).astype(np.float32)


def stage_b_batches(store: EpisodeStore, batch_size: int, seed: int = 0, fraction: float = 1.0, cfg=None,
                    split: str = "train", crop: bool = False, fraction_seed: int | None = None,
                    with_state: bool = False):
    """``batch_fn(step)`` for stage B: full GT frames (stage B crops them at random; ``crop=True``: the
    evaluation's centre crop), raw proprio, raw action chunks and the segment/trial instruction strings.
    ``fraction``/``fraction_seed``: the training episodes kept (``data.samples.keep_episodes``).
    ``with_state``: also ``state``, the z-scored :func:`scene_state` the vision probe regresses.
    ``cfg.stage_b_holds``: the samples are every scored bin, the holds no instruction covers on the empty one."""
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import StoreSampler
    from brainvla_jax.envs.sim import FrameRenderer

    holds = bool(getattr(cfg, "stage_b_holds", False))  # also the uninstructed holds, on "" (PipelineConfig)
    sampler = StoreSampler(store, split, batch_size, seed=seed, fraction=fraction, subset_seed=fraction_seed,
                           require_instruction=not holds)
    frames = FrameRenderer(datasets.store_env(store, cfg), crop=crop)
    table = instr.instructions(store.dataset)

    def strings(ids) -> list[str]:
        return instr.instruction_texts(table, ids)  # -1: a hold, no task instruction: ""

    names = ("pose", "chunk", "instruction_id", "qpos", "mocap_pos")
    norm = scene_state_norm(store) if with_state else None
    pool_n = 0 if cfg is None else int(getattr(cfg, "stage_b_pool", 0) or 0)
    if pool_n > 0:
        # (ours) a fixed pool of pre-rendered samples (rendered 64 at a time), batches drawn from it per step
        idx = np.random.default_rng([seed, 12345]).choice(len(sampler), min(pool_n, len(sampler)), replace=False)
        pool = sampler.arrays(np.sort(idx), names)
        imgs = [np.asarray(frames(pool["qpos"][i:i + 64], pool["mocap_pos"][i:i + 64]))
                for i in range(0, len(idx), 64)]
        pool["images"] = np.concatenate(imgs)
        if norm is not None:
            pool["state"] = scene_state(pool, norm)

        def batch_fn(step: int) -> dict:
            k = np.random.default_rng([seed, int(step)]).integers(0, len(pool["images"]), batch_size)
            out = dict(images=pool["images"][k], proprio=pool["pose"][k].astype(np.float32),
                       actions=pool["chunk"][k].astype(np.float32),
                       instructions=strings(pool["instruction_id"][k]))
            return out if norm is None else {**out, "state": pool["state"][k]}

        return batch_fn

    def batch_fn(step: int) -> dict:
        b = sampler.batch(step, with_tokens=False, names=names)
        out = dict(images=frames(b["qpos"], b["mocap_pos"]), proprio=b["pose"].astype(np.float32),
                   actions=b["chunk"].astype(np.float32), instructions=strings(b["instruction_id"]))
        return out if norm is None else {**out, "state": scene_state(b, norm)}

    return batch_fn


def train_policy(cfg, store_path, out, base=None, steps=None, lora=True, resume=False, progress=True,
                 fraction: float = 1.0, force: bool = False, fraction_seed: int | None = None):
    """`brainvla train-policy` (stage B). Tiny presets start from a randomly initialised policy of the real
    architecture; paper presets load a local OpenVLA-7B directory (``base``). ``fraction``/``fraction_seed``:
    train on the episodes ``data.samples.keep_episodes`` keeps (the fingerprint records both)."""
    from vla_bridge import stages
    from brainvla_jax.train import rundir
    from vla_bridge.train import StageBConfig, train_stage_b

    store = EpisodeStore(store_path)
    n_steps = rundir.count(steps, cfg.stage_b_steps)
    dev = stages.default_device()
    model, tok = stages.initial_policy(_vla_config(cfg, store), base, dev)
    scfg = StageBConfig(steps=n_steps, batch_size=cfg.stage_b_batch, lr=cfg.stage_b_lr,
                        lora=lora, full_backbone=lora and cfg.stage_b_backbone == "full", loss=cfg.stage_b_loss,
                        save_every=min(cfg.ckpt_every, n_steps), vision_probe=cfg.stage_b_vision_probe,
                        lr_schedule=cfg.stage_b_lr_schedule, instruction_dropout=cfg.stage_b_instruction_dropout,
                        bf16=dev.type == "cuda", dataset_name=f"brainvla_{store.dataset}")
    eval_fn = None
    if cfg.stage_b_eval_batches:
        # (ours) early stopping on validation: teacher-forced L1/R² on fixed batches of each split
        evb = {}
        for k, split in enumerate(("train", "val", "test")):
            try:
                import dataclasses as _dc

                bf = stage_b_batches(store, scfg.batch_size, seed=100 + k, cfg=_dc.replace(cfg, stage_b_pool=0),
                                     split=split, crop=True)
            except ValueError:
                continue  # a split without samples
            evb[split] = [bf(i) for i in range(cfg.stage_b_eval_batches)]
        if "val" in evb:
            eval_fn = stages.stage_b_eval_fn(tok, store.stats, evb)
    inputs = dict(preset=rundir.config_without(cfg, "stage_b_steps"), data=rundir.store_identity(store),
                  fraction=fraction, **({} if fraction_seed is None else {"fraction_seed": fraction_seed}))
    batches = stage_b_batches(store, scfg.batch_size, fraction=fraction, cfg=cfg, fraction_seed=fraction_seed,
                              with_state=scfg.vision_probe > 0)
    res = train_stage_b(model, tok, batches, store.stats, out, scfg,
                        resume=resume, base_dir=base, progress=progress, eval_fn=eval_fn,
                        patience=cfg.stage_b_patience, inputs=inputs, force=force)
    final = Path(out) / "final"
    if res["best_checkpoint"] is not None:
        _link_final(Path(res["best_checkpoint"]), final)
    store.close()
    return res


def _link_final(ck: Path, final: Path):
    """Point ``final`` at the last checkpoint: a *relative* symlink (the run directory can be moved), swapped
    in atomically; a copy where links fail."""
    import os
    import shutil

    from brainvla_jax import outputs

    tmp = outputs.temp_name(final)
    try:
        os.symlink(os.path.relpath(ck.resolve(), final.parent.resolve()), tmp, target_is_directory=True)
    except OSError:
        shutil.copytree(ck, tmp)
    if final.is_dir() and not final.is_symlink():
        shutil.rmtree(final)
    os.replace(tmp, final)


def trained_preset(policy_dir) -> dict | None:
    """The preset a stage-B run trained with: its ``record.json`` preset fields (fields at their default that
    records omit are absent); None without a record (a directory not written by :func:`train_policy`).
    ``policy_dir``: the run directory or its ``final`` / a checkpoint inside it."""
    import json

    from brainvla_jax.train.rundir import RECORD_FILE

    d = Path(policy_dir)
    for rec in (d / RECORD_FILE, d.parent / RECORD_FILE):
        if rec.is_file():
            try:
                preset = json.loads(rec.read_text()).get("config", {}).get("inputs", {}).get("preset", {})
                return dict(preset)
            except (ValueError, AttributeError, TypeError) as exc:  # cut short, hand-edited, or not a run record
                raise ValueError(f"{rec}: the stage-B run record is not a readable run record ({exc}), so the "
                                 "camera the policy trained on is unknown (and whether it trained on the holds); "
                                 "restore it from a copy of the run, or train the policy again (brainvla "
                                 "train-policy)") from exc
    return None


def trained_camera(policy_dir) -> str | None:
    """The scene camera a stage-B run trained on (:func:`trained_preset`'s ``camera``; "front" when the field is
    absent: the default, which records omit); None without a record."""
    preset = trained_preset(policy_dir)
    return None if preset is None else str(preset.get("camera", "front"))


def trained_on_holds(policy_dir) -> bool:
    """Whether a stage-B run also trained on the uninstructed holds, on the empty instruction
    (``PipelineConfig.stage_b_holds``; False without a record or when the record omits it)."""
    return bool((trained_preset(policy_dir) or {}).get("stage_b_holds", False))


def check_camera(cfg, policy_dir, where: str) -> None:
    """Fail loudly when ``cfg`` would show the policy frames of another camera than it was trained on."""
    cam = trained_camera(policy_dir)
    if cam is not None and cam != cfg.camera:
        raise ValueError(f"{where}: the stage-B policy {policy_dir} was trained on the {cam!r} camera but the "
                         f"config ({cfg.name}) renders {cfg.camera!r}; use the preset it was trained with or "
                         f"dataclasses.replace(cfg, camera={cam!r}).")


def load_trained_policy(policy_dir, store: EpisodeStore, conditioning="auto", cfg=None):
    """A frozen :class:`vla_bridge.policy.TorchVLAPolicy` from a stage B directory (its ``final`` if present).
    ``cfg``: the pipeline config whose frames the policy will see; refused (:func:`check_camera`) when its
    camera is not the one the policy was trained on. ``policy.empty_holds``: :func:`trained_on_holds`."""
    from vla_bridge import stages

    if cfg is not None:
        check_camera(cfg, policy_dir, "load_trained_policy")
    policy = stages.load_frozen_policy(policy_dir, store.stats, {"h1": "d1", "m2": "d2"}[store.dataset], conditioning)
    policy.empty_holds = trained_on_holds(policy_dir)  # the oracle's instruction in the holds (causal_rollout)
    return policy
