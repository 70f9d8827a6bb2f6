"""K models in one program: stacked parameters, one ``vmap``ped train step, jitted once, sharded on cells.

The cell axis is the leading axis of every leaf of the stacked state. A step takes

- ``shared``: one pytree of arrays every cell reads (the token windows of the union of this step's samples),
  replicated over the devices;
- ``per_cell``: a pytree with a leading cell axis (each cell's gather indices into ``shared``, its targets,
  loss weights), sharded like the state;
- ``active``: bool ``[K]``; a cell that stopped early (or a padding cell) keeps its state unchanged.

and is ``jax.jit(vmap(step, in_axes=(0, None, 0)))`` with ``NamedSharding`` over a ``Mesh`` axis ``"cells"``
(one device: the same code path). K is padded to a multiple of the device count with inactive copies of
cell 0. Early stopping and the best-state copy follow :func:`brainvla_jax.train.loop.fit` per cell
(``better = not nan and value < best``; stop after ``patience`` non-improving evaluations).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def progress_bar(total: int, desc: str, unit: str, enabled: bool):
    """A tqdm bar over a group's steps or epochs (stderr); disabled, its ``update``/``close`` do nothing."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, leave=False)


def stack(trees: Sequence[Any]) -> Any:
    """Stack pytrees of equal structure on a new leading axis; static fields come from ``trees[0]``
    (two optax transformations built by the same call are equal in function, not in identity)."""
    leaves0, treedef = jax.tree.flatten(trees[0])
    all_leaves = [leaves0] + [jax.tree.leaves(t) for t in trees[1:]]
    for i, lv in enumerate(all_leaves[1:], 1):
        if len(lv) != len(leaves0) or any(np.shape(a) != np.shape(b) for a, b in zip(lv, leaves0)):
            raise ValueError(f"cell {i} has another parameter structure/shapes than cell 0; cells of different "
                             "shapes must go to different groups (sweep.run groups them by program).")
    return jax.tree.unflatten(treedef, [jnp.stack(xs) for xs in zip(*all_leaves)])


def _cell_leaf(x, k: int):
    if not isinstance(x, jax.Array) or len(x.sharding.device_set) == 1:
        return x[k]
    for shard in x.addressable_shards:
        sl = shard.index[0] if shard.index else slice(None)
        start = sl.start or 0
        stop = x.shape[0] if sl.stop is None else sl.stop
        if start <= k < stop:
            return jax.device_put(np.asarray(shard.data)[k - start])
    raise ValueError(f"cell {k} is on another process's devices; gather the cells first (sweep.run does).")


def unstack(tree: Any, k: int) -> Any:
    """Cell ``k`` of a stacked pytree, on the default device. A cell-sharded leaf is read from the one shard that
    holds the cell (a host copy of that shard), never indexed as a whole: eager indexing of an array sharded over
    the mesh compiles a program with cross-device collectives, and on XLA:CPU with many virtual devices on few
    cores their rendezvous can stall until XLA aborts the process (what a suite run on 2 cores hit, twice, in
    ``test_vmapped_poyo_equals_sequential_train_poyo``)."""
    return jax.tree.map(lambda x: _cell_leaf(x, k), tree)


def pad_cells(trees: list, n_devices: int) -> tuple[list, int]:
    """Pad a list of per-cell trees with copies of the first to a multiple of ``n_devices``."""
    k = len(trees)
    kp = int(math.ceil(k / n_devices) * n_devices)
    return list(trees) + [trees[0]] * (kp - k), k


def cell_mesh(devices=None) -> Mesh:
    """A 1-D mesh ``("cells",)`` over this process's devices (multi-process: each process its own)."""
    devs = list(jax.local_devices() if devices is None else devices)
    return Mesh(np.array(devs), ("cells",))


def _where(active, new, old):
    def one(n, o):
        a = active.reshape(active.shape + (1,) * (n.ndim - 1))
        return jnp.where(a, n, o)

    return jax.tree.map(one, new, old)


class CellProgram:
    """The jitted, sharded programs of one group of cells.

    step_fn(state, batch) -> (state, metrics): one cell's pure train step (e.g. ``make_train_step(loss)``);
    make_batch(shared, per_cell) -> batch: one cell's batch from the shared arrays and its own;
    eval_fn(state, shared, per_cell) -> pytree of scalars/arrays: one cell's evaluation on a shared batch.
    """

    def __init__(self, step_fn: Callable, make_batch: Callable, eval_fn: Callable | None = None,
                 mesh: Mesh | None = None):
        self.mesh = mesh or cell_mesh()
        self.n_devices = self.mesh.devices.size
        self.cells = NamedSharding(self.mesh, P("cells"))
        self.repl = NamedSharding(self.mesh, P())

        def one(state, shared, per_cell):
            return step_fn(state, make_batch(shared, per_cell))

        def step(state, shared, per_cell, active):
            new, metrics = jax.vmap(one, in_axes=(0, None, 0))(state, shared, per_cell)
            return _where(active, new, state), metrics

        self._step = jax.jit(step, in_shardings=(self.cells, self.repl, self.cells, self.cells),
                             out_shardings=(self.cells, self.cells), donate_argnums=0)
        self._select = jax.jit(lambda better, cur, best: _where(better, cur, best),
                               in_shardings=(self.cells, self.cells, self.cells), out_shardings=self.cells)
        self._eval = None
        if eval_fn is not None:
            self._eval = jax.jit(jax.vmap(eval_fn, in_axes=(0, None, 0)),
                                 in_shardings=(self.cells, self.repl, self.cells), out_shardings=self.cells)

    def put_cells(self, tree):
        return jax.device_put(tree, self.cells)

    def put_shared(self, tree):
        return jax.device_put(tree, self.repl)

    def step(self, state, shared, per_cell, active):
        return self._step(state, self.put_shared(shared), self.put_cells(per_cell), self.put_cells(active))

    def evaluate(self, state, shared, per_cell):
        return self._eval(state, self.put_shared(shared), self.put_cells(per_cell))

    def select(self, better, cur, best):
        """``best`` with the cells where ``better`` replaced by ``cur`` (a copy, the loop donates ``cur``)."""
        return self._select(self.put_cells(np.asarray(better)), cur, best)


class EarlyStopping:
    """Per-cell best value / bad-evaluation count / stop flag with :func:`train.loop.fit`'s rules
    (``train.run.improves``: not NaN and better than the best by more than ``min_delta``)."""

    def __init__(self, k: int, patience: int | None, mode: str = "min", min_delta: float = 0.0):
        self.best = [None] * k
        self.best_step = [None] * k
        self.bad = [0] * k
        self.stopped = np.zeros(k, bool)
        self.patience, self.mode, self.min_delta = patience, mode, min_delta

    def update(self, values: Sequence[float], step: int, active: np.ndarray) -> np.ndarray:
        """Record one evaluation of the active cells; returns the bool mask of cells that improved."""
        from brainvla_jax.train.run import improves

        better = np.zeros(len(values), bool)
        for c, v in enumerate(values):
            if not active[c]:
                continue
            if improves(float(v), self.best[c], self.mode, self.min_delta):
                self.best[c], self.best_step[c], self.bad[c] = v, step, 0
                better[c] = True
            else:
                self.bad[c] += 1
                if self.patience is not None and self.bad[c] >= self.patience:
                    self.stopped[c] = True
        return better
