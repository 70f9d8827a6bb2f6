"""(ours) Cross-session drift augmentation of spike-token windows for stage C (issue 11).

docs/method.md §3 found held-out drift to be the first-order limit on held-out instruction retrieval: the
simulator's (and real arrays') later sessions have units that fall silent and channels that swap. This draws,
per training sample, a fresh version of both on the token window, so the encoder cannot rely on any single unit
or on a fixed unit-to-channel map. The paper does not do this; the ``paper-*`` presets leave it off.
"""

from __future__ import annotations

import numpy as np

from brainvla_jax.data.windows import SPIKE


def drift_augment(tokens: dict, rng: np.random.Generator, n_units: int, unit_dropout: float = 0.0,
                  unit_swap: float = 0.0) -> dict:
    """A copy of a token batch with simulated session drift, drawn independently for each sample.

    tokens: {"unit", "time", "type", "mask"} [B, L] (as :meth:`StoreSampler.tokens` returns them).
    unit_dropout: probability that a unit is silent in a sample — its SPIKE tokens are masked out (its START/END
    tokens stay: a silent channel is still a channel of the array).
    unit_swap: fraction of the units whose ids are exchanged in disjoint random pairs (every token of a swapped
    unit carries its partner's id: the channel swaps of a re-implanted or re-sorted array).
    Returns a new dict (the input is not modified); with both rates 0 the arrays are returned as copies, unchanged.
    """
    if not (0.0 <= unit_dropout < 1.0 and 0.0 <= unit_swap <= 1.0):
        raise ValueError(f"drift_augment: expected 0 ≤ unit_dropout < 1 and 0 ≤ unit_swap ≤ 1, got unit_dropout="
                         f"{unit_dropout}, unit_swap={unit_swap}. Fix: pass rates in those ranges (0 turns one off).")
    unit = np.array(tokens["unit"], copy=True)
    mask = np.array(tokens["mask"], copy=True)
    is_spike = np.asarray(tokens["type"]) == SPIKE
    n_pairs = int(round(unit_swap * n_units / 2))
    for b in range(unit.shape[0]):
        if unit_dropout > 0:
            silent = rng.random(n_units) < unit_dropout
            mask[b] &= ~(is_spike[b] & silent[np.clip(unit[b], 0, n_units - 1)])
        if n_pairs > 0:
            perm = np.arange(n_units)
            chosen = rng.permutation(n_units)[:2 * n_pairs]
            perm[chosen[0::2]], perm[chosen[1::2]] = chosen[1::2], chosen[0::2]
            unit[b] = perm[np.clip(unit[b], 0, n_units - 1)]  # padding (masked) rows are remapped harmlessly
    out = dict(tokens)
    out.update(unit=unit, mask=mask, time=np.array(tokens["time"], copy=True), type=np.array(tokens["type"], copy=True))
    return out
