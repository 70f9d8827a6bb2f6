"""NoMAD-inspired baseline (Table 1, "NoMAD"; Karpowicz et al. 2022, Nonlinear Manifold Alignment with Dynamics).

Not NoMAD itself (an LFADS model of the reference days, KL alignment of its factors): the paper's appendix calls
its local model a "causal GRU-based adaptation with maximum mean discrepancy alignment", and so do we.

1. **Source model** (training sessions, labelled): z-scored counts → input alignment network (the identity on
   the source sessions) → **causal GRU latent dynamics** → linear **velocity readout** (MSE) and a linear
   log-rate readout reconstructing the counts (Poisson NLL, weight ``rate_weight``). Early stopping on the
   validation sessions' velocity MSE.
2. **Alignment** of each held-out session (unlabelled neural data only, transductive): the **identity-
   initialised** alignment network ``x + MLP(x)`` (last layer zero-initialised) is trained to make the GRU
   latents of the session match the source latents' distribution (multi-bandwidth Gaussian **MMD** against a
   bank of source latents, weight ``mmd_weight``) and to reconstruct the session's spikes (Poisson). The GRU
   dynamics and the velocity readout stay **frozen**; (ours) the rate readout is trained with the alignment
   network, as NoMAD fits the new day's read-in and read-out. Early stopping monitors the same unsupervised
   loss on a fixed subset of the session's windows (ours: there are no labels to validate on).

Decoding is windowed: bin k from the GRU run from a zero state over the last ``window_bins`` aligned bins.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from brainvla_jax.baselines import binned
from brainvla_jax.baselines.binned import TrainBudget
from brainvla_jax.config import resolve_preset
from brainvla_jax.train.loop import History


@dataclasses.dataclass(frozen=True)
class NoMADConfig:
    hidden: int = 128
    window_bins: int = 50
    rate_weight: float = 1.0
    mmd_weight: float = 10.0
    recon_weight: float = 1.0
    bank_size: int = 2048
    mmd_samples: int = 256
    latent_bins: int = 4  # latents of the last bins of each window enter the MMD

    def __post_init__(self):
        for f in ("hidden", "window_bins", "bank_size", "mmd_samples", "latent_bins"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"NoMADConfig.{f} must be >= 1; got {getattr(self, f)}.")
        if self.latent_bins > self.window_bins:
            raise ValueError(f"NoMADConfig.latent_bins ({self.latent_bins}) must be <= window_bins "
                             f"({self.window_bins}).")


PRESETS = {"paper": NoMADConfig(),
           "tiny": NoMADConfig(hidden=64, window_bins=16, bank_size=1024, mmd_samples=128)}


def nomad_config(name: str = "paper", **overrides) -> NoMADConfig:
    cfg = resolve_preset(name, PRESETS, kind="NoMAD-inspired preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


class AlignNet(nnx.Module):
    """Per-bin ``x + MLP(x)``, the MLP's last layer zero-initialised: the identity at initialisation."""

    def __init__(self, n: int, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(n, n, rngs=rngs)
        self.fc2 = nnx.Linear(n, n, kernel_init=nnx.initializers.zeros, rngs=rngs)

    def __call__(self, x):
        return x + self.fc2(jnp.tanh(self.fc1(x)))


class GRU(nnx.Module):
    """Unidirectional GRU over [B, W, n_in] from a zero state → hidden states [B, W, H]."""

    def __init__(self, n_in: int, hidden: int, rngs: nnx.Rngs):
        self.hidden = hidden
        self.inp = nnx.Linear(n_in, 3 * hidden, rngs=rngs)
        self.rec = nnx.Linear(hidden, 3 * hidden, kernel_init=nnx.initializers.orthogonal(), rngs=rngs)

    def __call__(self, x):
        xi = self.inp(x)
        Wr, br = self.rec.kernel[...], self.rec.bias[...]

        def body(h, xt):
            rx, ux, nx = jnp.split(xt, 3, axis=-1)
            rh, uh, nh = jnp.split(h @ Wr + br, 3, axis=-1)
            r, u = jax.nn.sigmoid(rx + rh), jax.nn.sigmoid(ux + uh)
            h = (1 - u) * jnp.tanh(nx + r * nh) + u * h
            return h, h

        _, hs = jax.lax.scan(body, jnp.zeros(x.shape[:1] + (self.hidden,), x.dtype), jnp.swapaxes(xi, 0, 1))
        return jnp.swapaxes(hs, 0, 1)


class NoMAD(nnx.Module):
    """z [B, W, N] → (velocity [B, W, D], log-rates [B, W, N], latents [B, W, H])."""

    def __init__(self, cfg: NoMADConfig, n_units: int, n_out: int, rngs: nnx.Rngs):
        self.cfg = cfg
        self.align = AlignNet(n_units, rngs)
        self.gru = GRU(n_units, cfg.hidden, rngs)
        self.readout = nnx.Linear(cfg.hidden, n_out, rngs=rngs)
        self.rates = nnx.Linear(cfg.hidden, n_units, rngs=rngs)

    def __call__(self, z):
        h = self.gru(self.align(z))
        return self.readout(h), self.rates(h), h


#: Source training optimises everything but the alignment network (the identity there).
SOURCE_TRAINABLE = nnx.All(nnx.Param, nnx.Not(nnx.PathContains("align")))
#: Alignment optimises the alignment network and the rate readout; GRU and velocity readout frozen.
ALIGN_TRAINABLE = nnx.All(nnx.Param, nnx.Any(nnx.PathContains("align"), nnx.PathContains("rates")))


def source_loss(model: NoMAD, b: dict, key) -> tuple[jax.Array, dict]:
    del key
    vel, log_rate, _ = model(b["z"])
    l_vel = binned.mse_loss(vel, b)
    l_sp = jnp.mean(binned.poisson_nll(log_rate, b["counts"]))
    return l_vel + model.cfg.rate_weight * l_sp, {"mse": l_vel, "poisson": l_sp}


def align_loss(model: NoMAD, b: dict, key) -> tuple[jax.Array, dict]:
    del key
    cfg = model.cfg
    _, log_rate, h = model(b["z"])
    lat = h[:, -cfg.latent_bins:].reshape(-1, h.shape[-1])
    l_mmd = binned.mmd2(lat, b["bank"], b["sigma2"])
    l_sp = jnp.mean(binned.poisson_nll(log_rate, b["counts"]))
    return cfg.mmd_weight * l_mmd + cfg.recon_weight * l_sp, {"mmd": l_mmd, "poisson": l_sp}


def _apply_last(model: NoMAD, b: dict) -> jax.Array:
    return model(b["z"])[0][:, -1]


@dataclasses.dataclass(frozen=True)
class NoMADDecoder:
    model: Any
    y_mean: np.ndarray
    y_scale: np.float32
    cfg: NoMADConfig
    bank: np.ndarray  # [bank_size, H] source latents
    sigma2: np.ndarray  # [3] MMD kernel bandwidths (squared)


def _latent_bank(model: NoMAD, data: binned.Binned, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    cfg = model.cfg
    rng = np.random.default_rng([seed, 11])
    rows = rng.choice(data.rows, -(-n // cfg.latent_bins), replace=data.rows.size < n)
    f = jax.jit(lambda g, p, z: nnx.merge(g, p)(z)[2][:, -cfg.latent_bins:], static_argnums=0)
    g, p = nnx.split(model)
    hs = [np.asarray(f(g, p, binned.window_batch(data, rows[i:i + 256])["z"])) for i in range(0, rows.size, 256)]
    bank = np.concatenate(hs).reshape(-1, cfg.hidden)[:n].astype(np.float32)
    sub = bank[rng.choice(bank.shape[0], min(512, bank.shape[0]), replace=False)]
    d = ((sub[:, None] - sub[None]) ** 2).sum(-1)
    med = float(np.median(d[np.triu_indices(len(sub), 1)])) if len(sub) > 1 else 1.0
    return bank, (max(med, 1e-6) * np.array([0.25, 1.0, 4.0])).astype(np.float32)


def train_nomad(train: Sequence[tuple], val: Sequence[tuple], cfg: NoMADConfig | str = "paper",
                budget: TrainBudget = TrainBudget()) -> tuple[NoMADDecoder, History]:
    """Stage 1: the source model on the labelled training sessions (early stopping on validation MSE)."""
    cfg = nomad_config(cfg) if isinstance(cfg, str) else cfg
    tr, va = binned.check_sessions(train, "train"), binned.check_sessions(val, "val")
    y_mean, y_scale = binned.target_scaling(tr)
    W = cfg.window_bins
    dtr, dva = binned.prepare(tr, W, y_mean, y_scale), binned.prepare(va, W, y_mean, y_scale)
    model = NoMAD(cfg, dtr.z.shape[1], dtr.y.shape[1], nnx.Rngs(budget.seed))
    model, hist = binned.train(model, source_loss, binned.batch_source(dtr, budget.batch_size, budget.seed),
                               binned.make_mse_eval(dva, _apply_last, budget), budget, dtr.rows.size, "nomad",
                               trainable=SOURCE_TRAINABLE)
    bank, sigma2 = _latent_bank(model, dtr, cfg.bank_size, budget.seed)
    return NoMADDecoder(model, y_mean, y_scale, cfg, bank, sigma2), hist


def align_nomad(dec: NoMADDecoder, counts, budget: TrainBudget = TrainBudget(), stats=None
                ) -> tuple[NoMADDecoder, History]:
    """Stage 2: align one held-out session from its unlabelled counts [T, N]; returns a decoder whose
    alignment network (and rate readout) are the session's, everything else the source model's."""
    cfg = dec.cfg
    c = np.asarray(counts, np.float64)
    if c.ndim != 2 or c.shape[1] != dec.model.align.fc1.in_features:
        raise ValueError(f"counts must be [T, N={dec.model.align.fc1.in_features}]; got shape {c.shape}.")
    data = binned.prepare([(c, np.zeros((len(c), 1), np.float32), np.ones(len(c), bool))], cfg.window_bins,
                          np.zeros(1, np.float32), np.float32(1), stats=None if stats is None else [stats])
    bank, sigma2, S = dec.bank, dec.sigma2, cfg.mmd_samples

    def extra(rng):
        return {"bank": bank[rng.choice(bank.shape[0], S, replace=bank.shape[0] < S)], "sigma2": sigma2}

    rng = np.random.default_rng([budget.seed, 13])
    held = {**binned.window_batch(data, binned.eval_rows(data, budget.eval_batch)), **extra(rng)}

    @jax.jit
    def ev(state):
        return align_loss(state.model(), held, None)

    def eval_fn(state):
        loss, aux = ev(state)
        return {"loss": float(loss), **{k: float(v) for k, v in aux.items()}}

    model = nnx.clone(dec.model)
    model, hist = binned.train(model, align_loss, binned.batch_source(data, budget.batch_size, budget.seed, extra),
                               eval_fn, budget, data.rows.size, "nomad-align", trainable=ALIGN_TRAINABLE,
                               monitor="loss")
    return dataclasses.replace(dec, model=model), hist


def predict_nomad(dec: NoMADDecoder, counts, stats=None, eval_batch: int = 256) -> np.ndarray:
    """Causal predictions [T, D] (float32, velocity units) of one session with ``dec``'s alignment."""
    return binned.predict_windows(_apply_last, dec.model, counts, dec.cfg.window_bins, dec.y_mean, dec.y_scale,
                                  stats, eval_batch)
