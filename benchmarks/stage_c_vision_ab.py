"""A/B in one process: the torch half of a stage-C step fed frames vs the frozen policy's precomputed vision tokens.

    python benchmarks/stage_c_vision_ab.py runs/quickstart h1      # QS_DIR (a finished quickstart) and dataset

Stage C's pool keeps each pooled frame's vision tokens (``TorchVLAPolicy.vision_tokens``) instead of re-running the
frozen ViT per draw; this times ``action_loss_and_grad`` both ways on random frames of the store's image size
(batch 8, as the tiny presets), interleaved so that machine load hits both arms alike.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.stages.policy import load_trained_policy


def _ms(f, n=30) -> float:
    f()
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n * 1e3


def main(qs: str, ds: str, batch: int = 8, size: int = 112, reps: int = 3) -> None:
    with EpisodeStore(f"{qs}/{ds}/episodes.h5") as store:
        pol = load_trained_policy(f"{qs}/{ds}/policy", store)
    cfg, rng = pol.cfg, np.random.default_rng(0)
    img = rng.integers(0, 255, (batch, size, size, 3), dtype=np.uint8)
    z = torch.randn(batch, cfg.n_neural_slots, cfg.hidden_size)
    pn, an = torch.randn(batch, cfg.proprio_dim), torch.randn(batch, cfg.chunk, cfg.action_dim)
    vis = pol.vision_tokens(img)
    for _ in range(reps):
        a = _ms(lambda: pol.action_loss_and_grad(z, img, pn, an))
        b = _ms(lambda: pol.action_loss_and_grad(z, None, pn, an, vision=vis))
        c = _ms(lambda: pol.vision_tokens(img))
        print(f"frames {a:.1f} ms   vision tokens {b:.1f} ms   (ViT + preprocessing alone {c:.1f} ms)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
