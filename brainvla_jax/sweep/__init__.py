"""Sweeps: grids of cells over named axes (variant, data fraction, seed, any PipelineConfig field) for one
dataset, trained K-at-a-time in one vmapped, sharded program per group, cached per cell, and written as one
tidy table plus a plot (docs/sweeps.md).

>>> from brainvla_jax.sweep import Sweep, run_sweep
"""

from brainvla_jax.sweep.run import cli_main, read_table, register_runner, run_sweep
from brainvla_jax.sweep.spec import VARIANTS, Cell, Sweep

__all__ = ["Cell", "Sweep", "VARIANTS", "cli_main", "read_table", "register_runner", "run_sweep"]
