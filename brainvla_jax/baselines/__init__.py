"""The Table 1 baselines: a registry of names, their table labels and how the binned ones are trained.

Every baseline decodes the held-out test sessions causally from the same binned inputs and splits; the
pipeline (:func:`brainvla_jax.stages.baselines.run_baselines`) scores R² in velocity units and open-loop replay SR.
Labels say "transductive" where unlabelled held-out neural data are used (CycleGAN+WF, NoMAD-inspired:
alignment training on the test session's activity; SPINT: unit embeddings from it, no gradient updates), and
the NDT3-style row says that its previous-behaviour inputs are the model's own predictions.

>>> resolve_baselines("wiener, ndt3")
['wiener', 'ndt3']
>>> resolve_baselines("all")[:4]
['wiener', 'lstm', 'cyclegan', 'poyo']
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class BaselineSpec:
    name: str
    label: str
    transductive: bool = False


#: In the paper's Table 1 order.
BASELINES: dict[str, BaselineSpec] = {s.name: s for s in (
    BaselineSpec("wiener", "Wiener filter"),
    BaselineSpec("lstm", "RNN (LSTM)"),
    BaselineSpec("cyclegan", "CycleGAN+WF (transductive)", True),
    BaselineSpec("poyo", "POYO"),
    BaselineSpec("ndt2", "NDT2-style"),
    BaselineSpec("nomad", "NoMAD-inspired (transductive)", True),
    BaselineSpec("spint", "SPINT (transductive)", True),
    BaselineSpec("ndt3", "NDT3-style (prev. behaviour: own predictions)"),
)}
#: The rows the quickstart runs unless asked for ``all``.
DEFAULT_BASELINES = ("wiener", "lstm", "poyo")
#: The binned neural baselines of :func:`train_and_decode`.
BINNED_BASELINES = ("cyclegan", "nomad", "spint", "ndt2", "ndt3")
#: AdamW learning rates of the binned baselines where not the default 1e-3 (ours): the NDT3-style
#: Transformer is far from converged after the quickstart's 150 steps at 1e-3 (tiny D1 R² 0.04 at 3e-3, 0.08 at 6e-3).
LEARNING_RATES = {"ndt3": 6e-3}
#: Group names accepted by :func:`resolve_baselines`.
GROUPS = {"all": tuple(BASELINES), "default": DEFAULT_BASELINES, "extra": BINNED_BASELINES, "none": ()}


def resolve_baselines(which: str | Sequence[str]) -> list[str]:
    """Baseline names from a comma-separated string or a list; groups ``all``, ``default``, ``extra``,
    ``none`` expand. Unknown names raise a ValueError listing the choices, with a "did you mean"."""
    from brainvla_jax.config import did_you_mean

    items = which.split(",") if isinstance(which, str) else list(which)
    out: list[str] = []
    for w in (str(x).strip() for x in items):
        if not w:
            continue
        names = GROUPS.get(w, (w,))
        for n in names:
            if n not in BASELINES:
                raise ValueError(f"unknown baseline {n!r}. Available: {', '.join(BASELINES)} (or "
                                 f"{', '.join(GROUPS)}).{did_you_mean(n, list(BASELINES) + list(GROUPS))}")
            if n not in out:
                out.append(n)
    return out


def label(name: str) -> str:
    return BASELINES[resolve_baselines([name])[0]].label


def train_and_decode(name: str, cfg, train: Sequence[dict], val: Sequence[dict], test: dict[str, dict],
                     run_dir: str | Path | None = None, progress: bool = False, train_stats=None,
                     test_stats: dict | None = None) -> dict[str, np.ndarray]:
    """Train one binned baseline and decode the test sessions; {session: float32 [T, D] velocity}.

    Args:
      name: one of :data:`BINNED_BASELINES`.
      cfg: a :class:`brainvla_jax.config.PipelineConfig`: ``binned_baseline_epochs`` (else ``baseline_epochs``) /
        ``baseline_patience`` / ``baseline_steps_per_epoch`` (capped at 50 steps per epoch like the LSTM's) set
        the budget; the model
        size preset follows ``cfg.encoder`` ("paper" or "tiny").
      train, val: session dicts with ``counts [T, N]``, ``velocity [T, D]``, ``mask [T]`` and optional
        ``segments`` [(start, stop)] (episode bins: SPINT calibration anchors).
      test: {session: dict with ``counts`` and optional ``segments``} — only unlabelled data are used.
      run_dir: the CSV log of the training run goes to ``run_dir/log.csv``, those of per-session alignment runs
        to ``run_dir/align-<session>/log.csv``.
      train_stats, test_stats: the z-scoring of the non-transductive NDT2/NDT3-style rows: one (mean, std) for
        every training/validation session and {session: (mean, std)} for decoding (the causal protocol of
        ``PipelineConfig.baseline_norm``); None: each session's own statistics. The transductive rows
        (CycleGAN+WF, NoMAD, SPINT) always use the held-out session's own unlabelled activity, by design.
    """
    from brainvla_jax.baselines.binned import TrainBudget

    if name not in BINNED_BASELINES:
        raise ValueError(f"train_and_decode trains {', '.join(BINNED_BASELINES)}; got {name!r}.")
    size = "paper" if cfg.encoder == "paper" else "tiny"
    spe = None if cfg.baseline_steps_per_epoch is None else min(50, cfg.baseline_steps_per_epoch)
    epochs = cfg.baseline_epochs if cfg.binned_baseline_epochs is None else cfg.binned_baseline_epochs
    budget = TrainBudget(max_epochs=epochs, patience=cfg.baseline_patience, steps_per_epoch=spe,
                         batch_size=64 if size == "paper" else 32, lr=LEARNING_RATES.get(name, 1e-3),
                         progress=progress)
    tr = [(a["counts"], a["velocity"], a["mask"]) for a in train]
    va = [(a["counts"], a["velocity"], a["mask"]) for a in val]
    trials = lambda a: [tuple(ab) for ab in a.get("segments", [])]  # noqa: E731  (start, stop) episode bins
    if name == "cyclegan":
        from brainvla_jax.baselines import cyclegan as m

        dec = m.fit_cyclegan_wf(tr, size)
        return {s: m.predict_cyclegan_wf(m.align_cyclegan(dec, a["counts"], budget.in_dir(run_dir, f"align-{s}"))[0],
                                         a["counts"]) for s, a in test.items()}
    if name == "nomad":
        from brainvla_jax.baselines import nomad as m

        dec, _ = m.train_nomad(tr, va, size, budget.in_dir(run_dir, ""))
        return {s: m.predict_nomad(m.align_nomad(dec, a["counts"], budget.in_dir(run_dir, f"align-{s}"))[0],
                                   a["counts"]) for s, a in test.items()}
    if name == "spint":
        from brainvla_jax.baselines import spint as m

        dec, _ = m.train_spint(tr, va, size, budget.in_dir(run_dir, ""), train_anchors=[trials(a) for a in train],
                               val_anchors=[trials(a) for a in val])
        return {s: m.predict_spint(dec, a["counts"], anchors=trials(a) or None) for s, a in test.items()}
    if name == "ndt2":
        from brainvla_jax.baselines import ndt2 as m

        dec, _ = m.train_ndt2(tr, va, size, budget.in_dir(run_dir, ""), stats=train_stats)
        return {s: m.predict_ndt2(dec, a["counts"], stats=(test_stats or {}).get(s)) for s, a in test.items()}
    from brainvla_jax.baselines import ndt3 as m

    dec, _ = m.train_ndt3(tr, va, size, budget.in_dir(run_dir, ""), stats=train_stats)
    return {s: m.predict_ndt3(dec, a["counts"], segments=a.get("segments") or None, stats=(test_stats or {}).get(s))
            for s, a in test.items()}
