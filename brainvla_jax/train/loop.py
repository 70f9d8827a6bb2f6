"""The generic training loop and the encoder train steps.

- :func:`make_train_step` turns a pure loss ``loss_fn(model, batch, key) -> (loss, aux)`` into a pure
  ``train_step(state, batch) -> (state, metrics)``; :func:`fit` jits it **once** at the top with
  explicit shardings over a ``Mesh`` batch axis ``"data"`` (params replicated, batch sharded on its
  leading axis) and runs it through the one loop :func:`brainvla_jax.train.run.run_loop` (checkpoints,
  resume, evaluation, early stopping, CSV logs, tqdm) with orbax checkpoint hooks (:class:`OrbaxCheckpoints`).
- Resumption is bit-identical on CPU because everything a step consumes is a pure function of
  (seed, step): the batch is ``batch_fn(step)`` and the step's PRNG key is ``fold_in(rng, step)``.
  The CSV log is truncated to the restored step on resume (no duplicated rows).
- :func:`make_encoder_step` builds the encoder step for ``objective = "align" | "action" | "both"``
  (``L = L_action + align_weight * L_align``); the action part is any pure JAX loss of the latents.
  Stage C's torch action loss enters through :func:`external_action_loss` (its gradient w.r.t. Z is
  the dL/dZ the torch side computed) or, fully outside, through ``state.apply_external_grad``.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from brainvla_jax.align import LOG_SCALE_INIT, LogitScale, mean_over_latents, multi_positive_contrastive_loss
from brainvla_jax.encoder.model import SpikeEncoder, encode_tokens
from brainvla_jax.train.checkpoint import Checkpointer, OrbaxCheckpoints
from brainvla_jax.train.run import CsvLog, History, LoopConfig, run_loop  # noqa: F401 (re-export)
from brainvla_jax.train.state import TrainState, apply_external_grad  # noqa: F401 (re-export)

LossFn = Callable[[nnx.Module, Any, jax.Array], tuple[jax.Array, dict]]
StepFn = Callable[[TrainState, Any], tuple[TrainState, dict]]

# ----------------------------------------------------------------------------------------------
# steps


def make_train_step(loss_fn: LossFn) -> StepFn:
    """``train_step(state, batch) -> (state, metrics)`` from ``loss_fn(model, batch, key) -> (loss, aux)``.

    The model is ``state.model(params)``; ``key = state.step_key()`` (dropout etc.). ``metrics`` =
    ``{"loss": loss, **aux}`` (scalars). Pure: jit it at the top of the loop (:func:`fit` does).
    """

    def train_step(state: TrainState, batch):
        key = state.step_key()

        def f(params):
            return loss_fn(state.model(params), batch, key)

        (loss, aux), grads = jax.value_and_grad(f, has_aux=True)(state.params)
        return state.apply_gradients(grads), {"loss": loss, **aux}

    return train_step


class EncoderTrainModel(nnx.Module):
    """What stage C trains: the spike encoder plus the alignment loss's learnable logit scale."""

    def __init__(self, encoder: SpikeEncoder, log_scale_init: float = LOG_SCALE_INIT):
        self.encoder = encoder
        self.logit_scale = LogitScale(log_scale_init)


def _tokens(batch):
    return batch["tokens"] if "tokens" in batch else batch


def encoder_latents(state: TrainState, batch) -> jax.Array:
    """The latents Z ``[B, M, out_dim]`` that the encoder step at ``state.step`` computes on ``batch``
    (same dropout key), e.g. to hand to the torch policy for dL/dZ. Pure; jit at the call site."""
    model = state.model()
    return encode_tokens(model.encoder, _tokens(batch), dropout_key=jax.random.fold_in(state.step_key(), 0))


def external_action_loss(z: jax.Array, batch, key: jax.Array) -> tuple[jax.Array, dict]:
    """Action loss whose gradient w.r.t. ``z`` is ``batch["dL_dZ"]`` (computed outside JAX, e.g. by the
    frozen torch policy on the Z of :func:`encoder_latents`) and whose value is ``batch["action_loss"]``
    (0 if absent): ``<z, sg(g)> - sg(<z, g>) + L_ext``."""
    del key
    g = jax.lax.stop_gradient(jnp.asarray(batch["dL_dZ"], jnp.float32))
    if g.shape != z.shape:
        raise ValueError(f"batch['dL_dZ'] must have the latents' shape {z.shape}, got {g.shape}.")
    inner = jnp.vdot(z.astype(jnp.float32), g)
    value = jnp.asarray(batch.get("action_loss", 0.0), jnp.float32)
    return inner - jax.lax.stop_gradient(inner) + value, {}


def make_encoder_loss(objective: Literal["align", "action", "both"], *, action_loss_fn=None,
                      align_weight: float = 0.01) -> LossFn:
    """Loss of an :class:`EncoderTrainModel` for one objective.

    Batch: token arrays ``unit/time/type/mask [B, L]`` (top level or under ``"tokens"``); for the
    alignment ``instruction_ids`` int ``[B]`` and ``z_lang`` float ``[B, out_dim]`` (masked mean of the
    frozen LLM token embeddings, :func:`brainvla_jax.align.masked_mean_tokens`); whatever
    ``action_loss_fn(z [B, M, out_dim], batch, key) -> (loss, aux)`` needs.
    "align": ``L_align``; "action": ``L_action``; "both": ``L_action + align_weight * L_align``.
    """
    if objective not in ("align", "action", "both"):
        raise ValueError(f"objective must be 'align', 'action' or 'both', got {objective!r}.")
    if objective != "align" and action_loss_fn is None:
        raise ValueError(f"objective {objective!r} needs action_loss_fn(z, batch, key) -> (loss, aux); "
                         "use external_action_loss for a gradient computed outside JAX.")

    def loss_fn(model: EncoderTrainModel, batch, key):
        z = encode_tokens(model.encoder, _tokens(batch), dropout_key=jax.random.fold_in(key, 0))
        metrics, loss = {}, jnp.zeros((), jnp.float32)
        if objective in ("align", "both"):
            la = multi_positive_contrastive_loss(mean_over_latents(z), batch["z_lang"], batch["instruction_ids"],
                                                 model.logit_scale())
            loss = loss + (la if objective == "align" else align_weight * la)
            metrics["align_loss"] = la
            metrics["logit_scale"] = jnp.minimum(jnp.exp(model.logit_scale()), 100.0)
        if objective in ("action", "both"):
            lact, aux = action_loss_fn(z, batch, jax.random.fold_in(key, 1))
            loss = loss + lact
            metrics["action_loss"] = lact
            metrics.update(aux)
        return loss, metrics

    return loss_fn


def make_encoder_step(objective: Literal["align", "action", "both"], *, action_loss_fn=None,
                      align_weight: float = 0.01) -> StepFn:
    """``train_step(state, batch)`` for an :class:`EncoderTrainModel` state (see :func:`make_encoder_loss`)."""
    return make_train_step(make_encoder_loss(objective, action_loss_fn=action_loss_fn, align_weight=align_weight))


# ----------------------------------------------------------------------------------------------
# loop


def _batch_shardings(batch, mesh: Mesh):
    n = mesh.shape["data"]

    def one(x):
        shape = np.shape(x)
        if len(shape) == 0:
            return NamedSharding(mesh, P())
        if shape[0] % n:
            raise ValueError(f"batch leading axis {shape[0]} must be divisible by the mesh 'data' axis ({n}); "
                             "pick a batch size that is a multiple of the device count.")
        return NamedSharding(mesh, P("data"))

    return jax.tree.map(one, batch)


def _copy(tree):
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def fit(init_state: TrainState, train_step_fn: StepFn, batch_fn: Callable[[int], Any], cfg: LoopConfig,
        eval_fn: Callable[[TrainState], dict] | None = None, mesh: Mesh | None = None,
        run_id: str | None = None) -> tuple[TrainState, History]:
    """Run ``train_step_fn`` from ``init_state.step`` to ``cfg.total_steps`` through :func:`run_loop`.

    Args:
      init_state: the initial :class:`TrainState` (also the restore template on resume).
      train_step_fn: pure ``(state, batch) -> (state, metrics)``; jitted here once, with
        ``in_shardings=(replicated, batch on "data")``, replicated outputs and the state donated.
      batch_fn: ``batch_fn(step) -> batch`` (a pytree of arrays with a leading batch axis), a pure
        function of the step (e.g. of ``(seed, step)``) so that resume replays the same batches.
      cfg: :class:`LoopConfig`; checkpoints go to ``cfg.ckpt_dir/<step>`` (the last ``keep``) and the best
        evaluation's state to ``cfg.ckpt_dir/best/<step>``.
      eval_fn: ``eval_fn(state) -> {name: float}`` every ``cfg.eval_every`` steps (logged as ``val_name``).
      mesh: a Mesh with a ``"data"`` axis; default: a one-device mesh (same code path).
      run_id: the run's id (:func:`brainvla_jax.train.rundir.prepare_run_dir`): written into the checkpoints;
        a resume skips checkpoints of another run.
    Returns:
      ``(final_state, History)``.
    """
    if eval_fn is None and cfg.patience is not None:
        raise ValueError("patience (early stopping) needs an eval_fn.")
    if mesh is None:
        mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
    if "data" not in mesh.axis_names:
        raise ValueError(f"mesh must have a 'data' axis, got axes {mesh.axis_names}.")
    repl = NamedSharding(mesh, P())

    ck = Checkpointer(cfg.ckpt_dir, keep=cfg.keep) if cfg.ckpt_dir else None
    best_ck = (Checkpointer(os.path.join(cfg.ckpt_dir, "best"), keep=1, best_mode=cfg.mode)
               if cfg.ckpt_dir and cfg.keep_best and eval_fn is not None else None)
    jitted = {}

    def step_fn(state, batch, step):
        if not jitted:  # the first step of this call: shardings from its batch, one jit, a private state copy
            jitted["bsh"] = bsh = _batch_shardings(batch, mesh)
            jitted["fn"] = jax.jit(train_step_fn, in_shardings=(repl, bsh), out_shardings=(repl, repl),
                                   donate_argnums=0)
            state = jax.device_put(_copy(state), repl)  # a copy: the loop donates its state buffers
        return jitted["fn"](state, jax.device_put(batch, jitted["bsh"]))

    try:
        state, hist = run_loop(init_state, step_fn, batch_fn, cfg, eval_fn=eval_fn,
                               ckpts=OrbaxCheckpoints(ck) if ck else None,
                               best_ckpts=OrbaxCheckpoints(best_ck) if best_ck else None, run_id=run_id,
                               start_step=int(init_state.step), snapshot=_copy if cfg.keep_best else None)
        if hist.best_state is None and best_ck is not None and best_ck.latest_step() is not None:
            hist.best_state, _ = best_ck.restore(like=init_state)
    finally:
        for c in (ck, best_ck):
            if c is not None:
                c.close()
    return state, hist
