"""(ours) Drift augmentation of stage C's spike windows (``data.augment.drift_augment``): silent units mask
only spike tokens, channel swaps are a consistent pairwise relabelling, every sample gets its own draw, and
stage C's training batches (never its validation) carry it, seeded by the step."""

import dataclasses

import numpy as np
import pytest

from brainvla_jax.data import windows
from brainvla_jax.data.augment import drift_augment

N_UNITS = 40


def _tokens(batch=6, seed=0):
    rng = np.random.default_rng(seed)
    t_end = np.linspace(1.5, 9.0, batch)
    st = np.sort(rng.uniform(0, 10, 4000))
    su = rng.integers(0, N_UNITS, st.size)
    tb = windows.tokenize_windows(st, su, N_UNITS, t_end)
    return dict(unit=tb.unit, time=tb.time, type=tb.type, mask=tb.mask)


def test_dropout_silences_whole_units_and_only_their_spike_tokens():
    tok = _tokens()
    before = {k: v.copy() for k, v in tok.items()}
    out = drift_augment(tok, np.random.default_rng(1), N_UNITS, unit_dropout=0.3)
    for k in before:  # the input is not modified
        np.testing.assert_array_equal(tok[k], before[k])
    spike = tok["type"] == windows.SPIKE
    assert np.all(out["mask"][~spike] == tok["mask"][~spike])  # START/END and padding untouched
    assert not np.any(out["mask"] & ~tok["mask"])  # nothing unmasked
    np.testing.assert_array_equal(out["unit"], tok["unit"])
    frac, sets = [], []
    for b in range(tok["unit"].shape[0]):
        real = spike[b] & tok["mask"][b]
        dropped = real & ~out["mask"][b]
        silent = set(tok["unit"][b][dropped])
        # a silenced unit loses every spike of the window, a kept one none
        assert not np.any(real & out["mask"][b] & np.isin(tok["unit"][b], list(silent)))
        frac.append(len(silent) / len(set(tok["unit"][b][real])))
        sets.append(frozenset(silent))
    assert 0.15 < np.mean(frac) < 0.45  # about unit_dropout of the units
    assert len(set(sets)) > 1  # every sample its own draw


def test_swap_is_a_consistent_pairwise_relabelling_per_sample():
    tok = _tokens()
    out = drift_augment(tok, np.random.default_rng(2), N_UNITS, unit_swap=0.2)
    np.testing.assert_array_equal(out["mask"], tok["mask"])
    maps = []
    for b in range(tok["unit"].shape[0]):
        m = tok["mask"][b]
        pairs = set(zip(tok["unit"][b][m].tolist(), out["unit"][b][m].tolist()))
        f = dict(pairs)
        assert len(f) == len(pairs)  # one new id per old id: a function
        assert sorted(f.values()) == sorted(f)  # of the START/END-complete unit set onto itself: a permutation
        moved = {u for u, v in f.items() if u != v}
        assert len(moved) == 2 * round(0.2 * N_UNITS / 2)
        assert all(f[f[u]] == u for u in moved)  # pairs: an involution
        maps.append(tuple(sorted(moved)))
    assert len(set(maps)) > 1


def test_off_is_identity_and_bad_rates_are_refused():
    tok = _tokens(batch=2)
    out = drift_augment(tok, np.random.default_rng(0), N_UNITS)
    for k in tok:
        np.testing.assert_array_equal(out[k], tok[k])
    with pytest.raises(ValueError, match="unit_dropout"):
        drift_augment(tok, np.random.default_rng(0), N_UNITS, unit_dropout=1.0)


def test_stage_c_training_batches_carry_the_augmentation_seeded_by_step(debug_stores):
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data.episodes import EpisodeStore
    from brainvla_jax.data.samples import StoreSampler
    from brainvla_jax.stages import encoder as encoder_stage

    base = get_pipeline("debug-d2")
    aug = dataclasses.replace(base, stage_c_unit_dropout=0.5, stage_c_unit_swap=0.25)
    with pytest.raises(ValueError, match="stage_c_unit_dropout"):
        dataclasses.replace(base, stage_c_unit_dropout=-0.1)
    with EpisodeStore(debug_stores["m2"]) as store:
        sampler = StoreSampler(store, "train", base.stage_c_batch, seed=1)
        plain = encoder_stage._stage_c_batch_fn(base, "align", sampler, None)
        drifted = encoder_stage._stage_c_batch_fn(aug, "align", sampler, None)
        a, b, b_again = plain(3), drifted(3), drifted(3)
    for k in ("unit", "mask"):
        np.testing.assert_array_equal(b[k], b_again[k])  # a function of the step: resume replays it
    assert not np.array_equal(a["mask"], b["mask"]) and not np.array_equal(a["unit"], b["unit"])
    assert not np.any(b["mask"] & ~a["mask"])
    np.testing.assert_array_equal(a["instruction_id"], b["instruction_id"])
