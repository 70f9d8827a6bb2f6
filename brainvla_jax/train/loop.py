"""The generic training loop and the encoder train steps.

- :func:`make_train_step` turns a pure loss ``loss_fn(model, batch, key) -> (loss, aux)`` into a pure
  ``train_step(state, batch) -> (state, metrics)``; :func:`fit` jits it **once** at the top with
  explicit shardings over a ``Mesh`` batch axis ``"data"`` (params replicated, batch sharded on its
  leading axis) and runs it with checkpoints, resume, evaluation, early stopping, CSV logs and tqdm.
- Resumption is bit-identical on CPU because everything a step consumes is a pure function of
  (seed, step): the batch is ``batch_fn(step)`` and the step's PRNG key is ``fold_in(rng, step)``.
  The CSV log is truncated to the restored step on resume (no duplicated rows).
- :func:`make_encoder_step` builds the encoder step for ``objective = "align" | "action" | "both"``
  (``L = L_action + align_weight * L_align``); the action part is any pure JAX loss of the latents.
  Stage C's torch action loss enters through :func:`external_action_loss` (its gradient w.r.t. Z is
  the dL/dZ the torch side computed) or, fully outside, through ``state.apply_external_grad``.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from typing import Any, Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm.auto import tqdm

from brainvla_jax.align import LOG_SCALE_INIT, LogitScale, mean_over_latents, multi_positive_contrastive_loss
from brainvla_jax.encoder.model import SpikeEncoder, encode_tokens
from brainvla_jax.train.checkpoint import Checkpointer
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


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Loop settings.

    Attributes:
      total_steps: optimizer steps to run (the run ends at ``state.step == total_steps``).
      ckpt_every: checkpoint period in steps (0 = only at the end); needs ``ckpt_dir``.
      eval_every: evaluation period in steps (0 = never); needs ``eval_fn``.
      patience: stop after this many consecutive non-improving evaluations (None = never stop).
      log_path: CSV log file (step, train metrics, ``val_*`` metrics, time); None = no file.
      ckpt_dir: checkpoint directory (``best/`` inside holds the best evaluation's state).
      resume: continue from the newest checkpoint in ``ckpt_dir`` if there is one.
      keep: checkpoints kept (the last ``keep``).
      log_every: train-metric logging period (each logged step syncs the host).
      monitor, mode: evaluation metric (a key of ``eval_fn``'s dict) and whether lower or higher is better.
      keep_best: keep the best-evaluated state (on disk under ``ckpt_dir/best`` and in memory).
      progress: show a tqdm bar.
    """

    total_steps: int
    ckpt_every: int = 0
    eval_every: int = 0
    patience: int | None = None
    log_path: str | None = None
    ckpt_dir: str | None = None
    resume: bool = False
    keep: int = 3
    log_every: int = 1
    monitor: str = "loss"
    mode: Literal["min", "max"] = "min"
    keep_best: bool = True
    progress: bool = True
    desc: str = "train"

    def __post_init__(self):
        for name in ("total_steps", "ckpt_every", "eval_every", "log_every", "keep"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"LoopConfig.{name} must be an int >= 0, got {v!r}.")
        if self.log_every < 1 or self.keep < 1:
            raise ValueError(f"log_every and keep must be >= 1, got {self.log_every}, {self.keep}.")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"patience must be >= 1 or None, got {self.patience}.")
        if self.mode not in ("min", "max"):
            raise ValueError(f"mode must be 'min' or 'max', got {self.mode!r}.")
        if self.resume and not self.ckpt_dir:
            raise ValueError("resume=True needs ckpt_dir (where the checkpoints to resume from are).")


@dataclasses.dataclass
class History:
    """What :func:`fit` returns beside the final state.

    ``rows``: one dict per logged step (``step``, train metrics, ``val_*``, ``time``), including the rows
    of earlier (resumed) runs; ``best_state``: the best-evaluated state (None without evaluation).
    """

    rows: list[dict]
    best_step: int | None = None
    best_value: float | None = None
    stopped_early: bool = False
    best_state: TrainState | None = None

    def column(self, name: str) -> list:
        """Values of one column over the rows that have it."""
        return [r[name] for r in self.rows if r.get(name) is not None]


class CsvLog:
    """Append-only CSV of rows; the header grows (file rewritten atomically) when new keys appear.

    On resume the rows after the restored step are dropped, so a killed run leaves no duplicates.
    Floats are written with ``repr`` (exact round trip).
    """

    def __init__(self, path: str | None, resume_step: int | None):
        self.path = path
        self.rows: list[dict] = []
        self.header: list[str] = []
        if path and resume_step is not None and os.path.exists(path):
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                self.header = list(reader.fieldnames or [])
                for r in reader:
                    try:  # a row cut short by a kill mid-append is dropped (it is recomputed)
                        if None in r or any(v is None for v in r.values()):
                            continue
                        row = {k: _parse(k, v) for k, v in r.items()}
                    except ValueError:
                        continue
                    if row.get("step") is not None and row["step"] <= resume_step:
                        self.rows.append(row)
            self._rewrite()
        elif path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            if os.path.exists(path):
                os.remove(path)  # a fresh (not resumed) run starts a fresh log

    def _rewrite(self):
        if not self.path:
            return
        import io

        from brainvla_jax import outputs

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.header)
        for r in self.rows:
            w.writerow([_fmt(r.get(k)) for k in self.header])
        outputs.write_text(self.path, buf.getvalue(), "training log", lock=False)

    def append(self, row: dict):
        self.rows.append(row)
        if not self.path:
            return
        new = [k for k in row if k not in self.header]
        if new:
            keys = [k for k in self.header if k != "time"] + [k for k in new if k != "time"]
            self.header = ["step"] + [k for k in keys if k != "step"] + ["time"]
            self._rewrite()
            return
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k)) for k in self.header])


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _parse(k, v):
    if v == "" or v is None:
        return None
    if k == "step":
        return int(v)
    return float(v)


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
        eval_fn: Callable[[TrainState], dict] | None = None, mesh: Mesh | None = None) -> tuple[TrainState, History]:
    """Run ``train_step_fn`` from ``init_state.step`` to ``cfg.total_steps``.

    Args:
      init_state: the initial :class:`TrainState` (also the restore template on resume).
      train_step_fn: pure ``(state, batch) -> (state, metrics)``; jitted here once, with
        ``in_shardings=(replicated, batch on "data")``, replicated outputs and the state donated.
      batch_fn: ``batch_fn(step) -> batch`` (a pytree of arrays with a leading batch axis), a pure
        function of the step (e.g. of ``(seed, step)``) so that resume replays the same batches.
      cfg: :class:`LoopConfig`.
      eval_fn: ``eval_fn(state) -> {name: float}`` every ``cfg.eval_every`` steps (logged as ``val_name``).
      mesh: a Mesh with a ``"data"`` axis; default: a one-device mesh (same code path).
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

    ckpt = Checkpointer(cfg.ckpt_dir, keep=cfg.keep) if cfg.ckpt_dir else None
    best_ckpt = (Checkpointer(os.path.join(cfg.ckpt_dir, "best"), keep=1)
                 if cfg.ckpt_dir and cfg.keep_best and eval_fn is not None else None)
    meta = {"best_value": None, "best_step": None, "bad_evals": 0, "elapsed": 0.0, "stopped_early": False}
    state, resumed = init_state, False
    if cfg.resume:
        found = ckpt.restore_valid(init_state)
        if found is not None:
            state, meta, _ = found
            meta = {k: v for k, v in meta.items() if k != "state_sha256"}
            resumed = True
    start = int(state.step)
    log = CsvLog(cfg.log_path, resume_step=start if resumed else None)
    best_state = None

    def finish():
        bs = best_state
        if bs is None and best_ckpt is not None and best_ckpt.latest_step() is not None:
            bs, _ = best_ckpt.restore(like=init_state)
        for c in (ckpt, best_ckpt):
            if c is not None:
                c.close()
        return History(rows=log.rows, best_step=meta["best_step"], best_value=meta["best_value"],
                       stopped_early=bool(meta["stopped_early"]), best_state=bs)

    if meta["stopped_early"] or start >= cfg.total_steps:
        return state, finish()

    state = jax.device_put(_copy(state), repl)  # a copy: the loop donates its state buffers
    first = batch_fn(start)
    bsh = _batch_shardings(first, mesh)
    step_fn = jax.jit(train_step_fn, in_shardings=(repl, bsh), out_shardings=(repl, repl), donate_argnums=0)

    t0 = time.perf_counter() - float(meta["elapsed"])
    bar = tqdm(total=cfg.total_steps, initial=start, disable=not cfg.progress, desc=cfg.desc, leave=False)
    try:
        for s in range(start, cfg.total_steps):
            batch = first if s == start else batch_fn(s)
            batch = jax.device_put(batch, bsh)
            state, metrics = step_fn(state, batch)
            done = s + 1
            row = None
            if done % cfg.log_every == 0 or done == cfg.total_steps:
                row = {"step": done, **{k: float(v) for k, v in metrics.items()}}
                bar.set_postfix(loss=f"{row['loss']:.4g}", refresh=False)
            stop = False
            if eval_fn is not None and cfg.eval_every and done % cfg.eval_every == 0:
                val = {k: float(v) for k, v in eval_fn(state).items()}
                if cfg.monitor not in val:
                    raise ValueError(f"LoopConfig.monitor={cfg.monitor!r} is not a key of eval_fn's result "
                                     f"{sorted(val)}; set monitor to one of them.")
                row = row or {"step": done}
                row.update({f"val_{k}": v for k, v in val.items()})
                value = val[cfg.monitor]
                best = meta["best_value"]
                better = not math.isnan(value) and (
                    best is None or (value < best if cfg.mode == "min" else value > best))
                if better:
                    meta.update(best_value=value, best_step=done, bad_evals=0)
                    if cfg.keep_best:
                        best_state = _copy(state)
                        if best_ckpt is not None:
                            best_ckpt.save(done, state, {"value": value})
                else:
                    meta["bad_evals"] += 1
                    if cfg.patience is not None and meta["bad_evals"] >= cfg.patience:
                        stop = True
                        meta["stopped_early"] = True
            meta["elapsed"] = time.perf_counter() - t0
            if row is not None:
                row["time"] = meta["elapsed"]
                log.append(row)
            if ckpt is not None and ((cfg.ckpt_every and done % cfg.ckpt_every == 0) or stop
                                     or done == cfg.total_steps):
                ckpt.save(done, state, meta)
            bar.update(1)
            if stop:
                break
    finally:
        bar.close()
    return state, finish()
