"""Stage C: the spike encoder (contrastive alignment + action loss through the frozen torch policy), loading it
back, and held-out instruction retrieval from its latents.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax import datasets
from brainvla_jax.stages.policy import load_trained_policy


def _encoder_state(cfg, store: EpisodeStore, out_dim: int, lr: float, seed: int = 0):
    import dataclasses

    from flax import nnx

    from brainvla_jax.encoder.model import SpikeEncoder, encoder_config
    from brainvla_jax.train.loop import EncoderTrainModel
    from brainvla_jax.train.state import TrainState, make_optimizer

    ecfg = encoder_config(cfg.encoder, out_dim=out_dim)
    ecfg = dataclasses.replace(ecfg, n_units=max(ecfg.n_units, store.n_units))
    model = EncoderTrainModel(SpikeEncoder(ecfg, nnx.Rngs(seed)))
    return TrainState.create(model, make_optimizer(lr, weight_decay=1e-4), seed), ecfg


def train_encoder(cfg, store=None, out=None, policy_dir=None, objective="both", data=None, steps=None,
                  resume=False, progress=True, fraction: float = 1.0, force: bool = False):
    """`brainvla train-encoder` (stage C). objective: align | action | both. (The CLI's ``--objective poyo``
    is the POYO baseline: ``stages.baselines.train_poyo``.)"""
    if objective not in ("align", "action", "both"):
        raise ValueError(f"objective {objective!r}: expected align, action or both (the POYO baseline is "
                         "stages.baselines.train_poyo)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if store is None:
        raise ValueError("train-encoder needs --store (an episode store from `brainvla build`)")
    if objective in ("action", "both") and policy_dir is None:
        raise ValueError(f"objective {objective!r} needs --policy (a stage B policy directory)")
    return stage_c(cfg, store, out, policy_dir, objective=objective, steps=steps, resume=resume,
                   progress=progress, fraction=fraction, force=force)


#: the store columns of a stage C sample (tokens are added by the sampler)
_SAMPLE_NAMES = ("pose", "chunk", "instruction_id", "qpos", "mocap_pos")


def stage_c(cfg, store_path, out: Path, policy_dir, objective="both", steps=None, resume=False, progress=True,
            fraction: float = 1.0, force: bool = False):
    """Train the spike encoder: L = L_action + λ·L_align ("both"), L_action ("action"), or L_align ("align").

    The encoder forward runs in JAX under ``jax.vjp``; Z crosses to the frozen torch policy through DLPack,
    which returns dL_action/dZ; one pullback with cotangents (dL/dZ, λ) gives the combined gradient
    (``vla_bridge.train.make_stage_c_step``). Orbax checkpoints every ``cfg.ckpt_every`` steps; ``resume``
    restores the newest valid checkpoint of this run and continues with the same batches (batch = f(seed,
    step)); ``out`` records the run fingerprint (``train.rundir``), so another run's directory is refused.
    """
    import jax
    import jax.numpy as jnp
    from tqdm.auto import tqdm

    from brainvla_jax import outputs
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import FrameRenderer, StoreSampler
    from brainvla_jax.train import rundir
    from brainvla_jax.train.checkpoint import Checkpointer

    out = Path(out)
    store = EpisodeStore(store_path)
    total = rundir.count(steps, cfg.stage_c_steps)
    fp = rundir.fingerprint("stage_c", config=rundir.config_without(cfg, "stage_c_steps"), objective=objective,
                            data=rundir.store_identity(store), fraction=fraction, seed=0,
                            policy=None if policy_dir is None else rundir.run_identity(policy_dir))
    run = rundir.prepare_run_dir(out, fp, resume=resume, force=force, budget={"steps": total},
                                 artifacts=("ckpt", "ckpt_best", "log.csv", "early_stopping.json", "encoder.json"))
    if policy_dir is None:
        # align-only without a policy: the language targets must still come from the VLA's embeddings
        raise ValueError("stage C needs --policy: the language targets are the frozen policy's token embeddings")
    policy = load_trained_policy(policy_dir, store)
    out_dim = policy.cfg.hidden_size
    lang = jnp.asarray(policy.language_targets(list(instr.instructions(store.dataset))))
    state, ecfg = _encoder_state(cfg, store, out_dim, cfg.stage_c_lr)
    sampler = StoreSampler(store, "train", cfg.stage_c_batch, seed=1, fraction=fraction)
    frames = FrameRenderer(datasets.store_env(store, cfg), crop=True)
    ck = Checkpointer(out / "ckpt", keep=3)
    start, restored = 0, None
    if run.resume:
        restored = ck.restore_valid(state, run_id=run.run_id)
        if restored is not None:
            state, start = restored[0], int(restored[0].step)
    step_fn = _stage_c_step_fn(cfg, objective, state, policy, frames)
    val_batches = _stage_c_val_batches(cfg, store, objective, frames)
    validate = _stage_c_validate_fn(cfg, objective, state, policy, lang, val_batches)
    best_ck = Checkpointer(out / "ckpt_best", keep=1)
    es = dict((restored[1] if restored else {}).get("es") or {"best": None, "best_step": None, "bad": 0})
    logf, w = _stage_c_log(out / "log.csv", start)
    bar = tqdm(total=total, initial=start, desc=f"stage C ({objective})", disable=not progress)
    t0 = time.time()
    m = {}
    train_batch = _stage_c_batch_fn(cfg, objective, sampler, frames)
    try:
        for step in range(start, total):
            b = train_batch(step)
            ids = jnp.asarray(b["instruction_id"], jnp.int32)
            enc = dict(unit=jnp.asarray(b["unit"]), time=jnp.asarray(b["time"]), type=jnp.asarray(b["type"]),
                       mask=jnp.asarray(b["mask"]), instruction_ids=ids, z_lang=lang[ids],
                       key=jax.random.fold_in(state.rng, step))
            state, m = step_fn(state, enc, b)
            last = (step + 1) % cfg.ckpt_every == 0 or step + 1 == total
            vl = validate(state) if (last and val_batches) else None
            w.writerow([step + 1, f"{m['loss']:.6f}", f"{m['action_loss']:.6f}", f"{m['align_loss']:.6f}",
                        f"{time.time() - t0:.2f}", "" if vl is None else f"{vl:.6f}"])
            bar.update(1)
            bar.set_postfix(loss=f"{m['loss']:.4f}", **({} if vl is None else {"val": f"{vl:.4f}"}))
            if last:
                logf.flush()
                if _stage_c_checkpoint(cfg, objective, step + 1, state, vl, es, ck, best_ck, run.run_id, out,
                                       progress):
                    break
    finally:
        bar.close()
        logf.close()
    outputs.write_json(out / "encoder.json", dict(preset=cfg.encoder, out_dim=out_dim, n_units=ecfg.n_units,
                                                  objective=objective, steps=int(state.step), policy=str(policy_dir),
                                                  best_step=es["best_step"], best_val_loss=es["best"]), lock=False)
    store.close()
    return {"step": int(state.step), "best_step": es["best_step"], "best_val_loss": es["best"], **m}


def _stage_c_step_fn(cfg, objective: str, state, policy, frames):
    """``step(state, enc, batch) -> (state, metrics)`` of the objective: a jitted JAX step for "align"; for
    "action" / "both" the host-side step of :func:`vla_bridge.train.make_stage_c_step` (encoder vjp in JAX, the
    action loss through the frozen torch policy)."""
    import jax

    from brainvla_jax.align import mean_over_latents, multi_positive_contrastive_loss
    from brainvla_jax.train.loop import make_encoder_step

    if objective == "align":
        jstep = jax.jit(make_encoder_step("align"))

        def align_step(state, enc, b):
            enc.pop("key")
            state, mm = jstep(state, enc)
            return state, {"loss": float(mm["loss"]), "action_loss": float("nan"),
                           "align_loss": float(mm["align_loss"])}

        return align_step
    from flax import nnx
    from vla_bridge.train import make_stage_c_step

    graphdef, frozen = state.graphdef, state.frozen

    def enc_apply(params, b):
        model = nnx.merge(graphdef, params, frozen)
        return model.encoder(b["unit"], b["time"], b["type"], b["mask"], dropout_key=b["key"])

    def align_fn(params, z, b):
        model = nnx.merge(graphdef, params, frozen)
        return multi_positive_contrastive_loss(mean_over_latents(z), b["z_lang"], b["instruction_ids"],
                                               model.logit_scale())

    lam = cfg.lambda_align if objective == "both" else 0.0
    cstep = make_stage_c_step(enc_apply, align_fn, state.tx, policy, lambda_align=lam)

    def action_step(state, enc, b):
        enc.update(images=b["images"] if "images" in b else frames(b["qpos"], b["mocap_pos"]),
                   proprio=b["pose"].astype(np.float32),
                   actions=b["chunk"].astype(np.float32))
        params, opt_state, m = cstep(state.params, state.opt_state, enc)
        return state.replace(params=params, opt_state=opt_state, step=state.step + 1), m

    return action_step


def _stage_c_val_batches(cfg, store: EpisodeStore, objective: str, frames) -> list[dict]:
    """Fixed batches of the validation sessions (their frames rendered once when the objective needs them);
    empty when the store has no validation samples (then training runs for the full budget)."""
    from brainvla_jax.data.samples import StoreSampler

    val_batches = []
    try:
        vs = StoreSampler(store, "val", cfg.stage_c_batch, seed=2)
        val_batches = [vs.batch(i, names=_SAMPLE_NAMES) for i in range(cfg.stage_c_val_batches)]
        if objective != "align":  # the validation frames are fixed: render them once
            for vb in val_batches:
                vb["images"] = frames(vb["qpos"], vb["mocap_pos"])
    except ValueError:
        pass  # no validation samples: train for the full budget
    return val_batches


def _stage_c_validate_fn(cfg, objective: str, state, policy, lang, val_batches: list[dict]):
    """``validate(state) -> float``: the training objective on the validation batches, without dropout.

    Evaluated every ckpt_every steps; the best encoder is kept in ckpt_best/ and training stops after
    ``stage_c_patience`` evaluations without improvement (None: never stop early)."""
    import jax.numpy as jnp
    from flax import nnx

    from brainvla_jax.align import mean_over_latents, multi_positive_contrastive_loss

    graphdef, frozen = state.graphdef, state.frozen

    def validate(state):
        model = nnx.merge(graphdef, state.params, frozen)
        tot = []
        for vb in val_batches:
            ids = jnp.asarray(vb["instruction_id"], jnp.int32)
            z = model.encoder(jnp.asarray(vb["unit"]), jnp.asarray(vb["time"]), jnp.asarray(vb["type"]),
                              jnp.asarray(vb["mask"]))
            la = float(multi_positive_contrastive_loss(mean_over_latents(z), lang[ids], ids, model.logit_scale()))
            if objective == "align":
                tot.append(la)
                continue
            from vla_bridge.stages import validation_action_l1

            lact = validation_action_l1(policy, vb["images"], vb["pose"], vb["chunk"], z)
            tot.append(lact + (cfg.lambda_align * la if objective == "both" else 0.0))
        return float(np.mean(tot))

    return validate


def _stage_c_log(log_path: Path, start: int):
    """The CSV log (file, writer), continued at ``start``: rows past the checkpoint are dropped (they will be
    recomputed identically)."""
    import csv

    from brainvla_jax.train import rundir

    new = start == 0 or not rundir.truncate_csv(log_path, start)
    logf = open(log_path, "w" if new else "a", newline="")
    w = csv.writer(logf)
    if new:
        w.writerow(["step", "loss", "action_loss", "align_loss", "seconds", "val_loss"])
    return logf, w


def _stage_c_batch_fn(cfg, objective: str, sampler, frames):
    """``train_batch(step)``: a sampler batch, or (objective with frames and ``cfg.stage_b_pool > 0``) one drawn
    from a fixed pool of pre-rendered training samples."""
    pool = None
    if objective != "align" and cfg.stage_b_pool > 0:
        # (ours) the stage-B frame pool for stage C too: a fixed set of training samples rendered once (64 at a
        # time); each step draws its batch from it and tokenises the spike windows on the fly
        rng0 = np.random.default_rng([1, 54321])
        pidx = np.sort(rng0.choice(len(sampler), min(cfg.stage_b_pool, len(sampler)), replace=False))
        pa = sampler.arrays(pidx, ("qpos", "mocap_pos"))
        pool = dict(idx=pidx, images=np.concatenate([np.asarray(frames(pa["qpos"][i:i + 64], pa["mocap_pos"][i:i + 64]))
                                                     for i in range(0, len(pidx), 64)]))

    def train_batch(step):
        if pool is None:
            return sampler.batch(step, names=_SAMPLE_NAMES)
        k = np.random.default_rng([1, int(step)]).integers(0, len(pool["idx"]), cfg.stage_c_batch)
        idx = pool["idx"][k]
        b = sampler.arrays(idx, ("pose", "chunk", "instruction_id"))
        b.update(sampler.tokens(idx))
        b["images"] = pool["images"][k]
        return b

    return train_batch


def _stage_c_checkpoint(cfg, objective: str, step: int, state, vl, es: dict, ck, best_ck, run_id: str, out: Path,
                        progress: bool) -> bool:
    """At a checkpoint step: update early stopping with the validation loss ``vl`` (None: no validation), save
    the best and the latest checkpoints; True when training should stop early."""
    from brainvla_jax import outputs

    if vl is not None:
        if es["best"] is None or vl < es["best"]:
            es.update(best=vl, best_step=step, bad=0)
            best_ck.save(step, state, {"val_loss": vl, "run_id": run_id})
        else:
            es["bad"] += 1
    ck.save(step, state, {"objective": objective, "run_id": run_id, "es": es})
    if vl is None:
        return False
    # a readable copy; the checkpoint's meta is what resume trusts
    outputs.write_json(out / "early_stopping.json", es, "early-stopping state", lock=False)
    if cfg.stage_c_patience is not None and es["bad"] >= cfg.stage_c_patience:
        if progress:
            print(f"stage C: early stop at step {step} (best val {es['best']:.4f} at step {es['best_step']})")
        return True
    return False


def instruction_retrieval(cfg, store_path, encoder_dir, policy_dir, split: str = "test", n_batches: int = 16,
                          batch_size: int = 32, seed: int = 3) -> dict:
    """Held-out instruction retrieval from neural embeddings (issue 11): for samples of ``split``, rank every
    instruction of the dataset by the cosine between the sample's pooled encoder output (mean over the 38
    latents) and the instruction's language target (the frozen policy's masked-mean token embeddings).

    Returns {"top1", "top5", "n", "n_instructions", "chance_top1"}; chance = 1 / number of instructions."""
    import jax.numpy as jnp

    from brainvla_jax.align import mean_over_latents
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import StoreSampler

    store = EpisodeStore(store_path)
    policy = load_trained_policy(policy_dir, store)
    strings = list(instr.instructions(store.dataset))
    lang = np.array(policy.language_targets(strings), np.float32)
    lang /= np.linalg.norm(lang, axis=1, keepdims=True) + 1e-12
    encode, params = load_encoder(encoder_dir, cfg, store)
    sampler = StoreSampler(store, split, batch_size, seed=seed)
    hits1 = hits5 = n = 0
    for i in range(n_batches):
        b = sampler.batch(i, names=("instruction_id",))
        z = encode(params, jnp.asarray(b["unit"]), jnp.asarray(b["time"]), jnp.asarray(b["type"]), jnp.asarray(b["mask"]))
        zn = np.array(mean_over_latents(z), np.float32)
        zn /= np.linalg.norm(zn, axis=1, keepdims=True) + 1e-12
        order = np.argsort(-(zn @ lang.T), axis=1)
        ids = np.asarray(b["instruction_id"])
        hits1 += int((order[:, 0] == ids).sum())
        hits5 += int((order[:, :5] == ids[:, None]).any(1).sum())
        n += len(ids)
    store.close()
    return dict(top1=hits1 / n, top5=hits5 / n, n=n, n_instructions=len(strings), chance_top1=1 / len(strings))


def load_encoder(enc_dir, cfg, store: EpisodeStore, which: str = "best"):
    """(encode_fn(params, unit, time, type, mask) -> Z, params) from a stage C run directory."""
    from flax import nnx

    from brainvla_jax.train.checkpoint import Checkpointer

    meta = json.loads((Path(enc_dir) / "encoder.json").read_text())
    state, _ = _encoder_state(cfg, store, meta["out_dim"], 1e-3)
    d = Path(enc_dir) / "ckpt_best"
    if which != "best" or not d.exists() or Checkpointer(d).latest_step() is None:
        d = Path(enc_dir) / "ckpt"  # ``which="last"``, or no validation split: the last checkpoint
    state, _ = Checkpointer(d).restore(like=state)
    graphdef, frozen = state.graphdef, state.frozen

    def encode(params, unit, time, typ, mask):
        return nnx.merge(graphdef, params, frozen).encoder(unit, time, typ, mask)

    return encode, state.params
