"""Wiener filter baseline: ridge regression on causal lagged bins (specs/baselines.md).

``ŷ_t = b + Σ_{ℓ=0}^{L−1} W_ℓ x_{t−ℓ}`` (the paper's appendix "Wiener filter"), with x the (optionally causally
smoothed) binned counts z-scored per session, lags before the session start zero (= the session mean after
z-scoring), the bias unpenalised, and the ridge strength chosen by cross-validation on the training sessions.

Per-session z-scoring (``zscore="session"``, the default the spec asks for) uses the mean/std of the session's
own bins — unlabelled neural activity of that session, no labels — so it is a session-level calibration, not
a causal quantity: pass ``stats=`` to :func:`predict_wiener` (e.g. from a calibration block) for strictly
causal decoding. ``zscore="train"`` uses the pooled training statistics stored in the model (strictly zero-shot);
``"none"`` uses raw counts.

Fitting is closed form in float64 numpy from sufficient statistics accumulated over time chunks (the lagged
design matrix of a long session is never materialised); prediction is jnp (jittable; ``n_lags`` etc. static).
"""

from __future__ import annotations

from typing import Literal, Sequence

import flax.struct
import jax.numpy as jnp
import numpy as np

ZScore = Literal["session", "train", "none"]
DEFAULT_ALPHAS = tuple(float(a) for a in np.logspace(-1, 6, 15))
_STD_FLOOR = 1e-6


@flax.struct.dataclass
class WienerModel:
    """A fitted Wiener filter. W [n_lags, N, D] (W[ℓ] multiplies the bin ℓ steps back), b [D]."""

    W: np.ndarray
    b: np.ndarray
    alphas: np.ndarray  # [K] the CV grid
    cv_scores: np.ndarray  # [K] mean held-out variance-weighted R² per alpha
    train_mean: np.ndarray  # [N] pooled training feature mean (used when zscore="train")
    train_std: np.ndarray  # [N]
    alpha: float = flax.struct.field(pytree_node=False, default=1.0)
    n_lags: int = flax.struct.field(pytree_node=False, default=5)
    smooth_sigma: float = flax.struct.field(pytree_node=False, default=0.0)
    zscore: str = flax.struct.field(pytree_node=False, default="session")


def causal_kernel(sigma: float) -> np.ndarray:
    """Weights w_j (j = 0 current bin, 1, 2, … back) of a causal half-Gaussian, summing to 1; [1.0] for σ = 0."""
    if sigma <= 0:
        return np.ones(1)
    j = np.arange(int(np.ceil(3 * sigma)) + 1)
    w = np.exp(-0.5 * (j / sigma) ** 2)
    return w / w.sum()


def _shift(xp, x, j: int):
    """x delayed by j bins along axis 0 (zeros before the start)."""
    if j == 0:
        return x
    pad = xp.zeros((j,) + x.shape[1:], x.dtype)
    return xp.concatenate([pad, x[:-j]], axis=0) if x.shape[0] > j else xp.zeros_like(x)


def smooth_causal(counts, sigma: float):
    """Causally smoothed counts: ``Σ_j w_j counts[t − j]`` (numpy or jnp, [T, N])."""
    xp = jnp if not isinstance(counts, np.ndarray) else np
    x = xp.asarray(counts, dtype=xp.float32 if xp is jnp else np.float64)
    w = causal_kernel(sigma)
    out = w[0] * x
    for j in range(1, len(w)):
        out = out + w[j] * _shift(xp, x, j)
    return out


def zscore_stats(features) -> tuple[np.ndarray, np.ndarray]:
    """Per-unit mean and std (floored at 1e-6, silent units get std 1) of [T, N] features."""
    x = np.asarray(features, dtype=np.float64)
    mu, sd = x.mean(0), x.std(0)
    return mu, np.where(sd < _STD_FLOOR, 1.0, sd)


def pooled_stats(counts: Sequence, smooth_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`zscore_stats` of several sessions' (causally smoothed) counts pooled: the causal normalisation
    statistics of the baselines (fixed before any test bin is seen; ``PipelineConfig.baseline_norm="train"``).

    >>> mu, sd = pooled_stats([np.zeros((2, 1)), np.full((2, 1), 2.0)])
    >>> float(mu[0]), float(sd[0])
    (1.0, 1.0)
    """
    if len(counts) == 0:
        raise ValueError("pooled_stats needs at least one [T, N] counts array; got none.")
    return zscore_stats(np.concatenate([smooth_causal(np.asarray(c, np.float64), smooth_sigma) for c in counts]))


def _check_session(i, item):
    if not isinstance(item, (tuple, list)) or len(item) not in (2, 3):
        raise ValueError(f"train[{i}] must be (counts [T, N], velocity [T, D]) or (counts, velocity, mask [T]).")
    counts, vel = np.asarray(item[0]), np.asarray(item[1], dtype=np.float64)
    mask = np.ones(counts.shape[0], bool) if len(item) == 2 or item[2] is None else np.asarray(item[2], bool)
    if counts.ndim != 2 or vel.ndim != 2 or vel.shape[0] != counts.shape[0] or mask.shape != (counts.shape[0],):
        raise ValueError(
            f"train[{i}]: expected counts [T, N], velocity [T, D], mask [T] with one T; got {counts.shape}, "
            f"{vel.shape}, {mask.shape}."
        )
    mask = mask & np.all(np.isfinite(vel), axis=1)
    return counts, vel, mask


def _lagged(z: np.ndarray, rows: np.ndarray, n_lags: int) -> np.ndarray:
    """Design rows [len(rows), n_lags * N]: lag-major, lag 0 (current bin) first."""
    idx = rows[:, None] - np.arange(n_lags)[None, :]
    X = z[np.clip(idx, 0, None)]
    X[idx < 0] = 0.0
    return X.reshape(len(rows), -1)


def _suff_stats(z, y, rows, n_lags, chunk):
    F, D = z.shape[1] * n_lags, y.shape[1]
    st = {"n": 0, "sx": np.zeros(F), "sy": np.zeros(D), "sxx": np.zeros((F, F)), "sxy": np.zeros((F, D)),
          "syy": np.zeros(D)}
    for s in range(0, len(rows), chunk):
        r = rows[s:s + chunk]
        X, Y = _lagged(z, r, n_lags), y[r]
        st["n"] += len(r)
        st["sx"] += X.sum(0)
        st["sy"] += Y.sum(0)
        st["sxx"] += X.T @ X
        st["sxy"] += X.T @ Y
        st["syy"] += (Y ** 2).sum(0)
    return st


def _add(a, b, sign=1):
    return {k: a[k] + sign * b[k] for k in a}


def _solve_path(st, alphas):
    """Ridge solutions (W [F, D], b [D]) for every alpha from centred sufficient statistics."""
    n = st["n"]
    mx, my = st["sx"] / n, st["sy"] / n
    C = st["sxx"] - n * np.outer(mx, mx)
    Cxy = st["sxy"] - n * np.outer(mx, my)
    lam, V = np.linalg.eigh(C)
    lam = np.clip(lam, 0, None)
    VtC = V.T @ Cxy
    out = []
    for a in alphas:
        W = V @ (VtC / (lam + a)[:, None])
        out.append((W, my - mx @ W))
    return out


def _r2_from_stats(st, W, b):
    """Variance-weighted R² of (W, b) on the rows summarised by ``st`` (as sklearn, force_finite)."""
    n = st["n"]
    sse = (st["syy"] - 2 * np.einsum("fd,fd->d", W, st["sxy"]) - 2 * b * st["sy"]
           + np.einsum("fd,fg,gd->d", W, st["sxx"], W) + 2 * b * (st["sx"] @ W) + n * b ** 2)
    sst = st["syy"] - st["sy"] ** 2 / n
    sse, sst = np.maximum(sse, 0), np.maximum(sst, 0)
    if np.any(sst > 0):
        w = sst > 0
        return float(1 - sse[w].sum() / sst[w].sum())
    return float(np.mean(np.where(sse == 0, 1.0, 0.0)))


def _cv_pieces(feats, sessions, n_lags: int, cv_folds: int, chunk: int) -> tuple[list[dict], int]:
    """Sufficient statistics of the CV pieces and the number of folds k: whole sessions (k = min(cv_folds,
    sessions)), or, with a single session, k contiguous time blocks of its fitted rows (ours)."""
    pieces = []
    if len(sessions) >= 2:
        for z, (_, v, m) in zip(feats, sessions):
            pieces.append(_suff_stats(z, v, np.flatnonzero(m), n_lags, chunk))
        k = min(cv_folds, len(pieces))
    else:
        z, (_, v, m) = feats[0], sessions[0]
        rows = np.flatnonzero(m)
        k = max(2, min(cv_folds, len(rows) // max(10 * n_lags, 1)))
        for r in np.array_split(rows, k):
            pieces.append(_suff_stats(z, v, r, n_lags, chunk))
    if sum(p["n"] for p in pieces) < 2:
        raise ValueError("fewer than 2 usable training bins (mask & finite velocity): nothing to fit.")
    return pieces, k


def _cv_scores(pieces: list[dict], total: dict, k: int, alphas: np.ndarray) -> np.ndarray:
    """Mean held-out variance-weighted R² per alpha over the folds (piece i in fold i mod k); folds whose held-out
    or training part has < 2 bins are left out (all zeros when none is usable)."""
    fold_of = [i % k for i in range(len(pieces))]
    scores = np.zeros((k, len(alphas)))
    counted = np.zeros(k, bool)
    for f in range(k):
        held = [p for p, g in zip(pieces, fold_of) if g == f and p["n"] >= 2]
        tr = total
        for p in (p for p, g in zip(pieces, fold_of) if g == f):
            tr = _add(tr, p, -1)
        if not held or tr["n"] < 2:
            continue
        counted[f] = True
        for j, (W, b) in enumerate(_solve_path(tr, alphas)):
            scores[f, j] = np.mean([_r2_from_stats(p, W, b) for p in held])
    return scores[counted].mean(0) if counted.any() else np.zeros(len(alphas))


def fit_wiener(
    train: Sequence[tuple],
    n_lags: int = 5,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    smooth_sigma: float = 0.0,
    zscore: ZScore = "session",
    cv_folds: int = 5,
    chunk: int = 4096,
) -> WienerModel:
    """Fit the ridge Wiener filter, choosing alpha by cross-validation over training sessions.

    Args:
      train: list of (counts [T, N], velocity [T, D], mask [T] bool) per training session (mask = bins to fit,
        e.g. ``eval_mask``; rows with non-finite velocity are dropped).
      n_lags: bins of history including the current one.
      alphas: ridge grid (penalty α‖W‖² on the sum-of-squares loss; the bias is not penalised).
      smooth_sigma: σ (bins) of the causal half-Gaussian smoothing; 0 = none.
      zscore: "session" (each session's own statistics), "train" (pooled training statistics) or "none".
      cv_folds: with ≥ 2 sessions, k = min(cv_folds, n_sessions) folds of whole sessions (session i in fold
        i mod k; k = n_sessions is leave-one-session-out); with one session, k contiguous time blocks (ours).
        Each held-out session (block) is scored with the variance-weighted R², averaged over them.

    Returns: WienerModel with the alpha of the best mean CV score refit on all training sessions.
    """
    if zscore not in ("session", "train", "none"):
        raise ValueError(f"zscore must be 'session', 'train' or 'none'; got {zscore!r}.")
    if not train:
        raise ValueError("train is empty: pass at least one (counts, velocity, mask) session.")
    if n_lags < 1:
        raise ValueError(f"n_lags must be >= 1; got {n_lags}.")
    alphas = np.asarray(sorted(float(a) for a in alphas))
    if alphas.size == 0 or np.any(alphas < 0):
        raise ValueError(f"alphas must be a non-empty grid of values >= 0; got {alphas.tolist()}.")
    sessions = [_check_session(i, it) for i, it in enumerate(train)]
    Ns = {c.shape[1] for c, _, _ in sessions}
    Ds = {v.shape[1] for _, v, _ in sessions}
    if len(Ns) != 1 or len(Ds) != 1:
        raise ValueError(f"all sessions need the same units and output dims; found N in {Ns}, D in {Ds}.")
    N, D = Ns.pop(), Ds.pop()

    smoothed = [smooth_causal(np.asarray(c, np.float64), smooth_sigma) for c, _, _ in sessions]
    train_stats = zscore_stats(np.concatenate(smoothed))
    if zscore == "session":
        feats = [(x - m) / s for x, (m, s) in ((x, zscore_stats(x)) for x in smoothed)]
    elif zscore == "train":
        feats = [(x - train_stats[0]) / train_stats[1] for x in smoothed]
    else:
        feats = smoothed

    pieces, k = _cv_pieces(feats, sessions, n_lags, cv_folds, chunk)
    total = pieces[0]
    for p in pieces[1:]:
        total = _add(total, p)
    cv = _cv_scores(pieces, total, k, alphas)
    best = int(np.argmax(cv))
    (W, b), = _solve_path(total, [alphas[best]])
    return WienerModel(
        W=W.reshape(n_lags, N, D).astype(np.float32), b=b.astype(np.float32), alphas=alphas, cv_scores=cv,
        train_mean=train_stats[0].astype(np.float32), train_std=train_stats[1].astype(np.float32),
        alpha=float(alphas[best]), n_lags=int(n_lags), smooth_sigma=float(smooth_sigma), zscore=zscore,
    )


def predict_wiener(model: WienerModel, counts, stats=None):
    """Causal predictions [T, D] (float32, jnp) for one session's counts [T, N].

    Args:
      stats: optional (mean [N], std [N]) of the smoothed counts to z-score with. Default: the session's own
        (``zscore="session"``), the stored training statistics (``"train"``), none (``"none"``). With fixed
        stats the prediction at bin t depends only on counts[: t + 1].
    """
    c = jnp.asarray(counts, jnp.float32)
    if c.ndim != 2 or c.shape[1] != model.W.shape[1]:
        raise ValueError(f"counts must be [T, N={model.W.shape[1]}]; got shape {tuple(c.shape)}.")
    x = smooth_causal(c, model.smooth_sigma)
    if stats is not None:
        mu, sd = jnp.asarray(stats[0], jnp.float32), jnp.asarray(stats[1], jnp.float32)
        x = (x - mu) / sd
    elif model.zscore == "session":
        mu, sd = x.mean(0), x.std(0)
        x = (x - mu) / jnp.where(sd < _STD_FLOOR, 1.0, sd)
    elif model.zscore == "train":
        x = (x - model.train_mean) / model.train_std
    W = jnp.asarray(model.W)
    y = jnp.asarray(model.b) + x @ W[0]
    for lag in range(1, model.n_lags):
        y = y + _shift(jnp, x, lag) @ W[lag]
    return y
