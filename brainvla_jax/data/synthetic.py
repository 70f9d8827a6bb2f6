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

Behaviour (ours where FALCON is silent; downstream success criteria rely on it):

H1 pose units: ``tx, ty, tz`` workspace units within [-1, 1]; ``rx`` (roll) radians within [0.6, 2.8];
``g1`` pinch, ``g2`` scoop, ``g3`` thumb in [0, 1]. Position = ``OpenLoopKinematics``; velocity =
``OpenLoopKinematicsVelocity`` = per-bin forward difference, ``velocity[i] = position[i+1] - position[i]``
(last bin 0), so ``position[a] + cumsum(velocity[a:k])`` reproduces ``position[k]`` (M2's ``finger_vel`` the
same). FALCON's own velocity is a smoothed gradient; ours is this exact difference so that replay is exact.
Each H1 trial: ``Intertrial`` and ``Presentation`` (unmapped, excluded) holds, then the paper's task segments in
order with their epoch tags: ``ReachToObject`` (min-jerk to one of four board locations, ends at it),
``OrientHand`` (roll ±[0.4, 0.8] rad at the item), ``ShapeHand`` (thumb g3 ±[0.25, 0.4]), ``GraspObject``
(pinch → g1, scoop → g2, grasp → both, from ≤ 0.1 to [0.85, 0.95]), ``CarryObject`` (item → a different target
location, closure held), ``OrientObject`` (roll ±[0.4, 0.8] at the target, closure held), ``ReleaseObject``
(closure to ≤ 0.08). ``TrialNum`` is 1-indexed and covers the whole trial; ``eval_mask`` is False in the first
5 bins of each Intertrial and True elsewhere.

M2: 10 leading bins outside any trial, then trials alternating centre (``tgt_loc`` (0.5, 0.5); the first trial
is the initialisation from a random start) and outward targets ``0.5 + offset`` with offsets ±0.2/±0.3/±0.4 on
index only, MRS only, both the same way or both opposite; per trial a reaction hold, a min-jerk movement to
within 0.03 of the target and a dwell, so every trial ends within 0.05 of ``tgt_loc``. Timestamps
``0.019 + 0.02 k`` (bin starts), ``eval_mask`` True inside trials.

Neurons: inhomogeneous Bernoulli-per-millisecond (≈ Poisson) spiking with a 2 ms absolute refractory period,
log-rate = baseline + gain · (W · z(t + 100 ms)) where z = [velocity / scale, (position - centre) / scale,
task-context one-hot]; per-unit modulation depths are drawn per block (velocity, position); baselines
3.5–12 Hz (drifting within 2.5–18 Hz), rates clipped to [0, 80] Hz, so mean unit rates lie in about 1.5–35 Hz. Drift between recording days (a random
walk in calendar days from the first held-in day): baseline and gain changes, a rotation and a perturbation of
the kinematic tuning, units that fall silent and channel swaps; sessions of one day share the day's state plus a
small per-session baseline change. Held-out days lie further from the training days, so they are harder.
Everything is seeded (numpy SeedSequence of seed, dataset and CRC32 of the session id): the same seed gives
identical files, and a session's parameters do not depend on the preset.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from brainvla_jax.datasets import get_dataset
from brainvla_jax.config import resolve_preset
from brainvla_jax.data import splits as sp
from brainvla_jax.data.falcon import BIN, H1_DIMS, bin_edges

H1_TAGS: dict[str, str] = {
    "Reach": "ReachToObject",
    "Orient": "OrientHand",
    "Shape": "ShapeHand",
    "Grasp": "GraspObject",
    "Carry": "CarryObject",
    "Orient2": "OrientObject",
    "Release": "ReleaseObject",
}
H1_STATES: tuple[str, ...] = ("Intertrial", "Presentation") + tuple(H1_TAGS.values())
#: Four board locations (tx, ty, tz), along a line (ours).
H1_BOARD = np.array([[-0.6, 0.35, -0.25], [-0.2, 0.35, -0.25], [0.2, 0.35, -0.25], [0.6, 0.35, -0.25]])
H1_HOME = np.array([0.0, -0.45, 0.25])
H1_ROLL_RANGE = (0.6, 2.8)
GRASP_TYPES: tuple[str, ...] = ("pinch", "grasp", "scoop")
M2_PATTERNS: tuple[str, ...] = ("index", "mrs", "both-same", "both-opposite")
M2_OFFSETS: tuple[float, ...] = (0.2, 0.3, 0.4)
M2_T0 = 0.019
_LAG_BINS = 5  # neurons lead kinematics by 100 ms (ours)
_REFRACTORY_MS = 2
_MAX_RATE = 80.0
_BASELINE_LOG_RANGE = (float(np.log(2.5)), float(np.log(18.0)))  # drifted baselines stay in 2.5-18 Hz (ours)
_LOG_GAIN_RANGE = (-0.35, 0.35)


@dataclass(frozen=True)
class DriftConfig:
    """Day-to-day drift of the neural population (per square-root calendar day unless noted)."""

    baseline_sd: float = 0.12  # log-rate baseline random walk
    gain_sd: float = 0.05  # log-gain random walk
    rotation: float = 0.30  # rotation angle (rad) of the kinematic tuning
    weight_sd: float = 0.15  # relative tuning-weight perturbation
    silent_per_day: float = 0.002  # hazard per day of an active unit falling silent
    swap_per_day: float = 0.0015  # expected channel swaps per unit per day
    session_sd: float = 0.03  # per-session baseline jitter (sessions of one day)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"DriftConfig.{f.name}: expected a number >= 0, found {v!r}.")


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


def get_config(preset: str | SynthConfig) -> SynthConfig:
    """A :class:`SynthConfig` from a preset name (did-you-mean on typos) or a config."""
    if isinstance(preset, SynthConfig):
        return preset
    return resolve_preset(preset, PRESETS, kind="synthetic preset")


# ----------------------------------------------------------------------------------------------- session data


@dataclass
class SessionData:
    """One simulated session before it is written (arrays on the 20 ms grid; T bins, N channels)."""

    dataset: str
    session_id: str
    split: str
    bin_times: np.ndarray  # float64 [T], file timestamps (H1 bin ends, M2 bin starts)
    position: np.ndarray  # float32 [T, D]
    velocity: np.ndarray  # float32 [T, D]
    eval_mask: np.ndarray  # bool [T]
    trial_num: np.ndarray  # float64 [T] (H1: 1-indexed trial number; M2: 0 outside trials)
    epochs: list[tuple[int, int, str]]  # H1 (start_bin, stop_bin, tag)
    trials: list[tuple[int, int, np.ndarray, int]]  # M2 (start_bin, stop_bin, tgt_loc [2], trial_num)
    spike_times: list[np.ndarray]  # N arrays, seconds, sorted
    rates: np.ndarray  # float32 [T, N] ground-truth rates (Hz) per channel
    params: dict  # ground-truth generative parameters (arrays)
    info: dict  # JSON-able: trial variants, drift summary


def _rng(seed: int, dataset: str, *keys) -> np.random.Generator:
    ent = [int(seed) & 0xFFFFFFFF, get_dataset(dataset).seed_index]
    ent += [zlib.crc32(str(k).encode()) for k in keys]
    return np.random.default_rng(np.random.SeedSequence(ent))


def _min_jerk(n: int) -> np.ndarray:
    """float64 [n]: min-jerk profile at (j+1)/n, j = 0..n-1 (ends at 1)."""
    tau = np.arange(1, n + 1) / n
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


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


def _n_bins(rng, lo: float, hi: float) -> int:
    return max(3, int(round(rng.uniform(lo, hi) / BIN)))


# ----------------------------------------------------------------------------------------------- H1 behaviour

_H1_DUR = {  # seconds, uniform ranges (ours)
    "Intertrial": (0.3, 0.6), "Presentation": (0.3, 0.5), "Reach": (0.8, 1.2), "Orient": (0.5, 0.8),
    "Shape": (0.4, 0.6), "Grasp": (0.4, 0.7), "Carry": (0.8, 1.2), "Orient2": (0.5, 0.8), "Release": (0.4, 0.6),
}


def _feasible_sign(rng, value: float, delta: float, lo: float, hi: float) -> int:
    s = int(rng.choice([-1, 1]))
    if not (lo <= value + s * delta <= hi):
        s = -s
    return s


def _h1_behaviour(rng, duration_s: float):
    """Pose trajectory [T, 7] (clean), state index per bin, epochs, trial numbers, trial variants."""
    pose = np.concatenate([H1_HOME + rng.uniform(-0.05, 0.05, 3), [rng.uniform(1.2, 2.2)],
                           rng.uniform(0.02, 0.1, 2), [rng.uniform(0.3, 0.7)]])
    chunks, states, epochs, trial_num, variants = [], [], [], [], []
    t = 0
    k = 0
    while True:
        plan = []  # (state, n_bins, end_pose)
        p = pose.copy()
        here = int(np.argmin(np.linalg.norm(H1_BOARD - p[:3], axis=1)))
        item = int(rng.choice([i for i in range(4) if i != here or np.linalg.norm(H1_BOARD[i] - p[:3]) > 0.2]))
        target = int(rng.choice([i for i in range(4) if i != item]))
        v = {"trial": k + 1, "item": item, "target": target}
        plan.append(("Intertrial", _n_bins(rng, *_H1_DUR["Intertrial"]), p.copy()))
        plan.append(("Presentation", _n_bins(rng, *_H1_DUR["Presentation"]), p.copy()))
        p[:3] = H1_BOARD[item]
        plan.append((H1_TAGS["Reach"], _n_bins(rng, *_H1_DUR["Reach"]), p.copy()))
        d = rng.uniform(0.4, 0.8)
        s = _feasible_sign(rng, p[3], d, *H1_ROLL_RANGE)
        p[3] += s * d
        v["orient_sign"] = s
        plan.append((H1_TAGS["Orient"], _n_bins(rng, *_H1_DUR["Orient"]), p.copy()))
        d = rng.uniform(0.25, 0.4)
        s = _feasible_sign(rng, p[6], d, 0.05, 0.95)
        p[6] += s * d
        v["thumb"] = "spread" if s > 0 else "inward"
        plan.append((H1_TAGS["Shape"], _n_bins(rng, *_H1_DUR["Shape"]), p.copy()))
        g = str(rng.choice(GRASP_TYPES))
        v["grasp"] = g
        if g in ("pinch", "grasp"):
            p[4] = rng.uniform(0.85, 0.95)
        if g in ("scoop", "grasp"):
            p[5] = rng.uniform(0.85, 0.95)
        plan.append((H1_TAGS["Grasp"], _n_bins(rng, *_H1_DUR["Grasp"]), p.copy()))
        p[:3] = H1_BOARD[target]
        plan.append((H1_TAGS["Carry"], _n_bins(rng, *_H1_DUR["Carry"]), p.copy()))
        d = rng.uniform(0.4, 0.8)
        s = _feasible_sign(rng, p[3], d, *H1_ROLL_RANGE)
        p[3] += s * d
        v["orient2_sign"] = s
        plan.append((H1_TAGS["Orient2"], _n_bins(rng, *_H1_DUR["Orient2"]), p.copy()))
        p[4:6] = rng.uniform(0.02, 0.08, 2)
        plan.append((H1_TAGS["Release"], _n_bins(rng, *_H1_DUR["Release"]), p.copy()))
        n_trial = sum(n for _, n, _ in plan)
        if k >= 2 and (t + n_trial) * BIN > duration_s:
            break
        prev = pose
        for state, n, end in plan:
            chunks.append(prev[None] + (end - prev)[None] * _min_jerk(n)[:, None])
            states.append(np.full(n, H1_STATES.index(state)))
            epochs.append((t, t + n, state))
            trial_num.append(np.full(n, k + 1.0))
            t += n
            prev = end
        pose = prev
        variants.append(v)
        k += 1
    return (np.concatenate(chunks), np.concatenate(states), epochs, np.concatenate(trial_num), variants)


# ----------------------------------------------------------------------------------------------- M2 behaviour


def _m2_behaviour(rng, duration_s: float):
    """Positions [T, 2] (clean), context per bin, trials (start, stop, tgt, num), variants."""
    lead = 10
    pos = np.clip(0.5 + rng.uniform(-0.15, 0.15, 2), 0, 1)
    chunks = [np.repeat(pos[None], lead, 0)]
    ctx = [np.zeros(lead, dtype=int)]
    trials, variants = [], []
    t, k = lead, 0
    centre = np.array([0.5, 0.5])
    while True:
        if k % 2 == 1:
            pattern = str(rng.choice(M2_PATTERNS))
            off = float(rng.choice(M2_OFFSETS)) * float(rng.choice([-1, 1]))
            delta = {"index": (off, 0.0), "mrs": (0.0, off), "both-same": (off, off),
                     "both-opposite": (off, -off)}[pattern]
            tgt = centre + np.array(delta)
            phase, c = "outward", 2
        else:
            tgt, pattern, phase, c = centre.copy(), "centre", ("init" if k == 0 else "return"), (1 if k == 0 else 3)
        n_react = _n_bins(rng, 0.1, 0.25)
        n_move = _n_bins(rng, 0.3, 0.6)
        n_dwell = _n_bins(rng, 0.3, 0.5)
        n = n_react + n_move + n_dwell
        if k >= 2 and (t + n) * BIN > duration_s:
            break
        err = rng.normal(0, 1, 2)
        end = np.clip(tgt + 0.02 * err / max(1.0, np.linalg.norm(err)), 0, 1)  # within 0.02 of tgt (ours)
        seg = np.concatenate([np.repeat(pos[None], n_react, 0),
                              pos[None] + (end - pos)[None] * _min_jerk(n_move)[:, None],
                              np.repeat(end[None], n_dwell, 0)])
        chunks.append(seg)
        ctx.append(np.full(n, c))
        trials.append((t, t + n, tgt.astype(np.float32), k + 1))
        variants.append({"trial": k + 1, "phase": phase, "pattern": pattern, "tgt_loc": [float(x) for x in tgt],
                         "x0": [float(x) for x in pos]})
        pos = end
        t += n
        k += 1
    return np.concatenate(chunks), np.concatenate(ctx), trials, variants


# ----------------------------------------------------------------------------------------------- neurons


def _random_rotation(rng, dim: int, angle: float) -> np.ndarray:
    """Rotation near identity: expm of a random skew matrix with spectral norm ``angle``."""
    from scipy.linalg import expm

    a = rng.standard_normal((dim, dim))
    a = a - a.T
    norm = np.abs(np.linalg.eigvals(a)).max()
    return expm(a * (angle / max(norm, 1e-12)))


def _all_days(dataset: str) -> list[str]:
    days = sorted({sp.session_day(dataset, s) for s in sp.HELD_IN[dataset] + sp.HELD_OUT[dataset]})
    return days


def _day_date(dataset: str, day: str) -> _dt.date:
    return _dt.datetime.strptime(day, get_dataset(dataset).day_format).date()


def _population(dataset: str, n_units: int, n_kin: int, n_ctx: int, seed: int, drift: DriftConfig) -> dict:
    """Day-level population state for every recording day of ``dataset`` (independent of the preset)."""
    rng = _rng(seed, dataset, "population")

    def directions(n, depth):  # random unit directions scaled to a modulation depth per unit
        w = rng.standard_normal((n_units, n))
        return w / np.linalg.norm(w, axis=1, keepdims=True) * rng.uniform(*depth, (n_units, 1))

    vel_depth = (0.8, 1.4) if dataset == "h1" else (0.6, 1.2)
    base = {
        "baseline": np.log(rng.uniform(3.5, 12.0, n_units)),
        "log_gain": np.zeros(n_units),
        "W": np.concatenate([directions(n_kin, vel_depth), directions(n_kin, (0.15, 0.4)),
                             rng.normal(0, 0.15, (n_units, n_ctx))], axis=1),
        "silent": np.zeros(n_units, dtype=bool),
        "channel_unit": np.arange(n_units),  # channel j records neuron channel_unit[j]
    }
    days = _all_days(dataset)
    out = {}
    prev_date = _day_date(dataset, days[0])
    state = {k: v.copy() for k, v in base.items()}
    for day in days:
        date = _day_date(dataset, day)
        dt = float((date - prev_date).days)
        if dt > 0:
            r = _rng(seed, dataset, "drift", day)
            sq = np.sqrt(dt)
            state["baseline"] = np.clip(state["baseline"] + r.normal(0, drift.baseline_sd * sq, n_units),
                                        *_BASELINE_LOG_RANGE)
            state["log_gain"] = np.clip(state["log_gain"] + r.normal(0, drift.gain_sd * sq, n_units),
                                        *_LOG_GAIN_RANGE)
            kin = 2 * n_kin
            rot = _random_rotation(r, kin, drift.rotation * sq)
            w = state["W"].copy()
            w[:, :kin] = w[:, :kin] @ rot
            w = w + r.normal(0, 1, w.shape) * drift.weight_sd * sq * np.abs(base["W"]).mean()
            for a, b in ((0, n_kin), (n_kin, kin)):  # keep each unit's modulation depth: drift turns tuning
                w[:, a:b] *= np.linalg.norm(base["W"][:, a:b], axis=1, keepdims=True) / np.linalg.norm(
                    w[:, a:b], axis=1, keepdims=True)
            state["W"] = w
            state["silent"] = state["silent"] | (r.random(n_units) < 1 - np.exp(-drift.silent_per_day * dt))
            perm = state["channel_unit"].copy()
            for _ in range(r.poisson(drift.swap_per_day * n_units * dt)):
                i, j = r.choice(n_units, 2, replace=False)
                perm[[i, j]] = perm[[j, i]]
            state["channel_unit"] = perm
        out[day] = {k: v.copy() for k, v in state.items()} | {"days_from_first": float((date - _day_date(
            dataset, days[0])).days)}
        prev_date = date
    return out


def _rates(z: np.ndarray, params: dict) -> np.ndarray:
    """Per-channel rates (Hz) [T, N] from covariates z [T, Z] (neurons lead by ``_LAG_BINS``)."""
    zl = np.concatenate([z[_LAG_BINS:], np.repeat(z[-1:], _LAG_BINS, 0)], axis=0)
    drive = zl @ params["W"].T  # [T, N]
    lam = np.exp(params["baseline"][None] + np.exp(params["log_gain"])[None] * drive)
    lam = np.clip(lam, 0.0, _MAX_RATE)
    lam[:, params["silent"]] = 0.0
    return lam[:, params["channel_unit"]].astype(np.float32)


def _draw_spikes(rng, rates: np.ndarray, slot0: int, slot1: int, bin_end: np.ndarray) -> list[np.ndarray]:
    """Bernoulli spikes per 1 ms slot m in [slot0, slot1) (time m / 1000 s) with a 2 ms refractory period.

    The slot's rate is the rate of the bin the readers assign time m/1000 to (same edges), so ground truth and
    binned counts agree exactly. Returns one sorted float64 array of spike times per channel.
    """
    edges = bin_edges(bin_end)
    n_units = rates.shape[1]
    slots_all, units_all = [], []
    tail = np.zeros((_REFRACTORY_MS, n_units), dtype=bool)
    chunk = 20000
    for a in range(slot0, slot1, chunk):
        m = np.arange(a, min(a + chunk, slot1))
        b = np.clip(np.searchsorted(edges, m / 1000.0, side="right") - 1, 0, len(bin_end) - 1)
        p = rates[b] * np.float32(1e-3)
        draw = rng.random(p.shape, dtype=np.float32) < p
        ext = np.concatenate([tail, draw], axis=0)
        keep = draw.copy()
        for r in range(1, _REFRACTORY_MS + 1):
            keep &= ~ext[_REFRACTORY_MS - r:_REFRACTORY_MS - r + draw.shape[0]]
        tail = ext[-_REFRACTORY_MS:]
        s, u = np.nonzero(keep)
        slots_all.append(m[s])
        units_all.append(u)
    slots = np.concatenate(slots_all) if slots_all else np.zeros(0, int)
    units = np.concatenate(units_all) if units_all else np.zeros(0, int)
    order = np.lexsort((slots, units))
    slots, units = slots[order], units[order]
    bounds = np.searchsorted(units, np.arange(n_units + 1))
    return [slots[bounds[i]:bounds[i + 1]] / 1000.0 for i in range(n_units)]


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
    rng = _rng(seed, d, "session", session_id)
    day = sp.session_day(d, session_id)
    if d == "h1":
        n_units, n_kin = cfg.n_units_h1, 7
        clean, ctx, epochs, trial_num, variants = _h1_behaviour(rng, cfg.h1_duration_s)
        n_ctx = len(H1_STATES)
        jit = _H1_JITTER
    else:
        n_units, n_kin = cfg.n_units_m2, 2
        clean, ctx, trials, variants = _m2_behaviour(rng, cfg.m2_duration_s)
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

    pop = population if population is not None else _population(d, n_units, n_kin, n_ctx, seed, cfg.drift)
    params = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in pop[day].items()}
    prng = _rng(seed, d, "session-params", session_id)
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
    rates = _rates(z, params)
    spikes = _draw_spikes(_rng(seed, d, "spikes", session_id), rates, slot0, slot1, bin_end)
    info = {
        "dataset": d, "session_id": session_id, "split": split, "day": day, "seed": int(seed),
        "n_bins": int(T), "n_units": int(n_units), "lag_bins": _LAG_BINS,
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


# ----------------------------------------------------------------------------------------------- NWB writing


def _session_start(dataset: str, session_id: str) -> _dt.datetime:
    try:
        spec = get_dataset(dataset)
        if spec.session_format is not None:
            t = _dt.datetime.strptime(session_id, spec.session_format)
        else:
            t = _dt.datetime.strptime(spec.session_day(session_id), spec.day_format)
    except ValueError:
        t = _dt.datetime(2000, 1, 1)
    return t.replace(tzinfo=_dt.timezone.utc)


def _nwbfile(s: SessionData):
    from pynwb import NWBFile
    from pynwb.file import Subject

    return NWBFile(
        session_description=f"Synthetic FALCON {s.dataset.upper()}-format session (brainvla_jax.data.synthetic)",
        identifier=f"brainvla-synthetic-{s.dataset}-{s.split}-{s.session_id}",
        session_start_time=_session_start(s.dataset, s.session_id),
        session_id=s.session_id,
        subject=Subject(subject_id=sp.SUBJECT[s.dataset], description="simulated spiking population"),
    )


def write_session_nwb(path: str | Path, s: SessionData) -> Path:
    """Write one session as a FALCON-format NWB file (H1 or M2 layout, ``specs/falcon.md``)."""
    import warnings

    from pynwb import NWBHDF5IO, TimeSeries
    from pynwb.behavior import BehavioralTimeSeries

    path = Path(path)
    nwb = _nwbfile(s)
    if s.dataset == "h1":
        desc = ",".join(H1_DIMS)
        common = dict(starting_time=0.0, rate=BIN)  # rate holds the period, as FALCON H1 files do
        nwb.add_acquisition(TimeSeries(name="OpenLoopKinematics", data=s.position, unit="arbitrary",
                                       description=desc, **common))
        nwb.add_acquisition(TimeSeries(name="OpenLoopKinematicsVelocity", data=s.velocity, unit="arbitrary",
                                       description=desc, **common))
        nwb.add_acquisition(TimeSeries(name="TrialNum", data=s.trial_num.astype(np.float64), unit="trial",
                                       description="1-indexed trial number per bin", **common))
        nwb.add_acquisition(TimeSeries(name="eval_mask", data=s.eval_mask.astype(bool), unit="bool",
                                       description="Timesteps to ignore covariates (True = evaluate)", **common))
        T = len(s.bin_times)
        for a, b, tag in s.epochs:
            stop = s.bin_times[b] if b < T else s.bin_times[-1] + BIN
            nwb.add_epoch(start_time=float(s.bin_times[a]), stop_time=float(stop), tags=[tag])
        for st in s.spike_times:
            nwb.add_unit(spike_times=st)
    else:
        ts = s.bin_times
        for name, arr in (("finger_pos", s.position), ("finger_vel", s.velocity)):
            first = TimeSeries(name="index", data=arr[:, 0], unit="AU", timestamps=ts,
                               description=f"index finger {name.split('_')[1]}")
            second = TimeSeries(name="mrs", data=arr[:, 1], unit="AU", timestamps=first,
                                description=f"middle-ring-small finger {name.split('_')[1]}")
            nwb.add_acquisition(BehavioralTimeSeries(name=name, time_series=[first, second]))
        nwb.add_acquisition(TimeSeries(name="eval_mask", data=s.eval_mask.astype(bool), unit="bool",
                                       timestamps=ts, description="True = evaluate"))
        nwb.add_trial_column(name="tgt_loc", description="target [index, mrs] in [0, 1]")
        nwb.add_trial_column(name="trial_num", description="trial number")
        T = len(ts)
        for a, b, tgt, num in s.trials:
            stop = ts[b] if b < T else ts[-1] + BIN
            nwb.add_trial(start_time=float(ts[a]), stop_time=float(stop), tgt_loc=np.asarray(tgt, np.float32),
                          trial_num=int(num))
        dev = nwb.create_device(name="UtahArray", description="simulated 96-channel array")
        grp = nwb.create_electrode_group(name="array", description="simulated", location="M1", device=dev)
        for _ in range(len(s.spike_times)):
            nwb.add_electrode(group=grp, location="M1")
        obs = [[float(ts[0]), float(ts[-1] + BIN)]]
        for i, st in enumerate(s.spike_times):
            nwb.add_unit(spike_times=st, electrodes=[i], obs_intervals=obs)
    from brainvla_jax import outputs

    # a unique temporary name beside the file, renamed when complete: a kill or a full disk never leaves a
    # half-written .nwb that discover() would pick up
    with outputs.atomic_write(path, "NWB file") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with NWBHDF5IO(str(tmp), "w") as io:
            io.write(nwb)
    return path


def _write_groundtruth(nwb_path: Path, s: SessionData, save_rates: bool) -> None:
    stem = nwb_path.with_suffix("")
    arrays = {k: np.asarray(v) for k, v in s.params.items()}
    if save_rates:
        arrays["rates_hz"] = s.rates
    from brainvla_jax import outputs

    with outputs.atomic_write(f"{stem}.groundtruth.npz", "ground truth") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # (a file object: np.savez would append .npz to the temporary's name)
    outputs.write_json(f"{stem}.groundtruth.json", s.info, "ground truth")


def groundtruth_paths(nwb_path: str | Path) -> tuple[Path, Path]:
    """(``.groundtruth.npz``, ``.groundtruth.json``) beside a synthetic calib file."""
    stem = Path(nwb_path).with_suffix("")
    return Path(f"{stem}.groundtruth.npz"), Path(f"{stem}.groundtruth.json")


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
            pops[d] = _population(d, n_units, get_dataset(d).action_dim,
                                  len(H1_STATES) if d == "h1" else 4, seed,
                                  cfg.drift)
        s = simulate_session(d, sid, split, cfg, seed=seed, population=pops[d])
        path = root / sp.DANDISET[d] / sp.dandi_filename(d, split, sid)
        write_session_nwb(path, s)
        _write_groundtruth(path, s, cfg.save_rates)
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
