"""Training samples drawn from an episode store: spike-window tokens, GT frames, proprio, action chunks.

A sample is one bin t of one episode (the paper: "for each timestep t, the model receives a causal neural
window N[t−1 s, t], the ground-truth rendered observation o_t stored in the dataset, and the proprioceptive
state p_t", supervised by the action chunk A_t = a_t..a_{t+7}). The batch at ``step`` is a pure function of
(seed, step), so resumed training replays exactly the same batches.

Frames are rendered on demand from the stored GT states (qpos, mocap) by the JAX ray caster, batched and
jitted once per batch size. Token windows are padded to one fixed length per sampler (the bucket that holds
the split's busiest window), so the training step compiles once.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from brainvla_jax.data import windows
from brainvla_jax.data.episodes import EpisodeStore


def keep_episodes(episodes, fraction: float, session: str, seed: int | None = None) -> np.ndarray:
    """The episodes of one session that a data fraction keeps (whole episodes, at least one), sorted.

    ``seed`` None: the first ``round(fraction * n)`` in index order (deterministic). An int: a random subset of
    that size drawn from ``(seed, session)`` (ours, for data-efficiency curves: each seed its own subset). Every
    trainer (POYO/LSTM cells, stage B, stage C) uses this rule, so one (fraction, seed) keeps the same episodes
    for all of them.

    >>> keep_episodes([4, 2, 3, 1], 0.5, "s0").tolist()
    [1, 2]
    >>> len(keep_episodes(range(10), 0.3, "s0", seed=1))
    3
    """
    eps = np.sort(np.asarray(list(episodes), np.int64))
    if fraction >= 1 or not len(eps):
        return eps
    n = max(1, int(round(fraction * len(eps))))
    if seed is None:
        return eps[:n]
    rng = np.random.default_rng([int(seed), zlib.crc32(str(session).encode())])
    return np.sort(rng.choice(eps, n, replace=False))


@dataclass
class _Rows:
    rows: np.ndarray        # global bin rows
    session: np.ndarray     # session index per row
    t_end: np.ndarray       # window end (seconds, session clock)


def _fraction_episodes(store: EpisodeStore, splits: Sequence[str], rows: np.ndarray, fraction: float,
                       seed: int | None) -> list:
    """Data-efficiency curves: the episodes :func:`keep_episodes` keeps in every session (ours: whole episodes,
    so no trial is cut). Candidates: the sessions' episodes that hold ``rows`` (seed None, the original rule), or
    all of the splits' episodes of each session (seeded: the same subset whatever the rows' filter)."""
    ep = store.row_episode(rows)
    sess = store.column("episodes", "session")
    keep: list = []
    for s in np.unique(sess[np.unique(ep)]):
        if seed is None:
            cand = np.unique(ep[sess[ep] == s])
        else:
            cand = np.concatenate([store.episode_ids(sp, session=s.decode()) for sp in splits])
        keep.extend(keep_episodes(cand, fraction, s.decode(), seed))
    return keep


class StoreSampler:
    """Deterministic minibatches of training samples from a split of an episode store.

    require_instruction: only bins inside a supported task segment (D1) / a described trial (D2) — the
    samples stage B and C train on; False: every eval-mask bin of every episode (the POYO/LSTM baselines).
    fraction / subset_seed: keep only :func:`keep_episodes`' episodes of every session (subset_seed None: the
    first ``fraction``; an int: a seeded random subset of the split's episodes of that session).
    spike_norm_s: > 0 adds each window's ``unit_bias`` (causal spike-rate normalisation over that many seconds
    of the session's past, ``PipelineConfig.spike_norm_s``); 0 = the paper's raw spike tokens.
    """

    def __init__(self, store: EpisodeStore, split: str | Sequence[str], batch_size: int, seed: int = 0,
                 require_instruction: bool = True, fraction: float = 1.0, buckets=windows.DEFAULT_BUCKETS,
                 subset_seed: int | None = None, spike_norm_s: float = 0.0):
        self.store, self.batch_size, self.seed = store, int(batch_size), int(seed)
        splits = [split] if isinstance(split, str) else list(split)
        rows = []
        for sp in splits:
            if require_instruction:
                rows.append(store.training_rows(sp))
            else:
                eps = store.episode_ids(sp)
                offs, lens = store.column("episodes", "offset")[eps], store.column("episodes", "length")[eps]
                r = np.concatenate([np.arange(o, o + n) for o, n in zip(offs, lens)]) if len(eps) else np.zeros(0, int)
                ev = store.column("bins", "eval_mask")
                rows.append(r[ev[r]])
        rows = np.sort(np.concatenate(rows)) if rows else np.zeros(0, np.int64)
        if not 0 < fraction <= 1:
            raise ValueError(f"fraction of training data must be in (0, 1], got {fraction}")
        if fraction < 1 and len(rows):
            rows = rows[np.isin(store.row_episode(rows), _fraction_episodes(store, splits, rows, fraction,
                                                                            subset_seed))]
        if len(rows) == 0:
            raise ValueError(f"no training samples in split(s) {splits} of {store.path} "
                             f"(require_instruction={require_instruction})")
        ep = store.row_episode(rows)
        sess_names = [s.decode() for s in store.column("episodes", "session")]
        start = store.column("episodes", "start_bin")
        offs = store.column("episodes", "offset")
        self.sessions = sorted(set(sess_names[e] for e in np.unique(ep)))
        sidx = {s: i for i, s in enumerate(self.sessions)}
        self.spikes = [store.session_spikes(s) for s in self.sessions]
        session = np.array([sidx[sess_names[e]] for e in ep], np.int32)
        sbin = start[ep] + (rows - offs[ep])
        t_end = np.array([self.spikes[s].bin_end[b] for s, b in zip(session, sbin)], np.float64)
        self.data = _Rows(rows=rows, session=session, t_end=t_end)
        # fixed token length: the busiest window of these rows, bucketed
        mx = 0
        for i, sp in enumerate(self.spikes):
            m = session == i
            if m.any():
                mx = max(mx, windows.max_window_spikes(sp.spike_times, t_end[m]))
        self.n_units = store.n_units
        self.token_len = windows.bucket_length(mx + 2 * self.n_units, buckets)
        self.spike_norm_s = float(spike_norm_s)  # causal spike-rate normalisation (ours; 0 = off, the paper)
        self._unit_index: dict[int, tuple] = {}

    def __len__(self) -> int:
        return len(self.data.rows)

    def indices(self, step: int) -> np.ndarray:
        """Sample indices of the batch at ``step`` (pure in (seed, step); with replacement across steps)."""
        rng = np.random.default_rng([self.seed, int(step)])
        return rng.integers(0, len(self.data.rows), self.batch_size)

    def tokens(self, idx: np.ndarray) -> dict:
        """Spike-window tokens of samples ``idx``: unit/time/type/mask [B, token_len] (and unit_bias [B, N] of
        the running spike-rate normalisation when ``spike_norm_s`` > 0: :func:`windows.running_unit_bias`)."""
        B, L = len(idx), self.token_len
        out = dict(unit=np.zeros((B, L), np.int32), time=np.zeros((B, L), np.float32),
                   type=np.zeros((B, L), np.int32), mask=np.zeros((B, L), bool))
        sess = self.data.session[idx]
        for s in np.unique(sess):
            sel = np.nonzero(sess == s)[0]
            sp = self.spikes[s]
            tb = windows.tokenize_windows(sp.spike_times, sp.spike_units, self.n_units, self.data.t_end[idx[sel]],
                                          min_len=L, buckets=(L,))
            out["unit"][sel], out["time"][sel] = tb.unit, tb.time
            out["type"][sel], out["mask"][sel] = tb.type, tb.mask
            if self.spike_norm_s > 0:
                if s not in self._unit_index:  # the session's spikes grouped by unit, once
                    self._unit_index[s] = windows.unit_spike_index(sp.spike_times, sp.spike_units, self.n_units)
                out.setdefault("unit_bias", np.zeros((B, self.n_units), np.float32))[sel] = windows.running_unit_bias(
                    sp.spike_times, sp.spike_units, self.n_units, self.data.t_end[idx[sel]],
                    windows.session_start(sp.bin_end), self.spike_norm_s, index=self._unit_index[s])
        return out

    def arrays(self, idx: np.ndarray, names=("pose", "chunk", "chunk_mask", "instruction_id", "action", "qpos",
                                             "mocap_pos")) -> dict:
        return self.store.bins(self.data.rows[idx], names)

    def batch(self, step: int, with_tokens: bool = True, names=None) -> dict:
        idx = self.indices(step)
        out = self.arrays(idx) if names is None else self.arrays(idx, names)
        if with_tokens:
            out.update(self.tokens(idx))
        out["rows"] = self.data.rows[idx]
        return out
