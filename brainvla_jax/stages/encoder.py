"""Stage C: the spike encoder (contrastive alignment + action loss through the frozen torch policy), loading it
back, and held-out instruction retrieval from its latents.
"""

from __future__ import annotations

import json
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
            fraction: float = 1.0, force: bool = False, init_from=None, fraction_seed: int | None = None):
    """Train the spike encoder: L = L_action + λ·L_align ("both"), L_action ("action"), or L_align ("align").

    The encoder forward runs in JAX under ``jax.vjp``; Z crosses to the frozen torch policy through DLPack,
    which returns dL_action/dZ; one pullback with cotangents (dL/dZ, λ) gives the combined gradient
    (``vla_bridge.train.make_stage_c_step``). The step runs in the one training loop
    (:func:`brainvla_jax.train.run.run_loop`): every ``cfg.ckpt_every`` steps (and at the end) the validation
    objective is evaluated, the best encoder saved to ``ckpt_best/``, the latest to ``ckpt/`` (orbax, last 3)
    and training stops after ``cfg.stage_c_patience`` evaluations without improvement. ``resume`` restores the
    newest valid checkpoint of this run with its early-stopping state and continues with the same batches
    (batch = f(seed, step)); ``out`` records the run fingerprint (``train.rundir``), so another run's
    directory is refused.

    ``init_from``: a finished stage C run directory whose encoder (its ``ckpt_best/``, else ``ckpt/``, as
    :func:`load_encoder` reads it) is the starting point instead of a fresh initialisation — the second phase
    of staged training (align first, then the joint objective; ``experiments/staged_vs_joint.py``). Only the
    parameters are taken (ours: a fresh optimizer and step counter, so ``steps`` counts this phase's steps);
    the fingerprint records the upstream run's identity and the checkpoint step taken.
    """
    import jax.numpy as jnp

    from brainvla_jax import outputs
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import StoreSampler
    from brainvla_jax.envs.sim import FrameRenderer
    from brainvla_jax.train import rundir
    from brainvla_jax.train.checkpoint import Checkpointer, OrbaxCheckpoints
    from brainvla_jax.train.run import LoopConfig, run_loop

    out = Path(out)
    store = EpisodeStore(store_path)
    total = rundir.count(steps, cfg.stage_c_steps)
    warm = {} if init_from is None else {"init_from": _init_identity(init_from)}
    fp = rundir.fingerprint("stage_c", config=rundir.config_without(cfg, "stage_c_steps"), objective=objective,
                            data=rundir.store_identity(store), fraction=fraction, seed=0,
                            **({} if fraction_seed is None else {"fraction_seed": fraction_seed}),  # samples.keep_episodes
                            policy=None if policy_dir is None else rundir.run_identity(policy_dir), **warm)
    run = rundir.prepare_run_dir(out, fp, resume=resume, force=force, budget={"steps": total},
                                 artifacts=("ckpt", "ckpt_best", "log.csv", "early_stopping.json", "encoder.json"))
    if policy_dir is None:
        # align-only without a policy: the language targets must still come from the VLA's embeddings
        raise ValueError("stage C needs --policy: the language targets are the frozen policy's token embeddings")
    policy = load_trained_policy(policy_dir, store, cfg=cfg)
    out_dim = policy.cfg.hidden_size
    lang = jnp.asarray(policy.language_targets(list(instr.instructions(store.dataset))))
    state, ecfg = _encoder_state(cfg, store, out_dim, cfg.stage_c_lr)
    if init_from is not None:
        state = _warm_start(state, init_from, out_dim)
    sampler = StoreSampler(store, "train", cfg.stage_c_batch, seed=1, fraction=fraction, subset_seed=fraction_seed,
                           spike_norm_s=cfg.spike_norm_s)
    frames = FrameRenderer(datasets.store_env(store, cfg), crop=True)
    val_batches = _stage_c_val_batches(cfg, store, objective, frames, policy.vision_tokens)
    validate = _stage_c_validate_fn(cfg, objective, state, policy, lang, val_batches) if val_batches else None
    loop = LoopConfig(total_steps=total, ckpt_every=cfg.ckpt_every, eval_every=cfg.ckpt_every if validate else 0,
                      eval_at_end=True, patience=cfg.stage_c_patience if validate else None,
                      log_path=str(out / "log.csv"), ckpt_dir=str(out / "ckpt"), resume=run.resume, keep=3,
                      progress=progress, desc=f"stage C ({objective})")
    ckpts = StageCCheckpoints(Checkpointer(out / "ckpt", keep=3), objective,
                              out / "early_stopping.json" if validate else None)
    state, hist = run_loop(state, _stage_c_step_fn(cfg, objective, state, policy, frames, lang),
                           _stage_c_batch_fn(cfg, objective, sampler, frames, policy.vision_tokens), loop,
                           eval_fn=validate,
                           ckpts=ckpts, best_ckpts=OrbaxCheckpoints(Checkpointer(out / "ckpt_best", keep=1)),
                           run_id=run.run_id, log_header=list(_LOG_HEADER), log_row=_stage_c_log_row)
    ran = int(state.step) > hist.start_step
    if hist.stopped_early and ran and progress:
        print(f"stage C: early stop at step {int(state.step)} (best val {hist.best_value:.4f} at step "
              f"{hist.best_step})")
    m = {k: hist.rows[-1][k] for k in _METRICS} if ran else {}
    outputs.write_json(out / "encoder.json", dict(preset=cfg.encoder, out_dim=out_dim, n_units=ecfg.n_units,
                                                  objective=objective, steps=int(state.step), policy=str(policy_dir),
                                                  best_step=hist.best_step, best_val_loss=hist.best_value,
                                                  # only when on: a record of the paper's encoder is unchanged
                                                  **({"spike_norm_s": cfg.spike_norm_s} if cfg.spike_norm_s else {}),
                                                  # only when warm-started: a fresh run's record is unchanged
                                                  **({} if init_from is None else {"init_from": str(init_from)})),
                       lock=False)
    store.close()
    return {"step": int(state.step), "best_step": hist.best_step, "best_val_loss": hist.best_value, **m}


def _init_checkpoint(init_from) -> Path:
    """The checkpoint folder a warm start reads: the run's ``ckpt_best/`` when it holds one, else ``ckpt/``."""
    from brainvla_jax.train.checkpoint import Checkpointer

    d = Path(init_from)
    if not (d / "encoder.json").exists():
        raise ValueError(f"stage C init_from={d}: expected a finished stage C run directory (encoder.json, ckpt/), "
                         "found none; train that run first.")
    best = d / "ckpt_best"
    return best if best.exists() and Checkpointer(best).latest_step() is not None else d / "ckpt"


def _init_identity(init_from) -> dict:
    """The fingerprint entry of a warm start: the upstream run's identity, the folder and the step taken."""
    from brainvla_jax.train import rundir
    from brainvla_jax.train.checkpoint import Checkpointer

    ck = _init_checkpoint(init_from)
    return {**rundir.run_identity(init_from), "checkpoint": ck.name, "step": Checkpointer(ck).latest_step()}


def _warm_start(state, init_from, out_dim: int):
    """``state`` with the parameters of the encoder in ``init_from`` (fresh optimizer state, step 0)."""
    from brainvla_jax.train.checkpoint import Checkpointer

    meta = json.loads((Path(init_from) / "encoder.json").read_text())
    if meta.get("out_dim") != out_dim:
        raise ValueError(f"stage C init_from={init_from}: its encoder's out_dim is {meta.get('out_dim')}, this "
                         f"run's policy needs {out_dim}; warm-start from a run against the same policy.")
    restored, _ = Checkpointer(_init_checkpoint(init_from)).restore(like=state)
    return state.replace(params=restored.params, opt_state=state.tx.init(restored.params))


#: the step metrics of stage C and the columns of its log.csv
_METRICS = ("loss", "action_loss", "align_loss")
_LOG_HEADER = ("step", *_METRICS, "seconds", "val_loss")


def _stage_c_log_row(r: dict) -> dict:
    """log.csv's row (the step's losses, seconds since the run started, the validation loss when evaluated)."""
    return {"step": r["step"], **{k: f"{r[k]:.6f}" for k in _METRICS}, "seconds": f"{r['time']:.2f}",
            "val_loss": "" if r.get("val_loss") is None else f"{r['val_loss']:.6f}"}


def _stage_c_step_fn(cfg, objective: str, state, policy, frames, lang):
    """The loop's ``step(state, batch, step) -> (state, metrics)`` of the objective on the encoder inputs
    (tokens, language targets): a jitted JAX step for "align"; for "action" / "both" the host-side step of
    :func:`vla_bridge.train.make_stage_c_step` (encoder vjp in JAX with a dropout key folded from the step, the
    action loss through the frozen torch policy)."""
    import jax
    import jax.numpy as jnp

    from brainvla_jax.align import mean_over_latents, multi_positive_contrastive_loss
    from brainvla_jax.train.loop import make_encoder_step

    def enc_inputs(b):
        ids = jnp.asarray(b["instruction_id"], jnp.int32)
        d = dict(unit=jnp.asarray(b["unit"]), time=jnp.asarray(b["time"]), type=jnp.asarray(b["type"]),
                 mask=jnp.asarray(b["mask"]), instruction_ids=ids, z_lang=lang[ids])
        if "unit_bias" in b:  # cfg.spike_norm_s > 0
            d["unit_bias"] = jnp.asarray(b["unit_bias"])
        return d

    if objective == "align":
        jstep = jax.jit(make_encoder_step("align"))

        def align_step(state, b, step):
            state, mm = jstep(state, enc_inputs(b))
            return state, {"loss": float(mm["loss"]), "action_loss": float("nan"),
                           "align_loss": float(mm["align_loss"])}

        return align_step
    from flax import nnx
    from vla_bridge.train import make_stage_c_step

    graphdef, frozen = state.graphdef, state.frozen

    def enc_apply(params, b):
        model = nnx.merge(graphdef, params, frozen)
        return model.encoder(b["unit"], b["time"], b["type"], b["mask"], dropout_key=b["key"],
                             unit_bias=b.get("unit_bias"))

    def align_fn(params, z, b):
        model = nnx.merge(graphdef, params, frozen)
        return multi_positive_contrastive_loss(mean_over_latents(z), b["z_lang"], b["instruction_ids"],
                                               model.logit_scale())

    lam = cfg.lambda_align if objective == "both" else 0.0
    cstep = make_stage_c_step(enc_apply, align_fn, state.tx, policy, lambda_align=lam)

    def action_step(state, b, step):
        enc = enc_inputs(b)
        enc.update(key=jax.random.fold_in(state.rng, step),
                   proprio=b["pose"].astype(np.float32), actions=b["chunk"].astype(np.float32))
        if "vision" in b:  # the pool's frozen vision tokens: the images are not read
            enc["vision"] = b["vision"]
        else:
            enc["images"] = b["images"] if "images" in b else frames(b["qpos"], b["mocap_pos"])
        params, opt_state, m = cstep(state.params, state.opt_state, enc)
        return state.replace(params=params, opt_state=opt_state, step=state.step + 1), m

    return action_step


def _stage_c_val_batches(cfg, store: EpisodeStore, objective: str, frames, vision=None) -> list[dict]:
    """Fixed batches of the validation sessions (their frames rendered once when the objective needs them, and
    with ``vision`` (the frozen policy's ``vision_tokens``) their vision tokens computed once too);
    empty when the store has no validation samples (then training runs for the full budget)."""
    from brainvla_jax.data.samples import StoreSampler

    val_batches = []
    try:
        vs = StoreSampler(store, "val", cfg.stage_c_batch, seed=2, spike_norm_s=cfg.spike_norm_s)
        val_batches = [vs.batch(i, names=_SAMPLE_NAMES) for i in range(cfg.stage_c_val_batches)]
        if objective != "align":  # the validation frames are fixed: render them once
            for vb in val_batches:
                vb["images"] = frames(vb["qpos"], vb["mocap_pos"])
                if vision is not None:
                    vb["vision"] = vision(vb["images"])
    except ValueError:
        pass  # no validation samples: train for the full budget
    return val_batches


def _stage_c_validate_fn(cfg, objective: str, state, policy, lang, val_batches: list[dict]):
    """The loop's ``eval_fn``: ``validate(state) -> {"loss": float}``, the training objective on the validation
    batches, without dropout (the loop logs it as ``val_loss``, keeps the best encoder in ckpt_best/ and stops
    after ``stage_c_patience`` evaluations without improvement; None: never stop early)."""
    import jax.numpy as jnp
    from flax import nnx

    from brainvla_jax.align import mean_over_latents, multi_positive_contrastive_loss

    graphdef, frozen = state.graphdef, state.frozen

    def validate(state) -> dict:
        model = nnx.merge(graphdef, state.params, frozen)
        tot = []
        for vb in val_batches:
            ids = jnp.asarray(vb["instruction_id"], jnp.int32)
            z = model.encoder(jnp.asarray(vb["unit"]), jnp.asarray(vb["time"]), jnp.asarray(vb["type"]),
                              jnp.asarray(vb["mask"]), unit_bias=vb.get("unit_bias"))
            la = float(multi_positive_contrastive_loss(mean_over_latents(z), lang[ids], ids, model.logit_scale()))
            if objective == "align":
                tot.append(la)
                continue
            from vla_bridge.stages import validation_action_l1

            lact = validation_action_l1(policy, vb["images"], vb["pose"], vb["chunk"], z, vision=vb.get("vision"))
            tot.append(lact + (cfg.lambda_align * la if objective == "both" else 0.0))
        return {"loss": float(np.mean(tot))}

    return validate


#: the per-sample arrays a stage-C batch of the frame pool carries beside its images and spike tokens
_POOL_ARRAYS = ("pose", "chunk", "instruction_id")


#: the most memory stage C's pool may spend on the frozen policy's vision tokens (else they are computed per step)
VISION_POOL_BYTES = 2 << 30


def _pool_vision(vision, images: np.ndarray):
    """The frozen policy's vision tokens of the pool's images, or None where they would exceed
    :data:`VISION_POOL_BYTES` (sized from the first image's)."""
    one = vision(images[:1])
    if len(one) and one.element_size() * one[0].numel() * len(images) > VISION_POOL_BYTES:
        return None
    return vision(images)


def _stage_c_batch_fn(cfg, objective: str, sampler, frames, vision=None):
    """``train_batch(step)``: a sampler batch, or (objective with frames and ``cfg.stage_b_pool > 0``) one drawn
    from a fixed pool of pre-rendered training samples; its spike windows drift-augmented when
    ``cfg.stage_c_unit_dropout`` / ``cfg.stage_c_unit_swap`` are set (validation batches never are).
    vision(images) -> tokens: the frozen policy's ``vision_tokens``; given, the pool holds its frames' vision
    tokens (ours: the policy is frozen in stage C, so its vision backbone runs once per pooled frame instead of
    once per draw — ≈ 10 ms of a ≈ 105 ms tiny stage-C step, ``benchmarks/stage_c_vision_ab.py``) and batches
    carry ``vision`` in place of ``images``."""
    pool = None
    if objective != "align" and cfg.stage_b_pool > 0:
        # (ours) the stage-B frame pool for stage C too: a fixed set of training samples rendered once (64 at a
        # time), their poses, chunks and instruction ids read once with them; each step draws its batch from it
        # and tokenises the spike windows on the fly (reading the three arrays from the store per step was 11 %
        # of a tiny stage C step)
        rng0 = np.random.default_rng([1, 54321])
        pidx = np.sort(rng0.choice(len(sampler), min(cfg.stage_b_pool, len(sampler)), replace=False))
        pa = sampler.arrays(pidx, ("qpos", "mocap_pos", *_POOL_ARRAYS))
        pool = dict(idx=pidx, images=np.concatenate([np.asarray(frames(pa["qpos"][i:i + 64], pa["mocap_pos"][i:i + 64]))
                                                     for i in range(0, len(pidx), 64)]),
                    **{n: pa[n] for n in _POOL_ARRAYS})
        if vision is not None and (v := _pool_vision(vision, pool["images"])) is not None:
            pool["vision"] = v
            del pool["images"]

    def train_batch(step):
        if pool is None:
            return sampler.batch(step, names=_SAMPLE_NAMES)
        k = np.random.default_rng([1, int(step)]).integers(0, len(pool["idx"]), cfg.stage_c_batch)
        b = {n: pool[n][k] for n in _POOL_ARRAYS}
        b.update(sampler.tokens(pool["idx"][k]))
        if "vision" in pool:
            b["vision"] = pool["vision"][k]
        else:
            b["images"] = pool["images"][k]
        return b

    if cfg.stage_c_unit_dropout == 0 and cfg.stage_c_unit_swap == 0:
        return train_batch
    from brainvla_jax.data.augment import drift_augment

    def augmented_batch(step):
        # (ours) simulated session drift on the training windows only; seeded by the step, so resume is exact
        return drift_augment(train_batch(step), np.random.default_rng([7, int(step)]), sampler.n_units,
                             cfg.stage_c_unit_dropout, cfg.stage_c_unit_swap)

    return augmented_batch


class StageCCheckpoints:
    """The loop's checkpoint hooks for stage C's latest checkpoints (``ckpt/``, orbax through
    :class:`~brainvla_jax.train.checkpoint.OrbaxCheckpoints`): each save also records the objective and, with
    ``sidecar``, rewrites ``early_stopping.json`` (a readable copy of the loop's early-stopping state; the
    checkpoint's meta is what resume trusts). Checkpoints written before stage C ran in the one loop keep that
    state under ``"es"`` ({best, best_step, bad}); a restore reads it as the loop's state."""

    def __init__(self, ck, objective: str, sidecar: Path | None):
        from brainvla_jax.train.checkpoint import OrbaxCheckpoints

        self.inner, self.objective, self.sidecar = OrbaxCheckpoints(ck), objective, sidecar

    def steps(self) -> list[int]:
        return self.inner.steps()

    def save(self, step: int, state, meta: dict) -> None:
        from brainvla_jax import outputs

        self.inner.save(step, state, {**meta, "objective": self.objective})
        if self.sidecar is not None:
            es = {"best": meta["best_value"], "best_step": meta["best_step"], "bad": meta["bad_evals"]}
            outputs.write_json(self.sidecar, es, "early-stopping state", lock=False)

    def restore(self, step: int, like):
        state, meta = self.inner.restore(step, like)
        return state, _loop_meta(meta)


def _loop_meta(meta: dict) -> dict:
    """The loop state of a stage C checkpoint's meta (also of one written before the one loop: ``"es"``)."""
    es = meta.get("es")
    if isinstance(es, dict) and "best_value" not in meta:
        meta = {**meta, "best_value": es.get("best"), "best_step": es.get("best_step"), "bad_evals": es.get("bad", 0)}
    return meta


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
    sampler = StoreSampler(store, split, batch_size, seed=seed, spike_norm_s=cfg.spike_norm_s)
    hits1 = hits5 = n = 0
    for i in range(n_batches):
        b = sampler.batch(i, names=("instruction_id",))
        z = encode(params, jnp.asarray(b["unit"]), jnp.asarray(b["time"]), jnp.asarray(b["type"]), jnp.asarray(b["mask"]),
                   b.get("unit_bias"))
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
    """(encode_fn(params, unit, time, type, mask, unit_bias=None) -> Z, params) from a stage C run directory.

    ``cfg.spike_norm_s`` must be the one the encoder was trained with (its ``encoder.json``): the callers build
    the spike-rate normalisation of the windows from the config, and an encoder read with another would see
    inputs it was not trained on."""
    from flax import nnx

    from brainvla_jax.train.checkpoint import Checkpointer

    meta = json.loads((Path(enc_dir) / "encoder.json").read_text())
    trained = float(meta.get("spike_norm_s", 0.0))
    if float(cfg.spike_norm_s) != trained:
        raise ValueError(f"encoder {enc_dir} was trained with spike_norm_s={trained:g} (encoder.json), but the config "
                         f"has spike_norm_s={cfg.spike_norm_s:g}: evaluate it with the config it was trained with "
                         f"(dataclasses.replace(cfg, spike_norm_s={trained:g})).")
    state, _ = _encoder_state(cfg, store, meta["out_dim"], 1e-3)
    d = Path(enc_dir) / "ckpt_best"
    if which != "best" or not d.exists() or Checkpointer(d).latest_step() is None:
        d = Path(enc_dir) / "ckpt"  # ``which="last"``, or no validation split: the last checkpoint
    state, _ = Checkpointer(d).restore(like=state)
    graphdef, frozen = state.graphdef, state.frozen

    def encode(params, unit, time, typ, mask, unit_bias=None):
        return nnx.merge(graphdef, params, frozen).encoder(unit, time, typ, mask, unit_bias=unit_bias)

    return encode, state.params
