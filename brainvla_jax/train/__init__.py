"""Training machinery: the TrainState pytree, optax AdamW, the one training loop (``run.run_loop``:
resume, CSV logs, early stopping, best/latest checkpoints; framework-agnostic), its jitted JAX front end
``fit`` with sharding and orbax checkpoints, run fingerprints (``rundir``).

>>> from brainvla_jax.train import TrainState, LoopConfig, fit, make_train_step
"""

from brainvla_jax.train.checkpoint import Checkpointer, OrbaxCheckpoints
from brainvla_jax.train.loop import (
    CsvLog,
    EncoderTrainModel,
    encoder_latents,
    external_action_loss,
    fit,
    make_encoder_loss,
    make_encoder_step,
    make_train_step,
)
from brainvla_jax.train.run import Checkpoints, History, LoopConfig, restore_newest, run_loop
from brainvla_jax.train.state import TrainState, apply_external_grad, decay_mask, make_optimizer

__all__ = [
    "Checkpointer", "CsvLog", "EncoderTrainModel", "History", "LoopConfig", "TrainState", "apply_external_grad",
    "decay_mask", "encoder_latents", "external_action_loss", "fit", "make_encoder_loss", "make_encoder_step",
    "make_optimizer", "make_train_step", "Checkpoints", "OrbaxCheckpoints", "restore_newest", "run_loop",
]
