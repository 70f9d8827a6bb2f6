"""CycleGAN + Wiener filter baseline (Table 1, "CycleGAN+WF"; after Ma et al. 2023's adversarial alignment).

1. A **Wiener filter** (:mod:`brainvla_jax.baselines.wiener`, ridge on causal lags, alpha by CV) is fitted on
   the labelled training (source) sessions and then **frozen**.
2. For each held-out (target) session, using its **unlabelled** neural activity only (transductive), two
   per-timestep MLP **generators** G: target → source and F: source → target and two MLP **discriminators**
   D_S, D_T (hidden width = number of channels, dropout 0.2, leaky ReLU) are trained with the
   **least-squares GAN** loss, the **L1 cycle** loss ``|F(G(t)) − t| + |G(F(s)) − s|`` and the **L1 identity**
   loss ``|G(s) − s| + |F(t) − t|``, each weighted ×5 (specs/baselines.md).
3. Decoding: the target session's bins are mapped with G into the source distribution and decoded by the
   frozen Wiener filter — causal, since G acts on one bin at a time.

The GAN works in the Wiener filter's input space: counts (causally smoothed as the filter was fitted)
z-scored per session. (ours) The generators are residual, ``x + MLP(x)`` with the last layer zero-initialised,
so training starts from the identity map, i.e. from the plain Wiener filter. Generators and discriminators take
their gradient steps simultaneously (one AdamW over both; the discriminator loss sees the generated samples
through a stop-gradient). Early stopping monitors the generator loss on a fixed subset of the session's bins
(ours: there are no labels to validate on).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from brainvla_jax.baselines import binned, wiener
from brainvla_jax.baselines.binned import TrainBudget
from brainvla_jax.config import resolve_preset
from brainvla_jax.train.loop import History


@dataclasses.dataclass(frozen=True)
class CycleGANConfig:
    hidden: int | None = None  # None: the number of channels (spec)
    layers: int = 2  # hidden layers of each MLP
    dropout: float = 0.2
    lambda_cycle: float = 5.0
    lambda_identity: float = 5.0
    n_lags: int = 5
    smooth_sigma: float = 0.0

    def __post_init__(self):
        if self.hidden is not None and self.hidden < 1:
            raise ValueError(f"CycleGANConfig.hidden must be >= 1 or None; got {self.hidden}.")
        if self.layers < 1 or self.n_lags < 1:
            raise ValueError(f"CycleGANConfig.layers and n_lags must be >= 1; got {self.layers}, {self.n_lags}.")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"CycleGANConfig.dropout must be in [0, 1); got {self.dropout}.")


PRESETS = {"paper": CycleGANConfig(), "tiny": CycleGANConfig()}


def cyclegan_config(name: str = "paper", **overrides) -> CycleGANConfig:
    cfg = resolve_preset(name, PRESETS, kind="CycleGAN preset")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


class MLP(nnx.Module):
    """Per-bin MLP n_in → hidden (× layers, leaky ReLU, dropout) → n_out; ``residual``: x + MLP(x), the last
    layer zero-initialised (the identity at init)."""

    def __init__(self, n_in: int, hidden: int, n_out: int, layers: int, dropout: float, residual: bool,
                 rngs: nnx.Rngs):
        dims = [n_in] + [hidden] * layers
        self.hidden = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
        self.last = nnx.Linear(hidden, n_out, rngs=rngs,
                               **({"kernel_init": nnx.initializers.zeros} if residual else {}))
        self.dropout, self.residual = dropout, residual

    def __call__(self, x, key=None):
        h = x
        for i, lin in enumerate(self.hidden):
            h = jax.nn.leaky_relu(lin(h), 0.2)
            if key is not None and self.dropout > 0:
                keep = jax.random.bernoulli(jax.random.fold_in(key, i), 1 - self.dropout, h.shape)
                h = jnp.where(keep, h / (1 - self.dropout), 0.0)
        y = self.last(h)
        return x + y if self.residual else y


class CycleGAN(nnx.Module):
    def __init__(self, cfg: CycleGANConfig, n: int, rngs: nnx.Rngs):
        self.cfg = cfg
        H = cfg.hidden or n
        self.G = MLP(n, H, n, cfg.layers, cfg.dropout, True, rngs)  # target → source
        self.F = MLP(n, H, n, cfg.layers, cfg.dropout, True, rngs)  # source → target
        self.D_S = MLP(n, H, 1, cfg.layers, cfg.dropout, False, rngs)
        self.D_T = MLP(n, H, 1, cfg.layers, cfg.dropout, False, rngs)


def _losses(m: CycleGAN, s, t, key):
    """(generator loss, discriminator loss, metrics) on source bins s and target bins t [B, N]."""
    cfg = m.cfg
    k = (lambda i: None) if key is None else (lambda i: jax.random.fold_in(key, i))
    sg = jax.lax.stop_gradient
    fake_s, fake_t = m.G(t, k(0)), m.F(s, k(1))
    l1 = lambda a, b: jnp.mean(jnp.abs(a - b))  # noqa: E731
    # generator: fool the discriminators (their parameters are stopped), cycle and identity
    ds_g = sg_module_call(m.D_S, fake_s, k(2))
    dt_g = sg_module_call(m.D_T, fake_t, k(3))
    gan = jnp.mean((ds_g - 1) ** 2) + jnp.mean((dt_g - 1) ** 2)
    cyc = l1(m.F(fake_s, k(4)), t) + l1(m.G(fake_t, k(5)), s)
    idt = l1(m.G(s, k(6)), s) + l1(m.F(t, k(7)), t)
    g_loss = gan + cfg.lambda_cycle * cyc + cfg.lambda_identity * idt
    # discriminators: real → 1, generated (stopped) → 0
    d_loss = 0.5 * (jnp.mean((m.D_S(s, k(8)) - 1) ** 2) + jnp.mean(m.D_S(sg(fake_s), k(9)) ** 2)
                    + jnp.mean((m.D_T(t, k(10)) - 1) ** 2) + jnp.mean(m.D_T(sg(fake_t), k(11)) ** 2))
    return g_loss, d_loss, {"g_loss": g_loss, "d_loss": d_loss, "gan": gan, "cycle": cyc, "identity": idt}


def sg_module_call(mod: MLP, x, key):
    """``mod(x)`` with the module's parameters behind a stop-gradient (gradients flow to x only)."""
    g, p = nnx.split(mod)
    return nnx.merge(g, jax.lax.stop_gradient(p))(x, key)


def cyclegan_loss(model: CycleGAN, b: dict, key) -> tuple[jax.Array, dict]:
    g_loss, d_loss, aux = _losses(model, b["s"], b["t"], key)
    # the generators' parameters only get ∂g_loss, the discriminators' only ∂d_loss
    return g_loss + d_loss, aux


@dataclasses.dataclass(frozen=True)
class CycleGANWFDecoder:
    wf: Any  # the frozen WienerModel
    cfg: CycleGANConfig
    source: np.ndarray  # [n, N] pooled source bins in the filter's input space
    G: Any = None  # the target session's generator (None: not aligned = the plain Wiener filter)


def _features(model: wiener.WienerModel, counts, stats=None) -> np.ndarray:
    """The Wiener filter's input space: causally smoothed counts, z-scored (own or given stats)."""
    x = wiener.smooth_causal(np.asarray(counts, np.float64), model.smooth_sigma)
    mu, sd = wiener.zscore_stats(x) if stats is None else (np.asarray(stats[0]), np.asarray(stats[1]))
    return ((x - mu) / sd).astype(np.float32)


def fit_cyclegan_wf(train: Sequence[tuple], cfg: CycleGANConfig | str = "paper") -> CycleGANWFDecoder:
    """Stage 1: the Wiener filter on the labelled source sessions (then frozen)."""
    cfg = cyclegan_config(cfg) if isinstance(cfg, str) else cfg
    wf = wiener.fit_wiener(train, n_lags=cfg.n_lags, smooth_sigma=cfg.smooth_sigma, zscore="session")
    source = np.concatenate([_features(wf, item[0]) for item in train])
    return CycleGANWFDecoder(wf=wf, cfg=cfg, source=source)


def align_cyclegan(dec: CycleGANWFDecoder, counts, budget: TrainBudget = TrainBudget(), stats=None
                   ) -> tuple[CycleGANWFDecoder, History]:
    """Stage 2: train the CycleGAN between the source bins and one held-out session's unlabelled counts."""
    N = dec.source.shape[1]
    t_all = _features(dec.wf, counts, stats)
    if t_all.ndim != 2 or t_all.shape[1] != N:
        raise ValueError(f"counts must be [T, N={N}]; got shape {np.shape(counts)}.")
    src, B = dec.source, budget.batch_size

    def batch_fn(step):
        rng = np.random.default_rng([budget.seed, int(step)])
        return {"s": src[rng.integers(0, len(src), B)], "t": t_all[rng.integers(0, len(t_all), B)]}

    rng = np.random.default_rng([budget.seed, 17])
    n_ev = min(budget.eval_rows, len(t_all))
    held = {"s": src[rng.integers(0, len(src), n_ev)], "t": t_all[rng.choice(len(t_all), n_ev, replace=False)]}

    @jax.jit
    def ev(state):
        return _losses(state.model(), held["s"], held["t"], None)[2]

    def eval_fn(state):
        return {k: float(v) for k, v in ev(state).items()}

    model = CycleGAN(dec.cfg, N, nnx.Rngs(budget.seed))
    model, hist = binned.train(model, cyclegan_loss, batch_fn, eval_fn, budget, len(t_all), "cyclegan",
                               monitor="g_loss")
    return dataclasses.replace(dec, G=model.G), hist


def predict_cyclegan_wf(dec: CycleGANWFDecoder, counts, stats=None) -> np.ndarray:
    """Causal predictions [T, D] (float32): G(target bins) → the frozen Wiener filter (plain WF if not aligned).

    ``stats``: optional fixed (mean, std) of the smoothed counts (default: the session's own statistics)."""
    x = _features(dec.wf, counts, stats)
    if dec.G is not None:
        x = np.asarray(_apply_G(*nnx.split(dec.G), jnp.asarray(x)))
    plain = dataclasses.replace(dec.wf, smooth_sigma=0.0)  # x is already smoothed and z-scored
    N = x.shape[1]
    return np.asarray(wiener.predict_wiener(plain, x, stats=(np.zeros(N), np.ones(N))), np.float32)


_apply_G = jax.jit(lambda g, p, x: nnx.merge(g, p)(x), static_argnums=0)
