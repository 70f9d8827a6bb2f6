"""Causal spike windows as POYO-style tokens, and causal binned history.

A query at time ``t_end`` sees the spikes with ``t_end − window ≤ t < t_end`` (docs/architecture.md, "Time
conventions": for a query at bin k, ``t_end = bin_end[k]``). Each spike is a token (unit id, time relative to
the window start, type SPIKE); every unit also gets one START token at time 0 and one END token at time
``window``, so units that did not spike are visible (specs/encoder.md). Windows that begin before the recording
simply hold fewer spikes (zero-padded history); their start is still ``t_end − window`` (negative), so token
times stay in [0, window].

Token order inside a row (ours; attention does not care): START of units 0..N−1, then the window's spikes in
time order, then END of units 0..N−1, then padding (mask False, unit 0, time 0, type SPIKE).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

SPIKE, START, END = 0, 1, 2
#: padded token lengths: multiples of 256 up to 4096, then of 512 up to 8192 — at most 12.5 % padding above 2048
#: tokens (ours; session 17). The earlier powers of two padded the tiny D1 store's busiest training window (2,211
#: tokens) to 4,096 and D2's (1,243) to 2,048, and the spike encoder's cost grows with the padded length: its
#: forward + backward at batch 32 took 200 ms of a 452 ms stage-C step on 2 cores. Padding is masked out, so the
#: encoder's output does not depend on the bucket (up to float summation order).
DEFAULT_BUCKETS = tuple(range(256, 4096, 256)) + tuple(range(4096, 8192 + 1, 512))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TokenBatch:
    """Padded token rows, one per query. All fields are [Q, L]."""

    unit: np.ndarray  # int32 [Q, L]
    time: np.ndarray  # float32 [Q, L], seconds from the window start, in [0, window]
    type: np.ndarray  # int32 [Q, L], SPIKE / START / END
    mask: np.ndarray  # bool [Q, L], False on padding

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.unit.shape)


def bucket_length(n: int, buckets=DEFAULT_BUCKETS) -> int:
    """The smallest bucket ≥ ``n``.

    >>> bucket_length(300)
    512
    """
    for b in sorted(buckets):
        if b >= n:
            return int(b)
    raise ValueError(
        f"a window needs {n} tokens but the largest bucket is {max(buckets)}: pass larger buckets "
        f"(e.g. buckets=(..., {1 << int(np.ceil(np.log2(max(n, 1))))})) or a shorter window."
    )


def _check_spikes(spike_times, spike_units, n_units, validate):
    st = np.asarray(spike_times)
    su = np.asarray(spike_units)
    if st.ndim != 1 or su.shape != st.shape:
        raise ValueError(
            f"spike_times and spike_units must be 1-D of equal length; got {st.shape} and {su.shape}."
        )
    if validate and st.size:
        if np.any(np.diff(st) < 0):
            raise ValueError("spike_times must be sorted ascending; sort them (and spike_units with them) first.")
        lo, hi = int(su.min()), int(su.max())
        if lo < 0 or hi >= n_units:
            raise ValueError(f"spike_units must lie in [0, n_units={n_units}); found values in [{lo}, {hi}].")
    return st, su


def window_bounds(spike_times, t_end, window: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Index range ``[lo, hi)`` into the sorted ``spike_times`` of each causal window (int64 [Q] each)."""
    st = np.asarray(spike_times)
    te = np.asarray(t_end, dtype=np.float64).reshape(-1)
    lo = np.searchsorted(st, te - window, side="left")
    hi = np.searchsorted(st, te, side="left")
    return lo, hi


def max_window_spikes(spike_times, t_end, window: float = 1.0) -> int:
    """The largest number of spikes in any of the windows ending at ``t_end`` (to size ``max_spikes``)."""
    lo, hi = window_bounds(spike_times, t_end, window)
    return int((hi - lo).max(initial=0))


def tokenize_windows(
    spike_times,
    spike_units,
    n_units: int,
    t_end,
    window: float = 1.0,
    buckets=DEFAULT_BUCKETS,
    min_len: int | None = None,
    validate: bool = True,
) -> TokenBatch:
    """Tokenize the causal windows ending at ``t_end`` (numpy, vectorised: no loop per spike or query).

    Args:
      spike_times: float64 [S] sorted spike times (s).
      spike_units: int [S] unit of each spike, in [0, n_units).
      n_units: units of the recording (each gets a START and an END token).
      t_end: float [Q] window ends (s); the window is [t_end − window, t_end).
      window: window length (s).
      buckets: allowed padded lengths; the batch is padded to the smallest bucket ≥ its longest row.
      min_len: pad to at least this (e.g. to keep one bucket across batches).
      validate: check sortedness and unit range (O(S); pass False in a hot loop once validated).

    Returns:
      TokenBatch of shape [Q, L], L the chosen bucket.
    """
    st, su = _check_spikes(spike_times, spike_units, n_units, validate)
    te = np.asarray(t_end, dtype=np.float64).reshape(-1)
    lo, hi = window_bounds(st, te, window)
    count = hi - lo
    n_tok = count + 2 * n_units
    longest = int(n_tok.max(initial=2 * n_units))
    if longest > max(buckets):
        q = int(np.argmax(n_tok))
        raise ValueError(
            f"window ending at t={te[q]:.4f} s holds {int(count[q])} spikes + {2 * n_units} START/END tokens = "
            f"{longest} tokens, more than the largest bucket {max(buckets)}: pass larger buckets or a shorter window."
        )
    L = bucket_length(max(longest, min_len or 0), buckets)

    j = np.arange(L)[None, :]  # [1, L]
    c = count[:, None]
    is_start = np.broadcast_to(j < n_units, (te.size, L))
    is_spike = (j >= n_units) & (j < n_units + c)
    is_end = (j >= n_units + c) & (j < 2 * n_units + c)
    spike_idx = np.where(is_spike, lo[:, None] + (j - n_units), 0)
    if st.size:
        sp_unit = su[spike_idx]
        sp_time = st[spike_idx] - (te[:, None] - window)
    else:
        sp_unit = np.zeros((te.size, L), np.int32)
        sp_time = np.zeros((te.size, L))
    unit = np.where(is_start, j, np.where(is_spike, sp_unit, np.where(is_end, j - n_units - c, 0)))
    time = np.where(is_spike, sp_time, np.where(is_end, window, 0.0))
    typ = np.where(is_start, START, np.where(is_end, END, SPIKE))
    mask = is_start | is_spike | is_end
    return TokenBatch(
        unit=unit.astype(np.int32),
        time=time.astype(np.float32),
        type=typ.astype(np.int32),
        mask=np.ascontiguousarray(mask),
    )


def window_tokens_jax(spike_times, spike_units, n_spikes, n_units: int, t_end, max_spikes: int, window: float = 1.0):
    """The tokens of :func:`tokenize_windows`, computed on device with static shapes (jit/vmap-friendly).

    Args:
      spike_times: float32 [S] sorted spike times (s), possibly padded at the end; only the first
        ``n_spikes`` are used. Precision (float32): at 20 minutes (~1200 s) one ulp is 1.2e-4 s, so times are
        resolved to ~0.1 ms — fine for 1 ms spikes; window membership can differ from the float64 numpy
        version only for spikes within ~0.1 ms of a window edge. Pass times relative to the session start.
      spike_units: int [S].
      n_spikes: number of valid spikes (int or int scalar array), or None for all S.
      n_units: static; each unit gets START/END tokens.
      t_end: float32 scalar or [...] window end(s); the outputs get t_end's shape in front.
      max_spikes: static number of spike slots. If a window holds more spikes, only its **latest**
        ``max_spikes`` spikes are kept (inside jit failures are data, not errors); size it with
        :func:`max_window_spikes`.
      window: static window length (s).

    Returns:
      (unit int32, time float32, type int32, mask bool), each [..., 2 * n_units + max_spikes]: START tokens,
      spike slots, END tokens. Valid tokens are the same multiset as the numpy version's.
    """
    times = jnp.asarray(spike_times, jnp.float32)
    units = jnp.asarray(spike_units, jnp.int32)
    S = times.shape[0]
    if n_spikes is not None:
        times = jnp.where(jnp.arange(S) < n_spikes, times, jnp.inf)
    te = jnp.asarray(t_end, jnp.float32)
    start = te - jnp.float32(window)
    lo = jnp.searchsorted(times, start, side="left")
    hi = jnp.searchsorted(times, te, side="left")
    lo = jnp.maximum(lo, hi - max_spikes)
    idx = lo[..., None] + jnp.arange(max_spikes)
    valid = idx < hi[..., None]
    idx = jnp.clip(idx, 0, max(S - 1, 0))
    if S:
        sp_unit = jnp.where(valid, units[idx], 0)
        sp_time = jnp.where(valid, times[idx] - start[..., None], 0.0)
    else:
        sp_unit = jnp.zeros(idx.shape, jnp.int32)
        sp_time = jnp.zeros(idx.shape, jnp.float32)
    batch = te.shape
    ids = jnp.broadcast_to(jnp.arange(n_units, dtype=jnp.int32), batch + (n_units,))
    unit = jnp.concatenate([ids, sp_unit.astype(jnp.int32), ids], axis=-1)
    time = jnp.concatenate(
        [jnp.zeros(batch + (n_units,)), sp_time, jnp.full(batch + (n_units,), window)], axis=-1
    ).astype(jnp.float32)
    typ = jnp.concatenate(
        [jnp.full(batch + (n_units,), START), jnp.full(idx.shape, SPIKE), jnp.full(batch + (n_units,), END)],
        axis=-1,
    ).astype(jnp.int32)
    ones = jnp.ones(batch + (n_units,), bool)
    mask = jnp.concatenate([ones, valid, ones], axis=-1)
    return unit, time, typ, mask


def session_start(bin_end) -> float:
    """Start (s) of a session's first bin: ``bin_end[0]`` minus one bin width (20 ms for a single bin)."""
    be = np.asarray(bin_end, np.float64).reshape(-1)
    if be.size == 0:
        raise ValueError("a session without bins has no start")
    return float(be[0] - (be[1] - be[0] if be.size > 1 else 0.02))


#: Rates below this (Hz) count as this in :func:`running_unit_bias` (units silent so far; ours).
RATE_FLOOR_HZ = 1.0
#: The rate (Hz) whose spikes keep weight 1 under :func:`running_unit_bias` (ours: a typical motor-cortex unit;
#: it keeps spike tokens about as heavy, against the START/END tokens, as without the normalisation).
REFERENCE_RATE_HZ = 10.0


def unit_spike_index(spike_times, spike_units, n_units: int) -> tuple[np.ndarray, np.ndarray]:
    """One session's spike times grouped by unit (time-sorted within each) and the group offsets ``[n_units + 1]``:
    unit u's spikes are ``times[first[u]:first[u + 1]]`` (the index :func:`running_unit_bias` counts in; build it
    once per session where many queries are counted)."""
    st, su = _check_spikes(spike_times, spike_units, n_units, validate=False)
    order = np.argsort(su, kind="stable")
    return st[order], np.searchsorted(su[order], np.arange(n_units + 1))


def running_unit_bias(spike_times, spike_units, n_units: int, t_end, t_start: float, history_s: float,
                      floor_hz: float = RATE_FLOOR_HZ, window: float = 1.0, index=None) -> np.ndarray:
    """Causal spike-rate normalisation of the spike encoder (ours): per-query, per-unit attention log-weights.

    For a query ending at ``t_end``, r_u is unit u's rate over the last ``history_s`` seconds,
    ``[max(t_start, t_end − history_s), t_end)`` (the session's own past only — ``t_start`` is its first bin's
    start — and at least ``window`` long), floored at ``floor_hz``; ``bias_u = log(10 Hz / r_u)``
    (:data:`REFERENCE_RATE_HZ`). A spike of unit u then weighs ``10 Hz / r_u`` in the encoder's
    cross-attention, so a unit's attention mass follows its count relative to its own recent rate in this
    session, as z-scoring does for binned counts: a unit whose rate scales by g between sessions (gain or
    baseline drift) gives the encoder the same input, exactly, once its history has the new rate.

    Args:
      spike_times, spike_units: one session's sorted spikes; n_units: its units.
      t_end: float [Q] query window ends (s). index: :func:`unit_spike_index` of these spikes (None: built here).
      Returns float32 [Q, n_units].

    >>> st, su = np.array([0.1, 0.2, 0.3, 0.4, 0.5]), np.array([0, 0, 0, 0, 1])
    >>> [round(float(x), 3) for x in running_unit_bias(st, su, 2, [1.0], 0.0, 30.0)[0]]  # 4 Hz; 1 Hz
    [0.916, 2.303]
    """
    if not history_s >= window:
        raise ValueError(f"spike-rate normalisation history must be >= the window ({window} s), got {history_s!r}.")
    if not floor_hz > 0:
        raise ValueError(f"rate floor must be > 0 Hz, got {floor_hz!r}.")
    te = np.asarray(t_end, np.float64).reshape(-1)
    lo_t = np.maximum(float(t_start), te - history_s)
    dur = np.maximum(te - lo_t, window)
    ts, first = unit_spike_index(spike_times, spike_units, n_units) if index is None else index
    count = np.empty((te.size, n_units), np.float64)
    for u in range(n_units):
        tu = ts[first[u]:first[u + 1]]
        count[:, u] = np.searchsorted(tu, te, side="left") - np.searchsorted(tu, lo_t, side="left")
    return (np.log(REFERENCE_RATE_HZ) - np.log(np.maximum(count / dur[:, None], floor_hz))).astype(np.float32)


def count_history(counts, k, n_lags: int) -> np.ndarray:
    """Causal binned history: for each query bin k, bins k−n_lags+1 .. k (oldest first), zero before bin 0.

    Args:
      counts: [T, N] binned spike counts (or any per-bin features).
      k: int [Q] query bins, each in [0, T).
      n_lags: number of bins including the current one.

    Returns:
      float32 [Q, n_lags, N]; ``out[q, -1] = counts[k[q]]``.

    >>> count_history(np.arange(3)[:, None], [0, 2], 2)[..., 0].tolist()
    [[0.0, 0.0], [1.0, 2.0]]
    """
    c = np.asarray(counts)
    k = np.asarray(k).reshape(-1)
    if c.ndim != 2:
        raise ValueError(f"counts must be [T, N]; got shape {c.shape}.")
    if n_lags < 1:
        raise ValueError(f"n_lags must be >= 1; got {n_lags}.")
    T = c.shape[0]
    if k.size and (k.min() < 0 or k.max() >= T):
        raise ValueError(f"query bins k must lie in [0, T={T}); found values in [{k.min()}, {k.max()}].")
    idx = k[:, None] + np.arange(1 - n_lags, 1)[None, :]
    out = c[np.clip(idx, 0, max(T - 1, 0))].astype(np.float32)
    out[idx < 0] = 0.0
    return out
