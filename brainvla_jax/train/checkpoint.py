"""Orbax checkpoints of a :class:`~brainvla_jax.train.state.TrainState` plus a JSON side-car.

Each checkpoint is a step directory written by ``orbax.checkpoint.CheckpointManager``: orbax writes a
temporary directory and renames it when complete, so a process killed mid-write leaves no partial
checkpoint behind (stale temporaries are cleaned on the next open). Saves are synchronous (ours): a
step's buffers may be donated to the next step right after ``save`` returns.

Contents: ``state`` = {step, params, frozen, opt_state, rng} (the pytree leaves of the TrainState; the
static graphdef/tx come from the state you restore into), ``meta`` = a JSON dict (loop bookkeeping) plus
``state_sha256`` (a hash of every leaf's bytes, written by :meth:`Checkpointer.save` and checked on restore:
a bit flip in a checkpoint is caught, not trained on).

:meth:`Checkpointer.restore_valid` is what resume uses: the newest checkpoint that restores, matches the
expected tree, has finite values, the right checksum and (optionally) the expected ``run_id``; every newer
checkpoint it had to skip is reported with the reason.
"""

from __future__ import annotations

import hashlib
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from brainvla_jax.train.run import restore_newest
from brainvla_jax.train.state import TrainState


def _tree(state: TrainState) -> dict:
    return {"step": state.step, "params": state.params, "frozen": state.frozen,
            "opt_state": state.opt_state, "rng": state.rng}


def tree_digest(tree) -> str:
    """sha256 over the dtype, shape and bytes of every leaf (in tree order)."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _finite(tree) -> bool:
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.asarray(leaf)
        if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
            return False
    return True


class Checkpointer:
    """Keep the last ``keep`` checkpoints of a run under ``directory``.

    >>> ck = Checkpointer("/tmp/run/ckpt", keep=3)      # doctest: +SKIP
    >>> ck.save(100, state, {"best": 0.5}); ck.latest_step()   # doctest: +SKIP
    100
    >>> state, meta = ck.restore(like=state)             # doctest: +SKIP
    """

    def __init__(self, directory: str | os.PathLike, keep: int | None = 3, best_mode: str | None = None):
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be >= 1 or None (keep all), got {keep}.")
        if best_mode not in (None, "min", "max"):
            raise ValueError(f"best_mode must be None, 'min' or 'max', got {best_mode!r}.")
        self.directory = os.path.abspath(os.fspath(directory))
        self.best_mode = best_mode
        # best_mode: orbax keeps the ``keep`` checkpoints with the best ``meta["value"]`` (best_fn), not the newest
        best = dict(best_fn=lambda m: m["value"], best_mode=best_mode) if best_mode else {}
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False,
                                            cleanup_tmp_directories=True, create=True, **best)
        self._mgr = ocp.CheckpointManager(self.directory, options=opts)

    def save(self, step: int, state: TrainState, meta: dict[str, Any] | None = None) -> None:
        """Write ``state`` (and JSON ``meta``) as checkpoint ``step``; returns when it is on disk. With
        ``best_mode``, ``meta["value"]`` is the checkpoint's metric."""
        tree = _tree(state)
        meta = {**dict(meta or {}), "state_sha256": tree_digest(tree)}
        args = ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta))
        self._mgr.reload()
        if int(step) in self._mgr.all_steps():  # a damaged one skipped on resume, now recomputed
            self._mgr.delete(int(step))
        metrics = {"value": float(meta["value"])} if self.best_mode else None
        self._mgr.save(int(step), args=args, force=True, metrics=metrics)
        self._mgr.wait_until_finished()

    def latest_step(self) -> int | None:
        """Newest complete checkpoint step, or None."""
        self._mgr.reload()
        return self._mgr.latest_step()

    def all_steps(self) -> list[int]:
        self._mgr.reload()
        return sorted(self._mgr.all_steps())

    def restore(self, like: TrainState, step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
        """Restore checkpoint ``step`` (default: latest) into the structure, dtypes and shardings of ``like``.

        Raises ValueError when there is no checkpoint or its tree does not match ``like``.
        """
        step = self.latest_step() if step is None else int(step)
        if step is None:
            raise ValueError(f"no checkpoint found in {self.directory}; train first or drop --resume.")
        target = _tree(like)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        try:
            out = self._mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                                   meta=ocp.args.JsonRestore()))
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(
                f"checkpoint {step} in {self.directory} does not match the given state ({e}); "
                "restore with a state built from the same config."
            ) from e
        tree = out["state"]
        if jax.tree.structure(tree) != jax.tree.structure(target):
            raise ValueError(f"checkpoint {step} in {self.directory} has a different tree than the given state; "
                             "restore with a state built from the same config.")
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(tree), jax.tree.leaves(target)):
            if a.shape != b.shape or a.dtype != b.dtype:
                raise ValueError(
                    f"checkpoint {step} leaf {jax.tree_util.keystr(path)} is {a.dtype}{list(a.shape)}, the given "
                    f"state has {b.dtype}{list(b.shape)}; restore with a state built from the same config."
                )
        meta = dict(out["meta"] or {})
        want = meta.pop("state_sha256", None)
        if want is not None and tree_digest(tree) != want:
            raise ValueError(f"checkpoint {step} in {self.directory} is corrupt: its contents do not match the "
                             "checksum written with it.")
        if not _finite(tree):
            raise ValueError(f"checkpoint {step} in {self.directory} holds NaN/inf values.")
        state = like.replace(step=tree["step"], params=tree["params"], frozen=tree["frozen"],
                             opt_state=tree["opt_state"], rng=tree["rng"])
        return state, meta

    def restore_valid(self, like: TrainState, run_id: str | None = None, report=None
                      ) -> tuple[TrainState, dict[str, Any], int] | None:
        """The newest checkpoint that restores and validates (tree, finite values, checksum, ``run_id`` when
        given), as ``(state, meta, step)``; None if there is none. Skipped checkpoints are reported (stderr)."""
        return restore_newest(OrbaxCheckpoints(self), like, run_id, report, where=f" in {self.directory}")

    def close(self) -> None:
        self._mgr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class OrbaxCheckpoints:
    """The loop's :class:`brainvla_jax.train.run.Checkpoints` hooks over a :class:`Checkpointer` (orbax's
    ``CheckpointManager`` keeps the last ``keep`` itself: no ``delete`` hook)."""

    def __init__(self, ck: Checkpointer):
        self.ck = ck

    def steps(self) -> list[int]:
        return self.ck.all_steps()

    def save(self, step: int, state: TrainState, meta: dict) -> None:
        self.ck.save(step, state, meta)

    def restore(self, step: int, like: TrainState) -> tuple[TrainState, dict[str, Any]]:
        return self.ck.restore(like, step)
