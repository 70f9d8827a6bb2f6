"""The embedded default: a spiking-population simulator that writes FALCON-format NWB files.

:func:`write_synthetic` writes H1-like (DANDI 000954) and M2-like (DANDI 000953) sessions with the same fields,
names, folder layout and session ids as the DANDI archives, so that :func:`brainvla_jax.data.falcon.load_recording`,
the official ``falcon_challenge.dataloaders.load_nwb`` and every downstream stage run on them unchanged.

Layout (ours, a DANDI download)::

    root/000954/sub-HumanPitt-held-in-calib/sub-HumanPitt-held-in-calib_ses-19250101T111740.nwb
    root/000954/sub-HumanPitt-held-in-minival/sub-HumanPitt-held-in-minival_ses-19250101T111740.nwb
    root/000954/sub-HumanPitt-held-out-calib/sub-HumanPitt-held-out-calib_ses-19250209T112327.nwb
    root/000953/sub-MonkeyN-held-in-calib/sub-MonkeyN-held-in-calib_ses-2020-10-19-Run1_behavior+ecephys.nwb
    ...

Beside each calib file: ``<stem>.groundtruth.npz`` (generative parameters, per-bin rates) and
``<stem>.groundtruth.json`` (trial variants, drift summary); ``root/brainvla_synthetic.json`` records the
preset, seed and files. Minival files hold the first 2 trials of their calib session (as on DANDI).

The simulator is three modules: :mod:`~brainvla_jax.data.synth_behaviour` (H1 task trials, M2 finger trials:
the behaviour the downstream success criteria rely on), :mod:`~brainvla_jax.data.synth_population` (the
spiking population: tuning, day-to-day drift, spikes) and :mod:`~brainvla_jax.data.synth_nwb` (the NWB and
ground-truth writer); this module holds the presets, :func:`simulate_session` (behaviour -> covariates ->
rates -> spikes) and :func:`write_synthetic`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from brainvla_jax.config import resolve_preset
from brainvla_jax.data import splits as sp
from brainvla_jax.data.falcon import BIN
from brainvla_jax.data.synth_behaviour import H1_BOARD, H1_STATES, H1_TAGS, M2_T0, h1_behaviour, m2_behaviour
from brainvla_jax.data.synth_nwb import SessionData, groundtruth_paths, write_groundtruth, write_session_nwb
from brainvla_jax.data.synth_population import (LAG_BINS, DriftConfig, day_populations, draw_spikes, seeded_rng,
                                                unit_rates)
from brainvla_jax.datasets import get_dataset


@dataclass(frozen=True)
class SynthConfig:
    """What :func:`write_synthetic` writes: session ids per split and dataset, durations, population sizes."""

    name: str
    h1_train: tuple[str, ...]
    h1_val: tuple[str, ...]
    h1_test: tuple[str, ...]
    m2_train: tuple[str, ...]
    m2_val: tuple[str, ...]
    m2_test: tuple[str, ...]
    h1_duration_s: float
    m2_duration_s: float
    n_units_h1: int = 176
    n_units_m2: int = 96
    minival: bool = True
    save_rates: bool = True  # per-bin ground-truth rates in the .groundtruth.npz
    drift: DriftConfig = field(default_factory=DriftConfig)

    def __post_init__(self):
        for d in sp.DATASETS:
            train, val, test = (getattr(self, f"{d}_{k}") for k in ("train", "val", "test"))
            for s in train:
                if s not in sp.PAPER_TRAIN[d]:
                    raise ValueError(f"SynthConfig.{d}_train: expected sessions of {sp.PAPER_TRAIN[d]}, found {s!r}.")
            for s in val:
                if s not in sp.PAPER_VAL[d]:
                    raise ValueError(f"SynthConfig.{d}_val: expected sessions of {sp.PAPER_VAL[d]}, found {s!r}.")
            for s in test:
                if s not in sp.PAPER_TEST[d]:
                    raise ValueError(f"SynthConfig.{d}_test: expected sessions of {sp.PAPER_TEST[d]}, found {s!r}.")
        if self.h1_duration_s < 12.0:
            raise ValueError(f"SynthConfig.h1_duration_s: expected >= 12 s (2 trials), found {self.h1_duration_s}.")
        if self.m2_duration_s < 5.0:
            raise ValueError(f"SynthConfig.m2_duration_s: expected >= 5 s, found {self.m2_duration_s}.")
        for k in ("n_units_h1", "n_units_m2"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"SynthConfig.{k}: expected >= 1 unit, found {getattr(self, k)}.")

    def sessions(self, dataset: str) -> list[tuple[str, str]]:
        """``[(split, session_id), ...]`` of ``dataset`` in train, val, test order."""
        d = sp.check_dataset(dataset)
        held_in = [("held-in-calib", s) for s in getattr(self, f"{d}_train") + getattr(self, f"{d}_val")]
        return held_in + [("held-out-calib", s) for s in getattr(self, f"{d}_test")]


PRESETS: dict[str, SynthConfig] = {
    "debug": SynthConfig(
        name="debug",
        h1_train=("19250101T111740",), h1_val=("19250108T111022",), h1_test=("19250209T112327",),
        m2_train=("2020-10-27-Run1",), m2_val=("2020-10-27-Run2",), m2_test=("2020-11-24-Run2",),
        h1_duration_s=24.0, m2_duration_s=20.0,
    ),
    "tiny": SynthConfig(
        name="tiny",
        h1_train=("19250101T111740", "19250101T112404", "19250108T110520"),
        h1_val=("19250108T111022",),
        h1_test=("19250126T113454", "19250209T112327"),
        m2_train=("2020-10-19-Run1", "2020-10-20-Run1", "2020-10-27-Run1"),
        m2_val=("2020-10-27-Run2",),
        m2_test=("2020-10-30-Run1", "2020-11-24-Run2"),
        h1_duration_s=90.0, m2_duration_s=90.0,
    ),
    "full": SynthConfig(
        name="full",
        h1_train=sp.PAPER_TRAIN["h1"], h1_val=sp.PAPER_VAL["h1"], h1_test=sp.PAPER_TEST["h1"],
        m2_train=sp.PAPER_TRAIN["m2"], m2_val=sp.PAPER_VAL["m2"], m2_test=sp.PAPER_TEST["m2"],
        h1_duration_s=300.0, m2_duration_s=480.0, save_rates=False,
    ),
}

# (ours) tiny's validation and test sessions, and every one of the paper's training sessions (H1 10 over 6 days,
# M2 6 over 4) instead of tiny's 3, at tiny's 90 s: 3.3x / 2x the training trials, the last training day 6 / 2
# days before the first test day (tiny's: 18 / 3). The recordings of a session do not depend on which others
# are written (every session and day draws from its own seeded stream), so small's validation and test
# sessions are tiny's, bit for bit. `brainvla quickstart --preset small` (docs/method.md "Session 2026-12-24
# (20)").
PRESETS["small"] = dataclasses.replace(PRESETS["tiny"], name="small", h1_train=sp.PAPER_TRAIN["h1"],
                                       m2_train=sp.PAPER_TRAIN["m2"])


def get_config(preset: str | SynthConfig) -> SynthConfig:
    """A :class:`SynthConfig` from a preset name (did-you-mean on typos) or a config."""
    if isinstance(preset, SynthConfig):
        return preset
    return resolve_preset(preset, PRESETS, kind="synthetic preset")


def _smooth_noise(rng, n: int, d: int, sigma_bins: float = 8.0) -> np.ndarray:
    """Unit-std low-pass noise [n, d] (Gaussian kernel)."""
    from scipy.ndimage import gaussian_filter1d

    x = gaussian_filter1d(rng.standard_normal((n + 64, d)), sigma_bins, axis=0, mode="reflect")[32:-32]
    return x / (x.std(axis=0, keepdims=True) + 1e-12)


def _velocity(pos32: np.ndarray) -> np.ndarray:
    """Forward difference of the float32 positions, last bin 0 (ours)."""
    p = pos32.astype(np.float64)
    v = np.zeros_like(p)
    v[:-1] = p[1:] - p[:-1]
    return v.astype(np.float32)





_H1_VSCALE = np.array([0.03, 0.03, 0.03, 0.03, 0.05, 0.05, 0.03])
_H1_CENTRE = np.array([0.0, 0.0, 0.0, 1.7, 0.5, 0.5, 0.5])
_H1_PSCALE = np.array([0.5, 0.5, 0.3, 0.6, 0.4, 0.4, 0.3])
_H1_JITTER = np.array([0.002, 0.002, 0.002, 0.008, 0.004, 0.004, 0.004])
_M2_VSCALE = np.array([0.03, 0.03])
_M2_JITTER = np.array([0.003, 0.003])


def simulate_session(dataset: str, session_id: str, split: str, cfg: SynthConfig, seed: int = 0,
                     population: dict | None = None) -> SessionData:
    """Simulate one H1 or M2 session (behaviour, rates, spikes) without writing it."""
    d = sp.check_dataset(dataset)
    rng = seeded_rng(seed, d, "session", session_id)
    day = sp.session_day(d, session_id)
    if d == "h1":
        n_units, n_kin = cfg.n_units_h1, 7
        clean, ctx, epochs, trial_num, variants = h1_behaviour(rng, cfg.h1_duration_s)
        n_ctx = len(H1_STATES)
        jit = _H1_JITTER
    else:
        n_units, n_kin = cfg.n_units_m2, 2
        clean, ctx, trials, variants = m2_behaviour(rng, cfg.m2_duration_s)
        n_ctx = 4
        jit = _M2_JITTER
    T = clean.shape[0]
    pos = clean + _smooth_noise(rng, T, n_kin) * jit[None]
    if d == "h1":
        pos[:, 4:] = np.clip(pos[:, 4:], 0.0, 1.0)
    else:
        pos = np.clip(pos, 0.0, 1.0)
    pos32 = pos.astype(np.float32)
    vel32 = _velocity(pos32)

    pop = population if population is not None else day_populations(d, n_units, n_kin, n_ctx, seed, cfg.drift)
    params = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in pop[day].items()}
    prng = seeded_rng(seed, d, "session-params", session_id)
    params["baseline"] = params["baseline"] + prng.normal(0, cfg.drift.session_sd, n_units)

    if d == "h1":
        z = np.concatenate([vel32 / _H1_VSCALE, (pos32 - _H1_CENTRE) / _H1_PSCALE, np.eye(n_ctx)[ctx]], axis=1)
        bin_times = np.arange(T) * BIN  # timestamps = bin ends (starting_time 0, rate = period)
        bin_end = bin_times
        slot0, slot1 = 0, int(round(bin_times[-1] * 1000))  # bin 0 ([-20, 0) ms) gets no spikes
        eval_mask = np.ones(T, dtype=bool)
        for a, b, tag in epochs:
            if tag == "Intertrial":
                eval_mask[a:min(b, a + 5)] = False
        trials_out: list = []
    else:
        z = np.concatenate([vel32 / _M2_VSCALE, (pos32 - 0.5) / 0.3, np.eye(n_ctx)[ctx]], axis=1)
        bin_times = M2_T0 + np.arange(T) * BIN  # timestamps = bin starts
        bin_end = bin_times + BIN
        slot0 = int(round(M2_T0 * 1000))
        slot1 = slot0 + 20 * T
        eval_mask = np.zeros(T, dtype=bool)
        trial_num = np.zeros(T)
        for a, b, _, num in trials:
            eval_mask[a:b] = True
            trial_num[a:b] = num
        trials_out, epochs = trials, []
    rates = unit_rates(z, params)
    spikes = draw_spikes(seeded_rng(seed, d, "spikes", session_id), rates, slot0, slot1, bin_end)
    info = {
        "dataset": d, "session_id": session_id, "split": split, "day": day, "seed": int(seed),
        "n_bins": int(T), "n_units": int(n_units), "lag_bins": LAG_BINS,
        "days_from_first": params.pop("days_from_first"),
        "n_silent": int(params["silent"].sum()),
        "n_swapped_channels": int((params["channel_unit"] != np.arange(n_units)).sum()),
        "covariates": (["vel_" + n for n in get_dataset(d).dim_names]
                       + ["pos_" + n for n in get_dataset(d).dim_names]
                       + (list(H1_STATES) if d == "h1" else ["none", "init", "outward", "return"])),
        "trials": variants,
    }
    return SessionData(dataset=d, session_id=session_id, split=split, bin_times=bin_times, position=pos32,
                       velocity=vel32, eval_mask=eval_mask, trial_num=np.asarray(trial_num, np.float64),
                       epochs=list(epochs), trials=list(trials_out), spike_times=spikes, rates=rates,
                       params=params, info=info)


def crop_trials(s: SessionData, n_trials: int = 2, split: str = "held-in-minival") -> SessionData:
    """The first ``n_trials`` trials of a session (how DANDI's minival files relate to calib)."""
    if s.dataset == "h1":
        stop = int(np.searchsorted(s.trial_num, n_trials + 0.5))
        epochs = [(a, min(b, stop), t) for a, b, t in s.epochs if a < stop]
        trials = []
    else:
        stop = int(s.trials[min(n_trials, len(s.trials)) - 1][1])
        epochs, trials = [], s.trials[:n_trials]
    t_end = s.bin_times[stop - 1] + (BIN if get_dataset(s.dataset).timestamp == "start" else 0.0)
    spikes = [x[x < t_end] for x in s.spike_times]
    info = dict(s.info, split=split, n_bins=stop, trials=s.info["trials"][:n_trials])
    return dataclasses.replace(
        s, split=split, bin_times=s.bin_times[:stop], position=s.position[:stop], velocity=s.velocity[:stop],
        eval_mask=s.eval_mask[:stop], trial_num=s.trial_num[:stop], epochs=epochs,
        trials=trials, spike_times=spikes, rates=s.rates[:stop], info=info)


def write_synthetic(root: str | Path, preset: str | SynthConfig = "tiny", datasets: Sequence[str] = ("h1", "m2"),
                    seed: int = 0, progress: bool = True) -> dict[str, list[Path]]:
    """Simulate and write FALCON-format sessions under ``root`` in the DANDI layout.

    Returns ``{dataset: [nwb paths]}`` (calib files, then minival files). ``root/000954`` (H1) and
    ``root/000953`` (M2) are dandiset folders that :func:`brainvla_jax.data.splits.discover` accepts, as does
    ``root`` itself. Deterministic in ``seed``.
    """
    cfg = get_config(preset)
    if isinstance(datasets, str):
        datasets = (datasets,)
    ds = [sp.check_dataset(d) for d in datasets]
    root = Path(root)
    jobs = [(d, split, sid) for d in ds for split, sid in cfg.sessions(d)]
    try:
        from tqdm.auto import tqdm

        it = tqdm(jobs, desc=f"synthetic FALCON ({cfg.name})", unit="session", disable=not progress)
    except ImportError:  # pragma: no cover
        it = jobs
    out: dict[str, list[Path]] = {d: [] for d in ds}
    minival: dict[str, list[Path]] = {d: [] for d in ds}
    pops = {}
    for d, split, sid in it:
        if d not in pops:
            n_units = cfg.n_units_h1 if d == "h1" else cfg.n_units_m2
            pops[d] = day_populations(d, n_units, get_dataset(d).action_dim,
                                  len(H1_STATES) if d == "h1" else 4, seed,
                                  cfg.drift)
        s = simulate_session(d, sid, split, cfg, seed=seed, population=pops[d])
        path = root / sp.DANDISET[d] / sp.dandi_filename(d, split, sid)
        write_session_nwb(path, s)
        write_groundtruth(path, s, cfg.save_rates)
        out[d].append(path)
        if cfg.minival and split == "held-in-calib":
            mpath = root / sp.DANDISET[d] / sp.dandi_filename(d, "held-in-minival", sid)
            write_session_nwb(mpath, crop_trials(s, 2))
            minival[d].append(mpath)
    for d in ds:
        out[d].extend(minival[d])
    manifest = {"preset": dataclasses.asdict(cfg), "seed": int(seed),
                "files": {d: [str(p.relative_to(root)) for p in out[d]] for d in ds}}
    from brainvla_jax import outputs

    outputs.write_json(root / "brainvla_synthetic.json", manifest, "synthetic manifest")
    return out


__all__ = ["DriftConfig", "PRESETS", "SessionData", "SynthConfig", "crop_trials", "get_config",
           "groundtruth_paths", "simulate_session", "write_session_nwb", "write_synthetic", "H1_TAGS",
           "H1_STATES", "H1_BOARD"]
