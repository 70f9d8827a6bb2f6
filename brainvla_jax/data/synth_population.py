"""The spiking population of the synthetic sessions (:mod:`brainvla_jax.data.synthetic`): tuning, drift, spikes.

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
from dataclasses import dataclass

import numpy as np

from brainvla_jax.data import splits as sp
from brainvla_jax.data.falcon import bin_edges
from brainvla_jax.datasets import get_dataset

LAG_BINS = 5  # neurons lead kinematics by 100 ms (ours)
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



def seeded_rng(seed: int, dataset: str, *keys) -> np.random.Generator:
    ent = [int(seed) & 0xFFFFFFFF, get_dataset(dataset).seed_index]
    ent += [zlib.crc32(str(k).encode()) for k in keys]
    return np.random.default_rng(np.random.SeedSequence(ent))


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


def day_populations(dataset: str, n_units: int, n_kin: int, n_ctx: int, seed: int, drift: DriftConfig) -> dict:
    """Day-level population state for every recording day of ``dataset`` (independent of the preset)."""
    rng = seeded_rng(seed, dataset, "population")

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
            r = seeded_rng(seed, dataset, "drift", day)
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


def unit_rates(z: np.ndarray, params: dict) -> np.ndarray:
    """Per-channel rates (Hz) [T, N] from covariates z [T, Z] (neurons lead by ``LAG_BINS``)."""
    zl = np.concatenate([z[LAG_BINS:], np.repeat(z[-1:], LAG_BINS, 0)], axis=0)
    drive = zl @ params["W"].T  # [T, N]
    lam = np.exp(params["baseline"][None] + np.exp(params["log_gain"])[None] * drive)
    lam = np.clip(lam, 0.0, _MAX_RATE)
    lam[:, params["silent"]] = 0.0
    return lam[:, params["channel_unit"]].astype(np.float32)


def draw_spikes(rng, rates: np.ndarray, slot0: int, slot1: int, bin_end: np.ndarray) -> list[np.ndarray]:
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
