"""The neural–language similarity matrix (the paper's alignment figure): held-out neural embeddings averaged
per instruction, compared instruction × instruction with the frozen policy's language embeddings.

For samples of a split, the stage C encoder's output is mean-pooled over its latents
(:func:`brainvla_jax.align.mean_over_latents`, the same pooled vector the alignment loss and
:func:`brainvla_jax.stages.encoder.instruction_retrieval` use) and averaged per instruction id; the language
side is ``policy.language_targets`` of the dataset's instruction table. Both matrices are cosine similarities
of L2-normalised rows.
"""

from __future__ import annotations

import numpy as np

from brainvla_jax.data.episodes import EpisodeStore


def cosine_matrix(x: np.ndarray) -> np.ndarray:
    """``float [N, D] -> [N, N]`` cosine similarities of the rows; a non-finite row gives a NaN row/column.

    >>> cosine_matrix(np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 3.0]])).round(3).tolist()
    [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    x = np.asarray(x, np.float64)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    xn = np.where(n > 0, x / np.where(n > 0, n, 1.0), np.nan)
    return xn @ xn.T


def offdiag_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of the off-diagonal entries of two ``[N, N]`` matrices where both are finite (how
    much the neural similarity structure follows the language one); NaN with fewer than 3 such entries."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    keep = ~np.eye(len(a), dtype=bool) & np.isfinite(a) & np.isfinite(b)
    if keep.sum() < 3 or np.std(a[keep]) == 0 or np.std(b[keep]) == 0:
        return float("nan")
    return float(np.corrcoef(a[keep], b[keep])[0, 1])


def instruction_embeddings(cfg, store_path, encoder_dir, policy_dir, split: str = "test", n_batches: int = 16,
                           batch_size: int = 32, seed: int = 3) -> dict:
    """Per-instruction mean neural embedding of ``split`` samples and the language embeddings.

    Returns {"neural": float [I, D] (NaN rows for instructions with no sample), "language": [I, D],
    "counts": int [I], "instructions": [str] * I}."""
    import jax.numpy as jnp

    from brainvla_jax.align import mean_over_latents
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.data.samples import StoreSampler
    from brainvla_jax.stages.encoder import load_encoder
    from brainvla_jax.stages.policy import load_trained_policy

    store = EpisodeStore(store_path)
    try:
        policy = load_trained_policy(policy_dir, store)
        strings = list(instr.instructions(store.dataset))
        lang = np.array(policy.language_targets(strings), np.float64)
        encode, params = load_encoder(encoder_dir, cfg, store)
        sums = np.zeros_like(lang)
        counts = np.zeros(len(strings), np.int64)
        sampler = StoreSampler(store, split, batch_size, seed=seed, spike_norm_s=cfg.spike_norm_s)
        for i in range(n_batches):
            b = sampler.batch(i, names=("instruction_id",))
            z = encode(params, jnp.asarray(b["unit"]), jnp.asarray(b["time"]), jnp.asarray(b["type"]),
                       jnp.asarray(b["mask"]), b.get("unit_bias"))
            zp = np.array(mean_over_latents(z), np.float64)
            ids = np.asarray(b["instruction_id"], np.int64)
            np.add.at(sums, ids, zp)
            np.add.at(counts, ids, 1)
    finally:
        store.close()
    with np.errstate(invalid="ignore", divide="ignore"):
        neural = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], np.nan)
    return dict(neural=neural, language=lang, counts=counts, instructions=strings)
