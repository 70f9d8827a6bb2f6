"""The sweep spec: a grid over named axes for one dataset, expanded into cells.

A :class:`Sweep` names an episode store (one dataset), a base pipeline preset and ordered axes. An axis is
``variant`` (which trainer: :data:`VARIANTS`), ``fraction`` (of the training episodes of every session, as
``StoreSampler(fraction=)``), ``seed`` (initialisation, dropout keys and data order), or any
:class:`~brainvla_jax.config.PipelineConfig` field (``lstm_hidden``, ``poyo_steps``, ``lambda_align``...).
``fixed`` sets fields for every cell. :meth:`Sweep.cells` is the Cartesian product in axis order; each
:class:`Cell` holds its resolved config and an id derived from the hash of that resolved config (and of the
data identity), so a changed cell gets a new id and is recomputed, and no two configs share a cache entry.

TOML form (``brainvla sweep --spec sweep.toml --out DIR``)::

    store = "runs/m2/episodes.h5"
    dataset = "m2"
    preset = "debug-d2"
    [axes]
    variant = ["poyo", "lstm"]
    fraction = [0.25, 1.0]
    seed = [0, 1, 2]
    [fixed]
    poyo_steps = 20

>>> s = Sweep(store="s.h5", dataset="m2", preset="debug-d2", axes={"seed": [0, 1], "variant": ["lstm"]})
>>> [c.axes for c in s.cells(data_id={})]
[{'seed': 0, 'variant': 'lstm'}, {'seed': 1, 'variant': 'lstm'}]
>>> Sweep(store="s.h5", dataset="m2", preset="debug-d2", axes={"lstm_hiden": [8]})
Traceback (most recent call last):
...
ValueError: unknown sweep axis 'lstm_hiden'. Axes are variant, fraction, seed or a PipelineConfig field. Did you mean 'lstm_hidden'?
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import tomllib
from pathlib import Path
from typing import Any, Mapping

from brainvla_jax.config import PIPELINES, PipelineConfig, did_you_mean, get_pipeline
from brainvla_jax.train import rundir

#: Trainers a cell can name (``variant``): JAX ones of :mod:`brainvla_jax.sweep.trainers` and the binned Table 1
#: baselines of :mod:`brainvla_jax.sweep.binned_cells` (named as ``brainvla baselines --which``), plus any name
#: registered with a per-cell runner (:func:`brainvla_jax.sweep.run.register_runner`, e.g. torch stage B).
VARIANTS = ("poyo", "lstm", "mlp", "ndt2", "spint", "ndt3", "nomad", "cyclegan")
#: Trainers whose results changed after cells were cached: the revision enters such a cell's key, so a sweep
#: recomputes the cells an older trainer cached instead of reusing them (other variants keep their ids).
#: lstm 2: training and test sessions z-scored as ``baseline_norm`` says (before: each test session with its
#: own whole-session statistics, non-causal).
TRAINER_REVISIONS = {"lstm": 2}
#: Axes that are not PipelineConfig fields.
SPECIAL_AXES = ("variant", "fraction", "seed")
#: How a fraction < 1 picks its training episodes (``Sweep.subset``).
SUBSETS = ("first", "seeded")
_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(PipelineConfig) if f.name not in ("name", "dataset"))


def _check_name(name: str, where: str) -> None:
    if name in SPECIAL_AXES or name in _CONFIG_FIELDS:
        return
    raise ValueError(f"unknown sweep {where} {name!r}. Axes are variant, fraction, seed or a PipelineConfig "
                     f"field.{did_you_mean(name, SPECIAL_AXES + _CONFIG_FIELDS)}")


def _check_value(name: str, value: Any, variants: tuple[str, ...]) -> None:
    if name == "variant" and value not in variants:
        raise ValueError(f"unknown sweep variant {value!r}. Available: {', '.join(variants)}."
                         f"{did_you_mean(value, variants)}")
    if name == "fraction" and not (isinstance(value, (int, float)) and 0 < value <= 1):
        raise ValueError(f"sweep fraction must be a number in (0, 1], got {value!r}.")
    if name == "seed" and not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
        raise ValueError(f"sweep seed must be a non-negative int, got {value!r}.")


@dataclasses.dataclass(frozen=True)
class Cell:
    """One point of the grid: ``axes`` (its axis values), the resolved ``config`` and ``id``.

    ``key`` is the full fingerprint (variant, fraction, seed, resolved PipelineConfig, data identity,
    evaluation settings); ``id = "<variant>-" + sha256(key)[:12]``.
    """

    axes: dict
    variant: str
    fraction: float
    seed: int
    config: PipelineConfig
    key: dict
    id: str
    subset_seed: int | None = None  # the seed that draws the fraction's episodes (None: the first fraction)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A grid of cells over named axes for one dataset (see the module docstring).

    store: episode store path; dataset: "h1" | "m2" (checked against the store); preset: base pipeline preset;
    axes: {name: [values]} in the order the grid (and the table's columns) follows; fixed: {field: value}
    for every cell; sr: also score the success rate (D2 from the decoded velocities; D1 needs an open-loop
    replay, slower); max_test_episodes: overrides the preset's test-episode cap (None: the preset's).
    subset: which training episodes a fraction < 1 keeps in every session: ``"first"`` (the first fraction, the
    same for every seed) or ``"seeded"`` (a random subset drawn by the cell's seed: ``data.samples.keep_episodes``).
    """

    store: str
    dataset: str
    preset: str
    axes: Mapping[str, tuple] = dataclasses.field(default_factory=dict)
    fixed: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    name: str = "sweep"
    sr: bool = True
    variants: tuple[str, ...] = VARIANTS
    subset: str = "first"

    def __post_init__(self):
        if self.subset not in SUBSETS:
            raise ValueError(f"Sweep.subset must be one of {', '.join(SUBSETS)}, got {self.subset!r}."
                             f"{did_you_mean(str(self.subset), SUBSETS)}")
        if self.dataset not in ("h1", "m2"):
            raise ValueError(f"Sweep.dataset must be 'h1' or 'm2', got {self.dataset!r}.")
        base = get_pipeline(self.preset)  # "did you mean" on unknown presets
        if base.dataset != self.dataset:
            raise ValueError(f"preset {self.preset!r} is for dataset {base.dataset!r}, the sweep for "
                             f"{self.dataset!r}; pick a preset of {self.dataset!r}: "
                             f"{', '.join(n for n, p in PIPELINES.items() if p.dataset == self.dataset)}.")
        axes = {}
        for name, values in dict(self.axes).items():
            _check_name(name, "axis")
            vals = tuple(values) if isinstance(values, (list, tuple)) else (values,)
            if not vals:
                raise ValueError(f"sweep axis {name!r} has no values; give at least one.")
            if len(set(map(repr, vals))) != len(vals):
                raise ValueError(f"sweep axis {name!r} repeats a value: {list(vals)}.")
            for v in vals:
                _check_value(name, v, tuple(self.variants))
            axes[name] = vals
        fixed = dict(self.fixed)
        for name, v in fixed.items():
            _check_name(name, "fixed field")
            _check_value(name, v, tuple(self.variants))
            if name in axes:
                raise ValueError(f"{name!r} is both a sweep axis and a fixed field; keep one.")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "fixed", fixed)
        object.__setattr__(self, "variants", tuple(self.variants))
        for c in self._combos():  # every cell's config must be valid before anything trains
            self._resolve(c)

    def _combos(self):
        names = list(self.axes)
        for vals in itertools.product(*(self.axes[n] for n in names)):
            yield dict(zip(names, vals))

    def _resolve(self, axes: dict) -> tuple[str, float, int, PipelineConfig]:
        merged = {**self.fixed, **axes}
        variant = merged.pop("variant", "poyo")
        fraction = float(merged.pop("fraction", 1.0))
        seed = int(merged.pop("seed", 0))
        base = get_pipeline(self.preset)
        try:
            cfg = dataclasses.replace(base, **merged)
        except (TypeError, ValueError) as e:
            raise ValueError(f"sweep cell {axes} gives an invalid PipelineConfig: {e}") from None
        return variant, fraction, seed, cfg

    def cells(self, data_id: Mapping) -> list["Cell"]:
        """The grid's cells in axis order; ``data_id`` (e.g. ``rundir.store_identity(store)``) enters each
        cell's key, so cells of another store never reuse these results."""
        out = []
        for axes in self._combos():
            variant, fraction, seed, cfg = self._resolve(axes)
            sub = seed if self.subset == "seeded" and fraction < 1 else None
            extra = {} if sub is None else {"subset_seed": sub}  # "first" cells keep their ids
            if variant in TRAINER_REVISIONS:
                extra["revision"] = TRAINER_REVISIONS[variant]
            key = rundir.fingerprint("sweep_cell", variant=variant, fraction=fraction, seed=seed, config=cfg,
                                     data=dict(data_id), sr=self.sr, **extra)
            out.append(Cell(axes=axes, variant=variant, fraction=fraction, seed=seed, config=cfg, key=key,
                            id=f"{variant}-{rundir.digest(key)[:12]}", subset_seed=sub))
        return out

    @classmethod
    def from_toml(cls, path: str | os.PathLike, **overrides) -> "Sweep":
        """Read a TOML spec (module docstring); a relative ``store`` is relative to the spec's folder."""
        path = Path(path)
        try:
            spec = tomllib.loads(path.read_text())
        except OSError as e:
            raise ValueError(f"could not read the sweep spec {path}: {e.strerror or e}.") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path} is not valid TOML ({e}); see docs/sweeps.md for the format.") from None
        return cls.from_dict(spec, base_dir=path.parent, **overrides)

    @classmethod
    def from_dict(cls, spec: Mapping, base_dir: str | os.PathLike = ".", **overrides) -> "Sweep":
        spec = {**spec, **overrides}
        known = [f.name for f in dataclasses.fields(cls)]
        for k in spec:
            if k not in known:
                raise ValueError(f"unknown sweep spec key {k!r}. Keys: {', '.join(known)}.{did_you_mean(k, known)}")
        for k in ("store", "dataset", "preset"):
            if k not in spec:
                raise ValueError(f"the sweep spec needs {k!r} (keys: store, dataset, preset, [axes], [fixed]).")
        store = Path(os.path.expanduser(str(spec["store"])))
        if not store.is_absolute():
            store = Path(base_dir) / store
        spec = dict(spec, store=str(store))
        if "variants" in spec:
            spec["variants"] = tuple(spec["variants"])
        return cls(**spec)
