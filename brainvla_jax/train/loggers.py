"""Pluggable training loggers: what :func:`brainvla_jax.train.run.run_loop` sends every logged row to.

The CSV log (``run.CsvLog``, ``log.csv`` of the run directory) is always written; beside it:

- ``tensorboard`` — event files under ``<run dir>/tensorboard/`` through ``tensorboardX`` or
  ``torch.utils.tensorboard`` (whichever imports; neither is a dependency). Used whenever one is importable
  ("auto"), or on request (then a clear error if neither is);
- ``wandb`` — Weights & Biases, only when requested (``brainvla --logger wandb ...`` or
  ``BRAINVLA_LOGGER=wandb``); ``wandb`` is imported only then, with a clear error if it is not installed.

A logger is anything with ``log(row)`` (``row``: ``{"step": int, name: float, ...}``, train metrics and
``val_*`` evaluations, as the CSV row) and ``close()``.

>>> seen = ListLogger(); seen.log({"step": 1, "loss": 0.5}); seen.rows
[{'step': 1, 'loss': 0.5}]
"""

from __future__ import annotations

import importlib
import math
import os
import sys
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

#: The names ``--logger`` / ``BRAINVLA_LOGGER`` take (comma-separated); "auto" = TensorBoard if importable.
LOGGERS = ("auto", "csv", "tensorboard", "wandb", "none")
ENV = "BRAINVLA_LOGGER"


@runtime_checkable
class Logger(Protocol):
    def log(self, row: Mapping[str, Any]) -> None: ...

    def close(self) -> None: ...


class ListLogger:
    """Keeps the rows in memory (tests, notebooks)."""

    def __init__(self):
        self.rows: list[dict] = []
        self.closed = False

    def log(self, row):
        self.rows.append(dict(row))

    def close(self):
        self.closed = True


def _import_without_torch(name: str):
    """Import ``name`` in a process that has not loaded torch without letting it load torch.

    tensorboardX's writer module runs ``try: import torch`` at import time (only to accept torch tensors), which
    would load all of torch (≈ 2 s, hundreds of MB) into every JAX-only run just because tensorboardX is
    installed; the JAX core never imports torch. While ``sys.modules["torch"]`` is None that import fails, and
    tensorboardX falls back to numpy; the entry is removed afterwards, so a later ``import torch`` works."""
    if "torch" in sys.modules:
        return importlib.import_module(name)
    sys.modules["torch"] = None
    try:
        return importlib.import_module(name)
    finally:
        if sys.modules.get("torch", 0) is None:
            del sys.modules["torch"]


def _summary_writer():
    """The first importable SummaryWriter class (tensorboardX, then torch's if torch is loaded), or None."""
    # torch's writer only where torch is already loaded (vla_bridge): the JAX core never imports torch
    for mod in ("tensorboardX",) + (("torch.utils.tensorboard",) if "torch" in sys.modules else ()):
        try:
            return _import_without_torch(mod).SummaryWriter
        except Exception:  # ImportError, or torch's "TensorBoard logging requires TensorBoard" error
            continue
    return None


def tensorboard_available() -> bool:
    return _summary_writer() is not None


class TensorBoardLogger:
    """Scalars of every row (``add_scalar(name, value, step)``) into ``log_dir``'s event files.

    A NaN is a metric not computed at that step (e.g. align-only stage C's ``action_loss``): it is left out of the
    event file (the CSV log keeps it), since TensorBoard would only plot a gap and warn once per value."""

    def __init__(self, log_dir: str | os.PathLike):
        writer = _summary_writer()
        if writer is None:
            raise ValueError("the tensorboard logger needs tensorboardX or torch.utils.tensorboard (with the "
                             "tensorboard package); neither imports here. Fix: pip install tensorboardX, or drop "
                             "'tensorboard' from --logger.")
        self.writer = writer(str(log_dir))

    def log(self, row):
        step = int(row["step"])
        for k, v in row.items():
            if k != "step" and v is not None and not math.isnan(float(v)):
                self.writer.add_scalar(k, float(v), step)

    def close(self):
        self.writer.flush()
        self.writer.close()


class WandbLogger:
    """``wandb.log(row, step=step)`` into a run started in ``run_dir`` (``config``: the run record)."""

    def __init__(self, run_dir: str | os.PathLike, config: Mapping | None = None, project: str = "brainvla"):
        try:
            import wandb
        except ImportError:
            raise ValueError("--logger wandb: the wandb package is not installed. Fix: pip install wandb (and "
                             "`wandb login`), or use --logger auto (CSV + TensorBoard if installed).") from None
        if config is None:  # the run record of the run directory (brainvla_jax.train.rundir.write_record)
            import json

            from brainvla_jax.train.rundir import RECORD_FILE

            rec = Path(run_dir) / RECORD_FILE
            config = json.loads(rec.read_text()) if rec.is_file() else {}
        self.wandb = wandb
        self.run = wandb.init(project=project, dir=str(run_dir), name=Path(run_dir).name, config=dict(config or {}),
                              reinit=True)

    def log(self, row):
        self.run.log({k: v for k, v in row.items() if k != "step" and v is not None}, step=int(row["step"]))

    def close(self):
        self.run.finish()


def requested(names: str | Sequence[str] | None = None) -> list[str]:
    """The logger names asked for (``names``, else ``$BRAINVLA_LOGGER``, else "auto"), validated."""
    if names is None:
        names = os.environ.get(ENV, "auto")
    items = [n.strip() for n in (names.split(",") if isinstance(names, str) else names) if n.strip()]
    for n in items:
        if n not in LOGGERS:
            from brainvla_jax.config import did_you_mean

            raise ValueError(f"unknown logger {n!r}; expected a comma-separated list of {', '.join(LOGGERS)}."
                             f"{did_you_mean(n, LOGGERS)}")
    return items or ["auto"]


def make_loggers(run_dir: str | os.PathLike, names: str | Sequence[str] | None = None,
                 config: Mapping | None = None) -> list[Logger]:
    """The extra loggers (beside the CSV log) of a run writing into ``run_dir``."""
    names = requested(names)
    out: list[Logger] = []
    if "tensorboard" in names:
        out.append(TensorBoardLogger(Path(run_dir) / "tensorboard"))
    elif "auto" in names and tensorboard_available():
        try:
            out.append(TensorBoardLogger(Path(run_dir) / "tensorboard"))
        except Exception as exc:  # "auto" never stops a run: the CSV log is always written
            print(f"warning: TensorBoard logging off ({exc})", file=sys.stderr)
    if "wandb" in names:
        out.append(WandbLogger(run_dir, config))
    return out


def close_all(loggers: Sequence[Logger]) -> None:
    for lg in loggers:
        try:
            lg.close()
        except Exception as e:  # a logger failing at close must not lose the run's result
            print(f"logger {type(lg).__name__} failed to close: {e}", file=sys.stderr)
