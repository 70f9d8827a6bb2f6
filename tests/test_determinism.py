"""Stage B is bit-reproducible on CPU with several threads: the same batch gives the same gradients, bit for bit.

A tiny quickstart run twice from fresh clones gave the same D2 rows but other D1 stage-B numbers (oracle SR 0.18
vs 0.25): one gradient (the learned action queries, looked up by advanced indexing whose backward accumulates
with atomics on CPU) differed in its last bit from run to run, and training carried the difference on.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vla_bridge.config import get_config
from vla_bridge.oft import build_policy
from vla_bridge.tokenizer import build_tiny_tokenizer
from vla_bridge.train import prepare_for_stage_b, stage_b_loss


@pytest.fixture
def two_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(2)  # the race needs threads; the suite's other torch tests may run single-threaded
    yield
    torch.set_num_threads(n)


def _grads(cfg, tok, batch):
    model = build_policy(cfg, device=torch.device("cpu"), seed=0)
    prepare_for_stage_b(model, lora=False, full_backbone=True)
    img, pn, an, instr = batch
    loss = stage_b_loss(model, tok, img, pn, an, instr, crop="none", augment=False, autocast=False, loss="mse")
    loss.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_stage_b_gradients_are_bit_reproducible_with_threads(two_threads):
    cfg = get_config("tiny-d1")
    assert cfg.action_queries  # the tiny presets' learned placeholders: the gradient that raced
    tok = build_tiny_tokenizer()
    rng = np.random.default_rng(0)
    b = 16
    batch = (torch.from_numpy(rng.integers(0, 255, (b, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)),
             torch.from_numpy(rng.normal(size=(b, cfg.proprio_dim)).astype(np.float32)),
             torch.from_numpy(rng.normal(size=(b, cfg.chunk, cfg.action_dim)).astype(np.float32)),
             ["pick up the cube", "move the hand to the left target"] * (b // 2))
    ref = _grads(cfg, tok, batch)
    for _ in range(5):
        got = _grads(cfg, tok, batch)
        differ = [n for n in ref if not torch.equal(ref[n], got[n])]
        assert not differ, differ
