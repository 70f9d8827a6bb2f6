"""Streaming (bin-by-bin) decoding for FALCON-style evaluation: the JAX side of ``vla_bridge.falcon``.

FALCON's evaluator serves one 20 ms bin of spike counts per call (``BCIDecoder.predict(counts [B, N]) ->
[B, D]``), B sessions side by side. The decoders here keep the causal history they need per stream and return
the velocity of the bin just served; each one equals the corresponding batch decoder on the whole session
with fixed normalisation statistics (tests/test_falcon_decoders.py):

- :class:`WienerStream` — ``baselines.wiener.predict_wiener(model, counts, stats)``;
- :class:`LSTMStream` — ``baselines.lstm.predict_lstm(state, counts, stats)``;
- :class:`POYOStream` — the POYO readout on the causal 1 s window of spikes rebuilt from the counts.

**Normalisation is causal**: the z-scoring statistics are the pooled statistics of the *training* sessions,
saved with the decoder (never those of the session being decoded, which a streaming decoder cannot know).

**Spike times within a bin (ours)**: FALCON streams counts, not spike times. A bin ``[e − Δ, e)`` holding
``c`` spikes of a unit is turned back into ``c`` spikes at ``e − Δ + (j + ½)·Δ/c``, j = 0..c−1 (evenly
spaced, never on a bin edge, so the causal window ``[e_k − 1 s, e_k)`` holds exactly the last 50 bins).
:func:`spread_spikes` is the one place this is done; BrainVLA's streaming decoder uses it too.

The JAX core never imports torch; the FALCON ``BCIDecoder`` adapters (which import ``falcon_challenge``,
whose evaluator imports torch) live in ``vla_bridge.falcon``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from brainvla_jax import bundles

BIN = 0.02
WINDOW_BINS = 50  # 1 s of 20 ms bins


def spread_spikes(counts, bin_end, bin_size: float = BIN) -> tuple[np.ndarray, np.ndarray]:
    """Spike times and units from binned counts (ours: evenly spaced inside each bin, see the module doc).

    Args:
      counts: int [T, N] spike counts; bin_end: float [T] bin end times (s).
    Returns:
      (times float64 [S] sorted, units int32 [S]).

    >>> t, u = spread_spikes(np.array([[2, 0], [0, 1]]), np.array([0.02, 0.04]))
    >>> [round(float(x), 3) for x in t], u.tolist()
    ([0.005, 0.015, 0.03], [0, 0, 1])
    """
    c = np.asarray(counts)
    if c.ndim != 2:
        raise ValueError(f"counts must be [T, N]; got shape {c.shape}.")
    if np.any(c < 0) or not np.all(np.isfinite(c)):
        raise ValueError("counts must be finite and >= 0 (spike counts per bin and unit).")
    c = np.rint(c).astype(np.int64)
    be = np.asarray(bin_end, np.float64).reshape(-1)
    if be.shape[0] != c.shape[0]:
        raise ValueError(f"bin_end must be [T={c.shape[0]}]; got shape {np.shape(bin_end)}.")
    tb, un = np.nonzero(c)
    k = c[tb, un]
    rep_t, rep_u, rep_k = np.repeat(tb, k), np.repeat(un, k), np.repeat(k, k)
    # j-th spike of its (bin, unit) cell: position inside the run of repeats
    first = np.repeat(np.cumsum(k) - k, k)
    j = np.arange(rep_t.size) - first
    times = be[rep_t] - bin_size + (j + 0.5) * bin_size / rep_k
    order = np.lexsort((rep_u, times))
    return times[order], rep_u[order].astype(np.int32)


def _as_batch(x, n: int, what: str) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != n:
        raise ValueError(f"{what}: expected counts [B, N={n}] (or [N]) of one bin; got shape {np.shape(x)}.")
    return a


class _History:
    """The last ``W`` bins of counts per stream (zeros before the stream start), newest last."""

    def __init__(self, W: int, n_units: int):
        self.W, self.n_units = W, n_units
        self.buf = np.zeros((0, W, n_units))
        self.n_seen = 0

    def reset(self, batch: int):
        self.buf = np.zeros((batch, self.W, self.n_units))
        self.n_seen = 0

    def push(self, counts: np.ndarray):
        if counts.shape[0] != self.buf.shape[0]:
            raise ValueError(f"got {counts.shape[0]} streams after reset() for {self.buf.shape[0]}: call "
                             f"reset(batch={counts.shape[0]}) first.")
        self.buf = np.concatenate([self.buf[:, 1:], counts[:, None]], axis=1)
        self.n_seen += 1


class StreamDecoder:
    """Protocol: ``reset(batch)``, ``step(counts [B, N]) -> [B, D]``; ``save(dir)`` / ``load(dir)``."""

    kind: str = ""
    n_units: int
    out_dim: int

    def reset(self, batch: int = 1) -> None:  # pragma: no cover - protocol
        raise NotImplementedError

    def step(self, counts) -> np.ndarray:  # pragma: no cover - protocol
        raise NotImplementedError

    def decode(self, counts) -> np.ndarray:
        """Stream a whole session ``[T, N]`` through :meth:`step` from a reset; ``[T, D]``."""
        c = np.asarray(counts)
        self.reset(1)
        return np.stack([self.step(c[t][None])[0] for t in range(c.shape[0])]) if len(c) else \
            np.zeros((0, self.out_dim), np.float32)


# ----------------------------------------------------------------------------------------------- Wiener


class WienerStream(StreamDecoder):
    """A fitted Wiener filter bin by bin, z-scored with fixed (training) statistics.

    Equal to ``predict_wiener(model, counts, stats=(mean, std))`` on the whole session (the prediction at bin t
    depends on the last ``n_lags + len(kernel) − 1`` bins only).
    """

    kind = "wiener"

    def __init__(self, model, mean=None, std=None):
        from brainvla_jax.baselines.wiener import causal_kernel

        self.model = model
        self.n_units, self.out_dim = int(model.W.shape[1]), int(model.W.shape[2])
        self.mean = np.asarray(model.train_mean if mean is None else mean, np.float64)
        self.std = np.asarray(model.train_std if std is None else std, np.float64)
        self._w = causal_kernel(model.smooth_sigma)
        self._W = np.asarray(model.W, np.float64)
        self._b = np.asarray(model.b, np.float64)
        self._counts = _History(len(self._w), self.n_units)
        self._z = _History(model.n_lags, self.n_units)

    def reset(self, batch: int = 1) -> None:
        self._counts.reset(batch)
        self._z.reset(batch)

    def step(self, counts) -> np.ndarray:
        c = _as_batch(counts, self.n_units, "WienerStream.step")
        self._counts.push(c)
        x = np.einsum("j,bjn->bn", self._w[::-1], self._counts.buf)  # buf is oldest first
        self._z.push((x - self.mean) / self.std)
        z = self._z.buf[:, ::-1]  # lag 0 first
        return (self._b + np.einsum("bln,lnd->bd", z, self._W)).astype(np.float32)

    def save(self, d: str | Path) -> Path:
        d = Path(d)
        m = self.model
        bundles.write_meta(d, dict(kind=self.kind, n_units=self.n_units, out_dim=self.out_dim, n_lags=m.n_lags,
                            smooth_sigma=m.smooth_sigma, alpha=m.alpha, zscore_fit=m.zscore,
                            normalisation="pooled training-session statistics (causal)"))
        bundles.save_arrays(d / "weights.safetensors", dict(W=np.asarray(m.W), b=np.asarray(m.b),
                                                     alphas=np.asarray(m.alphas), cv_scores=np.asarray(m.cv_scores),
                                                     train_mean=np.asarray(m.train_mean),
                                                     train_std=np.asarray(m.train_std),
                                                     mean=self.mean, std=self.std))
        return d

    @classmethod
    def load(cls, d: str | Path) -> "WienerStream":
        from brainvla_jax.baselines.wiener import WienerModel

        meta, a = bundles.read_meta(d), bundles.load_arrays(Path(d) / "weights.safetensors")
        model = WienerModel(W=a["W"], b=a["b"], alphas=a["alphas"], cv_scores=a["cv_scores"],
                            train_mean=a["train_mean"], train_std=a["train_std"], alpha=float(meta["alpha"]),
                            n_lags=int(meta["n_lags"]), smooth_sigma=float(meta["smooth_sigma"]),
                            zscore=meta["zscore_fit"])
        return cls(model, a["mean"], a["std"])


# ----------------------------------------------------------------------------------------------- LSTM


class LSTMStream(StreamDecoder):
    """The windowed LSTM bin by bin: the last 50 bins z-scored with fixed (training) statistics.

    Equal to ``predict_lstm(state, counts, stats=(mean, std))`` on the whole session.
    """

    kind = "lstm"

    def __init__(self, state, mean, std):
        import jax
        from flax import nnx

        self.state = state
        self.mean, self.std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        self.n_units, self.out_dim = int(self.mean.shape[0]), int(np.shape(state.y_mean)[0])
        self._z = np.zeros((0, state.cfg.window_bins, self.n_units), np.float32)
        gd = state.graphdef
        self._fwd = jax.jit(lambda p, x: nnx.merge(gd, p)(x))

    def reset(self, batch: int = 1) -> None:
        self._z = np.zeros((batch, self.state.cfg.window_bins, self.n_units), np.float32)

    def step(self, counts) -> np.ndarray:
        c = _as_batch(counts, self.n_units, "LSTMStream.step")
        if c.shape[0] != self._z.shape[0]:
            raise ValueError(f"got {c.shape[0]} streams after reset() for {self._z.shape[0]}: call "
                             f"reset(batch={c.shape[0]}) first.")
        # zero rows before the stream start stay zero (as predict_lstm's padding), real rows are z-scored
        z = np.concatenate([self._z[:, 1:], ((c - self.mean) / self.std).astype(np.float32)[:, None]], axis=1)
        self._z = z
        y = np.asarray(self._fwd(self.state.params, z))
        return (y * np.asarray(self.state.y_scale) + np.asarray(self.state.y_mean)).astype(np.float32)

    def save(self, d: str | Path) -> Path:
        import dataclasses

        d = Path(d)
        bundles.write_meta(d, dict(kind=self.kind, n_units=self.n_units, out_dim=self.out_dim,
                            config=dataclasses.asdict(self.state.cfg),
                            normalisation="pooled training-session statistics (causal)"))
        arrays = {f"params{k}": v for k, v in bundles.tree_arrays(self.state.params).items()}
        arrays.update(y_mean=np.asarray(self.state.y_mean), y_scale=np.asarray(self.state.y_scale).reshape(1),
                      mean=self.mean, std=self.std)
        bundles.save_arrays(d / "weights.safetensors", arrays)
        return d

    @classmethod
    def load(cls, d: str | Path) -> "LSTMStream":
        import jax.numpy as jnp
        from flax import nnx

        from brainvla_jax.baselines.lstm import LSTMConfig, LSTMDecoder, LSTMState

        meta, a = bundles.read_meta(d), bundles.load_arrays(Path(d) / "weights.safetensors")
        cfg = LSTMConfig(**meta["config"])
        gd, params = nnx.split(LSTMDecoder(meta["n_units"], meta["out_dim"], cfg.hidden, cfg.layers, nnx.Rngs(0)))
        params = bundles.restore_tree(params, {k[len("params"):]: v for k, v in a.items() if k.startswith("params")},
                               f"{d} (LSTM)")
        st = LSTMState(params=params, y_mean=jnp.asarray(a["y_mean"]), y_scale=jnp.asarray(a["y_scale"][0]),
                       graphdef=gd, cfg=cfg)
        return cls(st, a["mean"], a["std"])


# ----------------------------------------------------------------------------------------------- POYO


class POYOStream(StreamDecoder):
    """The POYO baseline bin by bin: the causal 1 s spike window rebuilt from the last 50 bins of counts
    (:func:`spread_spikes`), tokenised, read out at the current bin; ``scale`` [D] = the training velocity std
    the targets were divided by. POYO sees spike tokens, not z-scored counts: no normalisation statistics."""

    kind = "poyo"

    def __init__(self, model, scale, n_units: int, poyo_preset: str | None = None):
        import jax

        self.model = model
        self.scale = np.asarray(scale, np.float64)
        self.n_units, self.out_dim = int(n_units), int(self.scale.shape[0])
        self.poyo_preset = poyo_preset
        self._hist = _History(WINDOW_BINS, self.n_units)
        self._fwd = jax.jit(lambda u, t, ty, m: model(u, t, ty, m))

    def reset(self, batch: int = 1) -> None:
        self._hist.reset(batch)

    def step(self, counts) -> np.ndarray:
        from brainvla_jax.data import windows

        c = _as_batch(counts, self.n_units, "POYOStream.step")
        self._hist.push(c)
        W = WINDOW_BINS
        be = (np.arange(W) + 1) * BIN  # window-relative bin ends; the window is [0, 1 s)
        toks = []
        for b in range(c.shape[0]):
            t, u = spread_spikes(self._hist.buf[b], be)
            toks.append((t, u))
        L = windows.bucket_length(max(len(t) for t, _ in toks) + 2 * self.n_units)
        parts = [windows.tokenize_windows(t, u, self.n_units, np.array([W * BIN]), min_len=L, buckets=(L,))
                 for t, u in toks]
        cat = lambda f: np.concatenate([getattr(p, f) for p in parts])  # noqa: E731
        y = np.asarray(self._fwd(cat("unit"), cat("time"), cat("type"), cat("mask")))[:, -1, :]
        return (y * self.scale).astype(np.float32)

    def save(self, d: str | Path) -> Path:
        from flax import nnx

        d = Path(d)
        bundles.write_meta(d, dict(kind=self.kind, n_units=self.n_units, out_dim=self.out_dim,
                            config=bundles.poyo_config_dict(self.model.cfg),
                            normalisation="none (spike tokens); targets scaled by the training velocity std"))
        arrays = {f"params{k}": v for k, v in bundles.tree_arrays(nnx.state(self.model, nnx.Param)).items()}
        arrays["scale"] = self.scale
        bundles.save_arrays(d / "weights.safetensors", arrays)
        return d

    @classmethod
    def load(cls, d: str | Path) -> "POYOStream":
        from flax import nnx

        from brainvla_jax.baselines.poyo import POYOReadout

        meta, a = bundles.read_meta(d), bundles.load_arrays(Path(d) / "weights.safetensors")
        cfg = bundles.poyo_config_from_dict(meta["config"])
        model = POYOReadout(cfg, nnx.Rngs(0))
        params = nnx.state(model, nnx.Param)
        params = bundles.restore_tree(params, {k[len("params"):]: v for k, v in a.items() if k.startswith("params")},
                               f"{d} (POYO)")
        nnx.update(model, params)
        return cls(model, a["scale"], meta["n_units"])


STREAMS: dict[str, Any] = {"wiener": WienerStream, "lstm": LSTMStream, "poyo": POYOStream}


def load_stream(d: str | Path) -> StreamDecoder:
    """Any baseline bundle written by ``<Stream>.save(dir)`` (kind read from ``decoder.json``)."""
    kind = bundles.read_meta(d).get("kind")
    if kind not in STREAMS:
        raise ValueError(f"{d}: decoder kind {kind!r} is not a JAX baseline; expected one of {sorted(STREAMS)} "
                         "(BrainVLA bundles load with vla_bridge.falcon.BrainVLADecoder.from_pretrained).")
    return STREAMS[kind].load(d)


# ----------------------------------------------------------------------------------------------- fitting


def _poyo_batches(sessions: list[dict], n_units: int, scale: np.ndarray, batch: int, seed: int, L: int):
    """``step -> batch`` of POYO windows at random scored bins (a pure function of ``(seed, step)``), spikes
    rebuilt from the counts with :func:`spread_spikes` exactly as :class:`POYOStream` sees them."""
    prepped = []
    for s in sessions:
        T = s["counts"].shape[0]
        be = (np.arange(T) + 1) * BIN
        t, u = spread_spikes(s["counts"], be)
        rows = np.flatnonzero(s["mask"] & np.all(np.isfinite(s["velocity"]), axis=1))
        prepped.append((t, u, be, rows, np.nan_to_num(s["velocity"]) / scale))
    weights = np.array([len(p[3]) for p in prepped], np.float64)
    if weights.sum() == 0:
        raise ValueError("POYO: no scored bins (mask & finite velocity) in these sessions.")

    def make(step: int, rng=None):
        from brainvla_jax.data import windows

        rng = rng or np.random.default_rng([seed, step])
        which = rng.choice(len(prepped), size=batch, p=weights / weights.sum())
        parts, ys = [], []
        for i in which:
            t, u, be, rows, y = prepped[i]
            k = rows[rng.integers(len(rows))]
            parts.append(windows.tokenize_windows(t, u, n_units, be[k:k + 1], min_len=L, buckets=(L,),
                                                  validate=False))
            ys.append(y[k])
        cat = lambda f: np.concatenate([getattr(p, f) for p in parts])  # noqa: E731
        return dict(unit=cat("unit"), time=cat("time"), type=cat("type"), mask=cat("mask"),
                    target=np.stack(ys)[:, None, :].astype(np.float32), target_mask=np.ones((batch, 1), bool))

    return make


def fit_stream(kind: str, train: list[dict], val: list[dict], cfg, seed: int = 0, progress: bool = False,
               log_dir: str | Path | None = None) -> StreamDecoder:
    """Train one baseline on ``train`` (early stopping on ``val``) and return its streaming decoder.

    Args:
      kind: ``wiener`` | ``lstm`` | ``poyo``.
      train, val: session dicts with ``counts [T, N]``, ``velocity [T, D]``, ``mask [T]`` (bins to fit).
      cfg: a :class:`brainvla_jax.config.PipelineConfig` (budgets: ``baseline_epochs``, ``baseline_patience``,
        ``baseline_steps_per_epoch``, ``lstm_hidden``, ``poyo_steps``; model size: ``encoder``).

    Normalisation (causal): the Wiener filter is fitted and applied with pooled training statistics
    (``zscore="train"``); the LSTM trains on per-session z-scored training sessions (``train_lstm``'s own
    protocol) and streams with the pooled training statistics; POYO needs none.
    """
    from brainvla_jax.baselines.wiener import zscore_stats

    tr = [(s["counts"], s["velocity"], s["mask"]) for s in train]
    va = [(s["counts"], s["velocity"], s["mask"]) for s in val] or tr
    if kind == "wiener":
        from brainvla_jax.baselines import wiener

        return WienerStream(wiener.fit_wiener(tr, zscore="train"))
    if kind == "lstm":
        from brainvla_jax.baselines import lstm

        spe = None if cfg.baseline_steps_per_epoch is None else min(50, cfg.baseline_steps_per_epoch)
        lcfg = lstm.LSTMConfig(hidden=cfg.lstm_hidden, max_epochs=cfg.baseline_epochs,
                               patience=cfg.baseline_patience, steps_per_epoch=spe)
        st, _ = lstm.train_lstm(tr, va, lcfg, seed=seed, progress=progress)
        mu, sd = zscore_stats(np.concatenate([np.asarray(c, np.float64) for c, _, _ in tr]))
        return LSTMStream(st, mu, sd)
    if kind == "poyo":
        import dataclasses

        from brainvla_jax.baselines import poyo
        from brainvla_jax.data import windows

        cfg.require_raw_spikes("fit_stream('poyo') (FALCON streaming)")
        N, D = int(train[0]["counts"].shape[1]), int(train[0]["velocity"].shape[1])
        pcfg = poyo.poyo_config(cfg.encoder, out_dim=D)
        pcfg = dataclasses.replace(pcfg, encoder=dataclasses.replace(pcfg.encoder,
                                                                     n_units=max(pcfg.encoder.n_units, N)))
        vel = np.concatenate([s["velocity"][s["mask"]] for s in train])
        scale = np.nanstd(vel, axis=0) + 1e-8  # targets in units of the training std (as the pipeline's POYO)
        most = max(int(np.convolve(s["counts"].sum(1), np.ones(WINDOW_BINS))[: len(s["counts"])].max(initial=0))
                   for s in train + val)
        L = windows.bucket_length(2 * most + 2 * N)  # room for windows busier than the training ones (ours)
        bs = cfg.poyo_batch_size
        steps_per_epoch = max(1, sum(int(s["mask"].sum()) for s in train) // bs)
        if cfg.baseline_steps_per_epoch is not None:
            steps_per_epoch = min(steps_per_epoch, cfg.baseline_steps_per_epoch)
        total, every = cfg.baseline_epochs * steps_per_epoch, steps_per_epoch
        if cfg.poyo_steps is not None:
            total, every = cfg.poyo_steps, min(cfg.poyo_eval_every, cfg.poyo_steps)
        make_tr = _poyo_batches(train, N, scale, bs, seed, L)
        make_va = _poyo_batches(val or train, N, scale, bs, seed + 1, L)
        log = None if log_dir is None else str(Path(log_dir) / "log.csv")
        tcfg = poyo.POYOTrainConfig(model=pcfg, total_steps=total, eval_every=every,
                                    patience=cfg.baseline_patience, log_path=log, progress=progress, seed=seed)
        model, _ = poyo.train_poyo(make_tr, [make_va(i) for i in range(4)], tcfg)
        return POYOStream(model, scale, N)
    raise ValueError(f"unknown streaming decoder {kind!r}; expected one of {sorted(STREAMS)}.")
