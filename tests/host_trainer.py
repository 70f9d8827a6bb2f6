"""A trainer whose step is pure numpy (no jax, no torch): linear regression by SGD with npz checkpoint hooks.

tests/test_train.py runs it through :func:`brainvla_jax.train.run.run_loop` in-process and in a subprocess that
loads ``brainvla_jax/train/run.py`` on its own (then neither jax nor torch may be imported).
"""

from __future__ import annotations

import json
import os

import numpy as np

D_IN, D_OUT = 5, 2
W_TRUE = np.random.default_rng(0).normal(size=(D_IN, D_OUT))


def batch(step: int) -> dict:
    r = np.random.default_rng([7, int(step)])
    x = r.normal(size=(16, D_IN))
    return {"x": x, "y": x @ W_TRUE + 0.01 * r.normal(size=(16, D_OUT))}


VAL = batch(10_000)


def sgd_step(state: dict, b: dict, step: int):
    err = b["x"] @ state["w"] - b["y"]
    g = b["x"].T @ err / len(err)
    return {"w": state["w"] - 0.2 * g, "step": state["step"] + 1}, {"loss": float((err ** 2).mean())}


def init_state() -> dict:
    return {"w": np.zeros((D_IN, D_OUT)), "step": 0}


class NpzCheckpoints:
    """``<dir>/<step>.npz`` (weights, step and the loop's JSON meta), written to a temporary name and renamed."""

    def __init__(self, d):
        self.d = os.fspath(d)
        os.makedirs(self.d, exist_ok=True)

    def _p(self, step: int) -> str:
        return os.path.join(self.d, f"{step}.npz")

    def steps(self) -> list[int]:
        return sorted(int(f[:-4]) for f in os.listdir(self.d) if f.endswith(".npz") and f[:-4].isdigit())

    def save(self, step: int, state: dict, meta: dict) -> None:
        tmp = self._p(step) + ".tmp"
        with open(tmp, "wb") as f:
            np.savez(f, w=state["w"], step=state["step"], meta=json.dumps(meta))
        os.replace(tmp, self._p(step))

    def restore(self, step: int, like: dict):
        with np.load(self._p(step)) as z:
            return {"w": z["w"].copy(), "step": int(z["step"])}, json.loads(str(z["meta"]))

    def delete(self, step: int) -> None:
        os.remove(self._p(step))


class Interrupted(Exception):
    """Stands in for a kill: raised by the batch source at a given step."""


def train(run, d, total: int, *, resume: bool = False, stop_at: int | None = None, table: dict | None = None,
          patience: int | None = None, keep: int = 2, ckpt_every: int = 4, eval_every: int = 2):
    """Train through ``run.run_loop`` (``run``: the brainvla_jax.train.run module) in directory ``d``.

    stop_at: the batch of this step raises :class:`Interrupted` (steps before it are done). table: evaluation
    values by step (else the validation MSE)."""

    def batch_fn(s):
        if stop_at is not None and s >= stop_at:
            raise Interrupted(s)
        return batch(s)

    def eval_fn(state):
        if table is not None:
            return {"loss": table[state["step"]]}
        return {"loss": float(((VAL["x"] @ state["w"] - VAL["y"]) ** 2).mean())}

    d = os.fspath(d)
    cfg = run.LoopConfig(total_steps=total, ckpt_every=ckpt_every, eval_every=eval_every, patience=patience,
                         log_path=os.path.join(d, "log.csv"), ckpt_dir=os.path.join(d, "ckpt"), resume=resume,
                         keep=keep, progress=False)
    return run.run_loop(init_state(), sgd_step, batch_fn, cfg, eval_fn=eval_fn,
                        ckpts=NpzCheckpoints(cfg.ckpt_dir), eval_log_path=os.path.join(d, "eval.csv"),
                        snapshot=dict)
