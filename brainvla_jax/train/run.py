"""The one training loop, framework-agnostic: every trainer (the JAX encoder, POYO, the binned baselines, the
LSTM, the torch stage B) runs through :func:`run_loop` and its run-directory contract.

A trainer supplies
- a step ``step_fn(state, batch, step) -> (state, metrics)`` (a jitted JAX step, a torch optimizer step, a
  numpy update: the loop never looks inside the state) and ``batch_fn(step) -> batch``, a pure function of the
  step, so that a resumed run replays the same batches;
- optionally ``eval_fn(state) -> {name: float}`` (early stopping on ``cfg.monitor``);
- optionally checkpoint hooks (:class:`Checkpoints`: ``steps``, ``save``, ``restore`` and, where the loop
  should prune, ``delete``) that know how to put its state on disk (orbax for JAX, the OFT layout for stage B).

The loop owns when and which: resume from the newest checkpoint that restores (and belongs to this run),
restoring the early-stopping state (best value, best step, non-improving evaluations, elapsed time) with it;
the CSV logs trimmed to the resumed step; evaluation, patience, the best and the latest checkpoints (the last
``cfg.keep``; the best one is never pruned); a stopped run stays stopped. No jax, no torch here.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Protocol, runtime_checkable

import numpy as np
from tqdm.auto import tqdm


def _loggers():
    """The sibling ``loggers`` module; loaded from its file where this module runs on its own (no package, so no
    jax: tests/test_train.py's host trainer)."""
    if __package__:
        from brainvla_jax.train import loggers
        return loggers
    import importlib.util

    name = "brainvla_train_loggers"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, os.path.join(os.path.dirname(__file__), "loggers.py"))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


HostStepFn = Callable[[Any, Any, int], tuple[Any, Mapping[str, Any]]]

#: The early-stopping / bookkeeping state a checkpoint carries (its JSON meta) and a resume restores.
LOOP_STATE = ("best_value", "best_step", "bad_evals", "elapsed", "stopped_early")


def fresh_loop_state() -> dict:
    return {"best_value": None, "best_step": None, "bad_evals": 0, "elapsed": 0.0, "stopped_early": False}


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Loop settings.

    Attributes:
      total_steps: optimizer steps to run (the run ends at step ``total_steps``).
      ckpt_every: checkpoint period in steps (0 = only at the end); needs checkpoints (``ckpt_dir``).
      eval_every: evaluation period in steps (0 = never); needs ``eval_fn``.
      eval_at_end: also evaluate at the last step when it is not a multiple of ``eval_every``.
      patience: stop after this many consecutive non-improving evaluations (None = never stop).
      min_delta: an evaluation improves when it beats the best by more than this.
      log_path: CSV log file (step, train metrics, ``val_*`` metrics, time); None = no file.
      ckpt_dir: checkpoint directory (``best/`` inside holds the best evaluation's state for :func:`fit`).
      resume: continue from the newest checkpoint of this run if there is one.
      keep: latest checkpoints kept (None = all); the best one is kept besides.
      log_every: train-metric logging period (each logged step syncs the host).
      monitor, mode: evaluation metric (a key of ``eval_fn``'s dict) and whether lower or higher is better.
      keep_best: keep the best-evaluated state (on disk and, where the trainer can copy it, in memory).
      progress: show a tqdm bar.
    """

    total_steps: int
    ckpt_every: int = 0
    eval_every: int = 0
    patience: int | None = None
    log_path: str | None = None
    ckpt_dir: str | None = None
    resume: bool = False
    keep: int | None = 3
    log_every: int = 1
    monitor: str = "loss"
    mode: Literal["min", "max"] = "min"
    keep_best: bool = True
    progress: bool = True
    desc: str = "train"
    min_delta: float = 0.0
    eval_at_end: bool = False

    def __post_init__(self):
        for name in ("total_steps", "ckpt_every", "eval_every", "log_every"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"LoopConfig.{name} must be an int >= 0, got {v!r}.")
        if self.log_every < 1 or (self.keep is not None and self.keep < 1):
            raise ValueError(f"log_every and keep must be >= 1 (keep: or None), got {self.log_every}, {self.keep}.")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"patience must be >= 1 or None, got {self.patience}.")
        if self.mode not in ("min", "max"):
            raise ValueError(f"mode must be 'min' or 'max', got {self.mode!r}.")
        if self.resume and not self.ckpt_dir:
            raise ValueError("resume=True needs ckpt_dir (where the checkpoints to resume from are).")
        if not (self.min_delta >= 0):
            raise ValueError(f"min_delta must be >= 0, got {self.min_delta!r}.")


@dataclasses.dataclass
class History:
    """What the loop returns beside the final state.

    ``rows``: one dict per logged step (``step``, train metrics, ``val_*`` unless the evaluations have their own
    log, ``time``), including the rows of earlier (resumed) runs; ``evals``: the evaluation rows (also those of
    earlier runs); ``best_state``: the best-evaluated state (None without evaluation or an in-memory copy).
    """

    rows: list[dict]
    best_step: int | None = None
    best_value: float | None = None
    stopped_early: bool = False
    best_state: Any = None
    evals: list[dict] = dataclasses.field(default_factory=list)
    start_step: int = 0  # the step this call started from (> 0 after a resume)

    def column(self, name: str) -> list:
        """Values of one column over the rows that have it."""
        return [r[name] for r in self.rows if r.get(name) is not None]


class Rejected(ValueError):
    """A checkpoint hook's reason not to resume from a checkpoint (reported as it is, without a type name)."""


@runtime_checkable
class Checkpoints(Protocol):
    """Save/restore hooks of one trainer's state. ``restore`` raises on a checkpoint that must not be resumed
    from (damaged, of another run, wrong tree); the loop then tries the next older one. A ``delete(step)`` method,
    if present, lets the loop prune to ``cfg.keep`` (orbax's CheckpointManager prunes itself: no delete); a
    ``label(step)`` method names a checkpoint in messages (default ``checkpoint <step>``)."""

    def steps(self) -> list[int]: ...

    def save(self, step: int, state: Any, meta: dict) -> None: ...

    def restore(self, step: int, like: Any) -> tuple[Any, dict]: ...


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def restore_newest(ckpts: Checkpoints, like, run_id: str | None = None, report=None, where: str = ""
                   ) -> tuple[Any, dict, int] | None:
    """The newest checkpoint that restores and (with ``run_id``) belongs to this run, as ``(state, meta,
    step)``; None if there is none. Every newer one it had to skip is reported with the reason."""
    report = report or _stderr
    label = getattr(ckpts, "label", lambda s: f"checkpoint {s}")
    for step in sorted(ckpts.steps(), reverse=True):
        try:
            state, meta = ckpts.restore(step, like)
        except Rejected as e:
            report(f"resume: skipping {label(step)}{where}: {e}")
            continue
        except Exception as e:  # orbax / tensorstore / torch raise many types for a damaged checkpoint
            msg = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
            report(f"resume: skipping {label(step)}{where}: {type(e).__name__}: {msg}")
            continue
        if run_id is not None and meta.get("run_id") not in (None, run_id):
            report(f"resume: skipping {label(step)}{where}: it belongs to another run")
            continue
        return state, meta, step
    return None


class CsvLog:
    """Append-only CSV of rows; the header grows (file rewritten atomically) when new keys appear.

    On resume the rows after the restored step are dropped (the kept ones are rewritten as they were), so a
    killed run leaves no duplicates; a row cut short by a kill is dropped too. Floats are written with ``repr``
    (exact round trip). ``header``: a fixed header instead (written at once); ``row_fn(row) -> row`` maps a
    loop row to the file's row (e.g. preformatted strings); ``time_column``: end every row with ``time``.
    """

    def __init__(self, path: str | os.PathLike | None, resume_step: int | None, *, header: list[str] | None = None,
                 row_fn: Callable[[dict], dict] | None = None, time_column: bool = True):
        if row_fn is not None and header is None:
            raise ValueError("CsvLog: row_fn needs a fixed header (the file's columns).")
        self.path = None if path is None else os.fspath(path)
        self.rows: list[dict] = []
        self.fixed = header is not None
        self.header: list[str] = list(header or [])
        self.row_fn = row_fn
        self.time_column = time_column
        self._raw: list[list[str]] = []
        path = self.path
        if path and resume_step is not None and os.path.exists(path):
            with open(path, newline="") as f:
                reader = csv.reader(f)
                head = next(reader, None) or []
                for cells in reader:
                    if len(cells) != len(head) or not cells or not cells[0].isdigit():
                        continue  # a row cut short by a kill mid-append is dropped (it is recomputed)
                    try:
                        row = {k: _parse(k, v) for k, v in zip(head, cells)}
                    except ValueError:
                        continue
                    if row["step"] <= resume_step:
                        self.rows.append(row)
                        self._raw.append(cells)
            if not self.fixed or head == self.header:
                self.header = head
            else:  # a log of a different layout: keep what it has under the new header
                self._raw = [[_fmt(r.get(k)) for k in self.header] for r in self.rows]
            self._rewrite()
        elif path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            if os.path.exists(path):
                os.remove(path)  # a fresh (not resumed) run starts a fresh log
            if self.fixed:
                self._rewrite()

    def _rewrite(self):
        if not self.path:
            return
        from brainvla_jax import outputs

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.header)
        w.writerows(self._raw)
        outputs.write_text(self.path, buf.getvalue(), "training log", lock=False)

    def append(self, row: dict):
        self.rows.append(row)
        if not self.path:
            return
        out = self.row_fn(row) if self.row_fn is not None else row
        new = [] if self.fixed else [k for k in out if k not in self.header]
        if new:
            keys = [k for k in self.header if k != "time"] + [k for k in new if k != "time"]
            self.header = ["step"] + [k for k in keys if k != "step"] + (["time"] if self.time_column else [])
            self._raw = [[_fmt(r.get(k)) for k in self.header] for r in self.rows[:-1]]
            self._raw.append([_fmt(out.get(k)) for k in self.header])
            self._rewrite()
            return
        cells = [_fmt(out.get(k)) for k in self.header]
        self._raw.append(cells)
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow(cells)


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


def improves(value: float, best: float | None, mode: str = "min", min_delta: float = 0.0) -> bool:
    """The loop's rule for an evaluation that improves: not NaN, and the first one or better than ``best`` by
    more than ``min_delta`` (``mode`` "min": lower is better; "max": higher). The sweep's per-cell early
    stopping (``sweep.engine.EarlyStopping``) uses it too."""
    if math.isnan(value):
        return False
    if best is None:
        return True
    return value < best - min_delta if mode == "min" else value > best + min_delta


def _prune(ckpts: Checkpoints, keep: int | None, protect: set) -> None:
    if keep is None or not hasattr(ckpts, "delete"):
        return
    steps = sorted(ckpts.steps())
    for s in steps[:-keep]:
        if s not in protect:
            ckpts.delete(s)


def _resume(init_state, cfg: LoopConfig, ckpts, run_id, report, where, strict: bool):
    """(state, loop state, resumed step or None): the newest checkpoint of this run when ``cfg.resume``."""
    meta = fresh_loop_state()
    if cfg.resume and ckpts is not None:
        found = restore_newest(ckpts, init_state, run_id, report, where=where)
        if found is not None:
            state, saved, start = found
            meta.update({k: saved[k] for k in LOOP_STATE if k in saved})
            return state, meta, start
        if strict and ckpts.steps():
            raise ValueError(f"--resume: none of the {len(ckpts.steps())} checkpoints in {cfg.ckpt_dir} restores "
                             "(see above); pass --force to discard them and start over.")
    return init_state, meta, None


def _evaluate(eval_fn, state, done: int, cfg: LoopConfig, meta: dict, prefix: str):
    """One evaluation: (log row, monitored value, improved, stop); updates the loop state ``meta``."""
    val = {k: float(v) for k, v in eval_fn(state).items()}
    if cfg.monitor not in val:
        raise ValueError(f"LoopConfig.monitor={cfg.monitor!r} is not a key of eval_fn's result "
                         f"{sorted(val)}; set monitor to one of them.")
    value, stop = val[cfg.monitor], False
    improved = improves(value, meta["best_value"], cfg.mode, cfg.min_delta)
    if improved:
        meta.update(best_value=value, best_step=done, bad_evals=0)
    else:
        meta["bad_evals"] += 1
        if cfg.patience is not None and meta["bad_evals"] >= cfg.patience:
            stop = meta["stopped_early"] = True
    return {"step": done, **{f"{prefix}{k}": v for k, v in val.items()}}, value, improved, stop


def run_loop(init_state, step_fn: HostStepFn, batch_fn: Callable[[int], Any], cfg: LoopConfig, *,
             eval_fn: Callable[[Any], Mapping[str, float]] | None = None, ckpts: Checkpoints | None = None,
             best_ckpts: Checkpoints | None = None, run_id: str | None = None, start_step: int = 0,
             snapshot: Callable[[Any], Any] | None = None, strict_resume: bool = False,
             eval_log_path: str | os.PathLike | None = None, eval_prefix: str = "val_",
             log_header: list[str] | None = None, log_row: Callable[[dict], dict] | None = None,
             report=None, where: str | None = None, loggers=None) -> tuple[Any, History]:
    """Run ``step_fn`` from the start (or the newest checkpoint of this run) to ``cfg.total_steps``.

    (One function on purpose: the order within a step — step, log row, evaluation, checkpoint, prune — is the
    run-directory contract; about 60 lines of code beside this docstring.)

    Args:
      init_state: the initial state (also the restore template on resume).
      step_fn: ``(state, batch, step) -> (state, metrics)``; ``step`` is the number of updates before this one.
        Metrics are converted with ``float`` on logged steps only.
      batch_fn: ``batch_fn(step) -> batch``, pure in the step.
      cfg: :class:`LoopConfig`.
      eval_fn: ``eval_fn(state) -> {name: float}`` every ``cfg.eval_every`` steps (logged as
        ``eval_prefix + name``; ``cfg.monitor`` is a key of the unprefixed dict).
      ckpts: the latest checkpoints (saved every ``cfg.ckpt_every`` steps, at an early stop and at the end).
      best_ckpts: where the best evaluation's state is saved; None = the best is a checkpoint of ``ckpts``
        (saved at each improvement, never pruned).
      run_id: written into every checkpoint's meta; a resume skips checkpoints of another run.
      start_step: the step of ``init_state`` (fresh runs).
      snapshot: ``snapshot(state) -> copy`` for an in-memory best state (None: none kept in memory).
      strict_resume: raise when checkpoints exist but none restores (instead of starting over).
      eval_log_path: a CSV of the evaluation rows of its own (then they are not merged into ``cfg.log_path``).
      log_header, log_row: a fixed header and row mapping for ``cfg.log_path`` (see :class:`CsvLog`).
      report, where: how skipped checkpoints are reported (default stderr, `` in <ckpt_dir>``).
      loggers: :class:`brainvla_jax.train.loggers.Logger` s that receive every logged row (train metrics and
        evaluations, as the CSV) and are closed at the end; None: ``loggers.make_loggers`` of the CSV log's
        directory (TensorBoard if importable, W&B if requested) when there is a ``cfg.log_path``, else none.
    Returns:
      ``(final_state, History)``.
    """
    # long: the order within a step (step, log row, evaluation, checkpoint, prune) is the run-directory contract
    if eval_fn is None and cfg.patience is not None:
        raise ValueError("patience (early stopping) needs an eval_fn.")
    report = report or _stderr
    where = (f" in {cfg.ckpt_dir}" if cfg.ckpt_dir else "") if where is None else where
    state, meta, resume_step = _resume(init_state, cfg, ckpts, run_id, report, where, strict_resume)
    start = int(start_step) if resume_step is None else resume_step
    log = CsvLog(cfg.log_path, resume_step, header=log_header, row_fn=log_row,
                 time_column=log_header is None)
    elog = CsvLog(eval_log_path, resume_step, time_column=False) if eval_log_path is not None else None
    hist = History(rows=log.rows, evals=elog.rows if elog is not None else [], start_step=start)
    if elog is None:  # evaluations of earlier runs live in the rows
        hist.evals = [r for r in log.rows if any(k.startswith(eval_prefix) and v is not None
                                                 for k, v in r.items())] if eval_prefix else []
    best_state = None
    if loggers is None:
        loggers = _loggers().make_loggers(Path(cfg.log_path).parent) if cfg.log_path else []

    def finish():
        hist.best_step, hist.best_value = meta["best_step"], meta["best_value"]
        hist.stopped_early, hist.best_state = bool(meta["stopped_early"]), best_state
        return state, hist

    if meta["stopped_early"] or start >= cfg.total_steps:
        _loggers().close_all(loggers)
        return finish()

    def ckpt_meta():
        return {**meta, **({"run_id": run_id} if run_id is not None else {})}

    t0 = time.perf_counter() - float(meta["elapsed"])
    bar = tqdm(total=cfg.total_steps, initial=start, disable=not cfg.progress, desc=cfg.desc, leave=False)
    try:
        for s in range(start, cfg.total_steps):
            state, metrics = step_fn(state, batch_fn(s), s)
            done = s + 1
            last = done == cfg.total_steps
            row = None
            if done % cfg.log_every == 0 or last:
                row = {"step": done, **{k: float(v) for k, v in metrics.items()}}
                if "loss" in row:
                    bar.set_postfix(loss=f"{row['loss']:.4g}", refresh=False)
            stop = force_ckpt = False
            if eval_fn is not None and cfg.eval_every and (done % cfg.eval_every == 0 or (last and cfg.eval_at_end)):
                erow, value, improved, stop = _evaluate(eval_fn, state, done, cfg, meta, eval_prefix)
                if elog is not None:
                    elog.append(erow)
                    for lg in loggers:
                        lg.log(erow)
                else:
                    row = {**(row or {"step": done}), **erow}
                    hist.evals.append(erow)
                if improved and cfg.keep_best:
                    if snapshot is not None:
                        best_state = snapshot(state)
                    if best_ckpts is not None:
                        best_ckpts.save(done, state, {"value": value, **({"run_id": run_id} if run_id else {})})
                    else:
                        force_ckpt = True  # the best is a checkpoint of ckpts (kept when pruning)
            meta["elapsed"] = time.perf_counter() - t0
            if row is not None:
                row["time"] = meta["elapsed"]
                log.append(row)
                for lg in loggers:
                    lg.log(row)
            if ckpts is not None and ((cfg.ckpt_every and done % cfg.ckpt_every == 0) or stop or last or force_ckpt):
                ckpts.save(done, state, ckpt_meta())
                protect = {meta["best_step"]} if best_ckpts is None and cfg.keep_best else set()
                _prune(ckpts, cfg.keep, protect)
            bar.update(1)
            if stop:
                break
    finally:
        bar.close()
        _loggers().close_all(loggers)
    return finish()
