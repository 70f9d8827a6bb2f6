"""The binned Table 1 baselines as sweep cells (issue 13: "the training of each one runs batched over cells").

Variants (the ``brainvla baselines --which`` names): ``ndt2``, ``spint``, ``ndt3``, ``nomad``, ``cyclegan``.

- **Batched** (one :class:`~brainvla_jax.sweep.engine.CellProgram` per group): the supervised training on the
  source (training) sessions of NDT2-style, SPINT, NDT3-style and NoMAD-inspired's source model. Cells differ
  in seed (initialisation, step PRNG keys, batch draws) and data fraction (the training mask of every session,
  ``lstm_cells.fraction_mask``'s rule; SPINT's calibration trials are the kept episodes). The z-scored counts
  do not depend on the fraction, so they are one shared device array; each cell gathers its windows from it
  inside the jitted step through its own row indices (``[K, B]``: static shapes, one compilation), with its own
  targets (its own target scaling) and, for SPINT, its own calibration windows. Budget, batches, validation
  and early stopping are :func:`brainvla_jax.baselines.binned.train`'s, per cell.
- **Per cell** (one after another): NoMAD-inspired's alignment of each held-out session (an unsupervised
  training run per test session and cell) and all of CycleGAN+WF (the Wiener filter is closed-form; its GAN
  alignment is per held-out session), plus every cell's test decoding through the single-model
  ``predict_*`` functions (so decoding is the Table 1 row's, exactly).

The reference each group must equal, cell by cell: :func:`fit_sequential` (``train_ndt2`` / ``train_spint`` /
``train_ndt3`` / ``train_nomad`` with the same sessions, budget and seed; tests/test_sweep_binned.py).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from brainvla_jax.sweep import engine
from brainvla_jax.sweep.lstm_cells import fraction_mask

#: Variants whose source training is one vmapped program per group.
BATCHED = ("ndt2", "spint", "ndt3", "nomad")
#: Every binned variant of the sweep (CycleGAN+WF: per cell).
VARIANTS = BATCHED + ("cyclegan",)


# ------------------------------------------------------------------------------------------------------------
# data and budget (``stages.baselines.run_baselines`` / ``baselines.train_and_decode``'s rules)


def budget(name: str, cfg, seed: int = 0):
    """The TrainBudget ``baselines.train_and_decode`` gives ``name`` under ``cfg`` (``seed``: the cell's;
    train_and_decode's own runs use 0). tests/test_sweep_binned.py checks that the two agree."""
    from brainvla_jax.baselines import LEARNING_RATES
    from brainvla_jax.baselines.binned import TrainBudget

    spe = None if cfg.baseline_steps_per_epoch is None else min(50, cfg.baseline_steps_per_epoch)
    epochs = cfg.baseline_epochs if cfg.binned_baseline_epochs is None else cfg.binned_baseline_epochs
    return TrainBudget(max_epochs=epochs, patience=cfg.baseline_patience, steps_per_epoch=spe,
                       batch_size=64 if model_size(cfg) == "paper" else 32, lr=LEARNING_RATES.get(name, 1e-3),
                       seed=seed)


def model_size(cfg) -> str:
    return "paper" if cfg.encoder == "paper" else "tiny"


def model_config(name: str, cfg):
    from brainvla_jax.baselines import ndt2, ndt3, nomad, spint

    make = {"ndt2": ndt2.ndt2_config, "spint": spint.spint_config, "ndt3": ndt3.ndt3_config,
            "nomad": nomad.nomad_config}[name]
    return make(model_size(cfg))


@dataclasses.dataclass
class BinnedData:
    """A store's sessions as ``run_baselines`` hands them to ``train_and_decode``.

    train / val: session dicts (counts, velocity, mask, segments) of the training / validation split; test:
    {session: {"counts", "segments"}}; train_stats / test_stats: ``stages.baselines.norm_stats``."""

    train: list
    val: list
    test: dict
    names: list          # training session names (fraction subsets are drawn per session name)
    arrays: dict
    train_eps: dict
    starts: np.ndarray
    stops: np.ndarray
    train_stats: object
    test_stats: dict

    def train_sessions(self, fraction: float, subset_seed: int | None = None) -> list[dict]:
        """The training session dicts of one cell: the mask restricted to the episodes the fraction keeps
        (``data.samples.keep_episodes``), the calibration trials (segments) to those episodes."""
        from brainvla_jax.data.samples import keep_episodes

        out = []
        for s, a in zip(self.names, self.train):
            arr = self.arrays[s]
            if fraction >= 1:
                out.append(a)
                continue
            cand = arr["episodes"] if subset_seed is None else self.train_eps[s]
            kept = keep_episodes(cand, fraction, s, subset_seed)
            m = fraction_mask(arr, self.starts, self.stops, fraction, s, subset_seed, self.train_eps[s])
            out.append({**a, "mask": m, "segments": [(int(self.starts[k]), int(self.stops[k])) for k in kept]})
        return out


def binned_data(store, cfg) -> BinnedData:
    from brainvla_jax.stages import build
    from brainvla_jax.stages.baselines import norm_stats

    names = build.sessions_of(store, "train")
    vnames, tnames = build.sessions_of(store, "val"), build.sessions_of(store, "test")
    arrays = {s: build.session_arrays(store, s) for s in names + vnames + tnames}
    segs = build._episode_segments(store, arrays)
    d = lambda s: {**arrays[s], "segments": segs[s]}  # noqa: E731
    train_st, test_st = norm_stats(cfg, [arrays[s]["counts"] for s in names],
                                   {s: arrays[s]["counts"] for s in tnames})
    return BinnedData([d(s) for s in names], [d(s) for s in vnames],
                      {s: {"counts": arrays[s]["counts"], "segments": segs[s]} for s in tnames}, names, arrays,
                      {s: store.episode_ids("train", session=s) for s in names},
                      store.column("episodes", "start_bin"), store.column("episodes", "stop_bin"), train_st, test_st)


def _tuples(sessions):
    return [(a["counts"], a["velocity"], a["mask"]) for a in sessions]


def _trials(sessions):
    return [[tuple(ab) for ab in a.get("segments", [])] for a in sessions]


def _stats(name: str, data: BinnedData):
    """The training z-scoring of ``name`` (train_and_decode: NDT2/NDT3-style as baseline_norm says)."""
    return data.train_stats if name in ("ndt2", "ndt3") else None


def plan(name: str, data: BinnedData, cfg, cell) -> tuple:
    """What makes two cells of one variant one program beyond the config: the steps per epoch."""
    from brainvla_jax.baselines import binned

    b = budget(name, cfg)
    if name == "cyclegan":
        return ("per-cell", cell.id)
    if b.steps_per_epoch is not None:
        return (b.steps_per_epoch,)
    n = sum(int((a["mask"] & np.all(np.isfinite(a["velocity"]), axis=1)).sum())
            for a in data.train_sessions(cell.fraction, cell.subset_seed))
    return (binned.steps_per_epoch(b, n),)


# ------------------------------------------------------------------------------------------------------------
# one cell through the single-model trainer (the reference)


def fit_sequential(name: str, data: BinnedData, cfg, fraction: float, seed: int, subset_seed: int | None = None):
    """One cell through ``baselines.<name>.train_<name>`` -> (decoder, History)."""
    from brainvla_jax.baselines import ndt2, ndt3, nomad, spint

    tr, va, b, size = data.train_sessions(fraction, subset_seed), data.val, budget(name, cfg, seed), model_size(cfg)
    if name == "ndt2":
        return ndt2.train_ndt2(_tuples(tr), _tuples(va), size, b, stats=data.train_stats)
    if name == "ndt3":
        return ndt3.train_ndt3(_tuples(tr), _tuples(va), size, b, stats=data.train_stats)
    if name == "spint":
        return spint.train_spint(_tuples(tr), _tuples(va), size, b, train_anchors=_trials(tr),
                                 val_anchors=_trials(va))
    if name == "nomad":
        return nomad.train_nomad(_tuples(tr), _tuples(va), size, b)
    raise ValueError(f"fit_sequential trains {', '.join(BATCHED)}; got {name!r}.")


def decode(name: str, dec, data: BinnedData, cfg, seed: int) -> dict:
    """{test session: float32 [T, D]} of one trained decoder, as ``train_and_decode`` decodes (NoMAD: each
    test session aligned first, with the cell's seed)."""
    from brainvla_jax.baselines import ndt2, ndt3, nomad, spint

    test, st = data.test, data.test_stats or {}
    if name == "ndt2":
        return {s: ndt2.predict_ndt2(dec, a["counts"], stats=st.get(s)) for s, a in test.items()}
    if name == "ndt3":
        return {s: ndt3.predict_ndt3(dec, a["counts"], segments=a.get("segments") or None, stats=st.get(s))
                for s, a in test.items()}
    if name == "spint":
        return {s: spint.predict_spint(dec, a["counts"], anchors=[tuple(x) for x in a.get("segments", [])] or None)
                for s, a in test.items()}
    b = budget(name, cfg, seed)
    return {s: nomad.predict_nomad(nomad.align_nomad(dec, a["counts"], b)[0], a["counts"]) for s, a in test.items()}


def cyclegan_decode(data: BinnedData, cfg, cell) -> dict:
    """One CycleGAN+WF cell (per cell: closed-form Wiener filter, GAN alignment per held-out session)."""
    from brainvla_jax.baselines import cyclegan as m

    dec = m.fit_cyclegan_wf(_tuples(data.train_sessions(cell.fraction, cell.subset_seed)), model_size(cfg))
    b = budget("cyclegan", cfg, cell.seed)
    return {s: m.predict_cyclegan_wf(m.align_cyclegan(dec, a["counts"], b)[0], a["counts"])
            for s, a in data.test.items()}


# ------------------------------------------------------------------------------------------------------------
# K cells in one program


@dataclasses.dataclass
class _CellSetup:
    """One cell's prepared data and model, built exactly as its ``train_<name>`` builds them."""

    dtr: object          # binned.Binned of its training sessions
    dva: object
    y_mean: np.ndarray
    y_scale: np.float32
    model: object
    extra: object        # per-step host extras fn(rng) -> dict (SPINT's calibration windows) or None
    vcal: object = None  # SPINT: the validation sessions' fixed calibration windows [S, C, Wc, N]


def _setup(name: str, mcfg, tr_sessions, va_sessions, stats, seed: int) -> _CellSetup:
    from flax import nnx

    from brainvla_jax.baselines import binned, ndt2, ndt3, nomad, spint

    tr, va = binned.check_sessions(_tuples(tr_sessions), "train"), binned.check_sessions(_tuples(va_sessions), "val")
    y_mean, y_scale = binned.target_scaling(tr)
    W = mcfg.window_bins
    dtr = binned.prepare(tr, W, y_mean, y_scale, None if stats is None else [stats] * len(tr))
    dva = binned.prepare(va, W, y_mean, y_scale, None if stats is None else [stats] * len(va))
    N, D, rngs = dtr.z.shape[1], dtr.y.shape[1], nnx.Rngs(seed)
    extra, vcal = None, None
    if name == "ndt2":
        model = ndt2.NDT2(mcfg, N, D, len(tr), rngs)
    elif name == "ndt3":
        model = ndt3.NDT3(mcfg, N, D, rngs)
    elif name == "nomad":
        model = nomad.NoMAD(mcfg, N, D, rngs)
    else:  # spint: as train_spint, calibration trials drawn from the rng after the rows
        Wc, C = mcfg.calib_bins, mcfg.n_calib
        ztr = [binned.zscore(c) for c, _, _ in tr]
        cand = [np.asarray(t, int) if len(t) else np.arange(max(1, z.shape[0] - Wc + 1))
                for t, z in zip(_trials(tr_sessions), ztr)]

        def extra(rng, ztr=ztr, cand=cand):
            return {"calib": np.stack([spint.calibration_windows(z, a[rng.integers(0, len(a), C)], Wc)
                                       for z, a in zip(ztr, cand)])}

        model = spint.SPINT(mcfg, D, rngs)
        zva = [binned.zscore(c) for c, _, _ in va]
        vt = _trials(va_sessions)
        vcal = np.stack([spint.calibration_windows(z, spint.fixed_anchors(z.shape[0], C, Wc, vt[i]), Wc)
                         for i, z in enumerate(zva)])
    return _CellSetup(dtr, dva, y_mean, y_scale, model, extra, vcal)


def _draw(rows: np.ndarray, B: int, seed: int, step: int, extra) -> tuple[np.ndarray, dict]:
    """``binned.batch_source``'s draw of ``step`` as row indices (+ its extras): an RNG seeded by (seed, step)."""
    rng = np.random.default_rng([seed, int(step)])
    r = rng.choice(rows, B, replace=rows.size < B)
    return r.astype(np.int32), ({} if extra is None else extra(rng))


def _loss_and_filter(name: str):
    from flax import nnx

    from brainvla_jax.baselines import ndt2, ndt3, nomad, spint

    return {"ndt2": (ndt2.ndt2_loss, nnx.Param), "ndt3": (ndt3.ndt3_loss, nnx.Param),
            "spint": (spint.spint_loss, nnx.Param), "nomad": (nomad.source_loss, nomad.SOURCE_TRAINABLE)}[name]


def _predict_last(name: str):
    """The last-bin prediction its ``make_mse_eval`` scores (NDT3: streaming instead, see ``_stream_parts``).
    SPINT's is a closure inside ``train_spint`` (not importable), restated here; the equality test guards it."""
    from brainvla_jax.baselines import ndt2, nomad

    if name == "spint":
        return lambda m, b: m(b["z"], m.unit_embeddings(b["vcal"])[b["session"]])
    return {"ndt2": ndt2._apply_last, "nomad": nomad._apply_last}[name]


def _window_batch(W: int):
    def make_batch(shared, pc):
        idx = pc["rows"][:, None] + jnp.arange(1 - W, 1)[None, :]
        b = dict(z=shared["z"][idx], counts=shared["counts"][idx], y=pc["y"][idx],
                 ok=pc["ok"][idx].astype(jnp.float32), session=shared["session"][pc["rows"]])
        if "calib" in pc:
            b["calib"] = pc["calib"]
        return b

    return make_batch


def _mse_chunks(name: str, setups: list, bud, pad) -> tuple[list, int]:
    """``binned.make_mse_eval``'s fixed validation chunks: shared windows (+ SPINT's validation calibration
    windows), per-cell last-bin targets (each cell's own target scaling)."""
    from brainvla_jax.baselines import binned

    va = setups[0].dva
    rows = binned.eval_rows(va, bud.eval_rows)
    E = min(bud.eval_batch, rows.size)
    extra = {"vcal": setups[0].vcal} if name == "spint" else {}
    chunks = []
    for i in range(0, rows.size, E):
        r = np.resize(rows[i:i + E], E)
        wb = binned.window_batch(va, r)
        shared = {"z": wb["z"], "session": wb["session"], "n": np.int32(min(E, rows.size - i)), **extra}
        chunks.append((shared, {"y": np.stack(pad([s.dva.y[r] for s in setups]))}))
    return chunks, rows.size


def _stream_parts(setups: list, mcfg, seeds: list, pad) -> tuple[dict, dict]:
    """``ndt3.make_stream_eval``'s fixed validation segments of each cell (drawn from its seed)."""
    va, K = setups[0].dva, mcfg.val_segment
    cand = np.concatenate([np.arange(s, s + n - K + 1) for s, n in zip(va.starts, va.lengths) if n >= K])
    if cand.size == 0:
        raise ValueError(f"validation sessions are shorter than NDT3Config.val_segment ({K} bins); lower it.")
    ends, ys, oks = [], [], []
    for su, seed in zip(pad(setups), pad(seeds)):
        rng = np.random.default_rng([seed, 7])
        starts = np.sort(rng.choice(cand, min(mcfg.val_segments, cand.size), replace=False))
        idx = starts[:, None] + np.arange(K)
        ends.append(starts.astype(np.int32))
        ys.append(su.dva.y[idx])
        oks.append(su.dva.ok[idx].astype(np.float32))
    return {"z": va.z}, {"ends": np.stack(ends), "y": np.stack(ys), "ok": np.stack(oks)}


def _eval_fn(name: str, mcfg, D: int):
    from brainvla_jax.baselines import binned, ndt3

    if name == "ndt3":
        def stream_mse(state, shared, pc):
            pred = ndt3.stream(state.model(), shared["z"], pc["ends"], mcfg.val_segment, D)
            return binned.masked_mean(((pred - pc["y"]) ** 2).mean(-1), pc["ok"])

        return stream_mse
    predict_last = _predict_last(name)

    def sse(state, shared, pc):
        err = ((predict_last(state.model(), shared) - pc["y"]) ** 2).mean(-1)
        return jnp.sum(jnp.where(jnp.arange(err.shape[0]) < shared["n"], err, 0.0))

    return sse


def fit_group(name: str, data: BinnedData, cfg, cells: Sequence, mesh=None, progress: bool = False):
    """Train K cells of one binned variant (equal config but for fraction/seed, equal :func:`plan`) in one
    vmapped program, with :func:`binned.train`'s budget, batches, validation and early stopping per cell.

    Returns (stacked best TrainStates [Kp ...] (padding cells last), [_CellSetup per cell], the program).
    """
    # long: one program — stacked init, vmapped step and evaluation and per-cell early stopping share the
    # closure of the K cells' data; split, every piece would take the same arguments
    from brainvla_jax.baselines import binned
    from brainvla_jax.train.loop import make_train_step
    from brainvla_jax.train.state import TrainState, make_optimizer

    if name not in BATCHED:
        raise ValueError(f"fit_group trains {', '.join(BATCHED)} in one program; got {name!r}.")
    mcfg, stats = model_config(name, cfg), _stats(name, data)
    setups = [_setup(name, mcfg, data.train_sessions(c.fraction, c.subset_seed), data.val, stats, c.seed)
              for c in cells]
    d0 = setups[0].dtr
    for s in setups[1:]:  # the fraction changes masks and targets only: one shared z / counts array
        if not (np.array_equal(s.dtr.z, d0.z) and np.array_equal(s.dtr.session, d0.session)):
            raise ValueError("fit_group: the cells' z-scored inputs differ; cells of one group must share them.")
    bud = budget(name, cfg, cells[0].seed)
    spes = {binned.steps_per_epoch(bud, s.dtr.rows.size) for s in setups}
    if len(spes) != 1:
        raise ValueError("fit_group: the cells' steps per epoch differ; group them by binned_cells.plan.")
    spe = spes.pop()
    loss, trainable = _loss_and_filter(name)
    tx = make_optimizer(bud.lr, weight_decay=bud.weight_decay)  # as binned.train
    states = [TrainState.create(s.model, tx, c.seed, trainable=trainable) for s, c in zip(setups, cells)]
    D = d0.y.shape[1]
    prog = engine.CellProgram(make_train_step(loss), _window_batch(mcfg.window_bins), _eval_fn(name, mcfg, D), mesh)
    padded, K = engine.pad_cells(states, prog.n_devices)
    Kp = len(padded)
    pad = lambda xs: list(xs) + [xs[0]] * (Kp - len(xs))  # noqa: E731
    state = prog.put_cells(engine.stack(padded))
    best = jax.tree.map(jnp.copy, state)  # the step donates ``state``
    shared = prog.put_shared({"z": d0.z, "counts": d0.counts, "session": d0.session})
    ys = prog.put_cells(np.stack(pad([s.dtr.y for s in setups])))
    oks = prog.put_cells(np.stack(pad([s.dtr.ok for s in setups])))
    psetups, pseeds = pad(setups), pad([c.seed for c in cells])
    if name == "ndt3":
        vshared, vcell = _stream_parts(setups, mcfg, [c.seed for c in cells], pad)
        vshared, vcell = prog.put_shared(vshared), prog.put_cells(vcell)
    else:
        chunks, n_val = _mse_chunks(name, setups, bud, pad)
    stop = engine.EarlyStopping(Kp, bud.patience)
    active = np.array([True] * K + [False] * (Kp - K))
    bar = engine.progress_bar(bud.max_epochs, f"{name} x{K} cells", "epoch", progress)
    for epoch in range(bud.max_epochs):
        if not active.any():
            break
        bar.update(1)
        for j in range(spe):
            draws = [_draw(su.dtr.rows, bud.batch_size, sd, epoch * spe + j, su.extra)
                     for su, sd in zip(psetups, pseeds)]
            pc = {"rows": np.stack([r for r, _ in draws]), "y": ys, "ok": oks}
            if name == "spint":
                pc["calib"] = np.stack([e["calib"] for _, e in draws])
            state, _ = prog.step(state, shared, pc, active)
        if name == "ndt3":
            vals = [float(v) for v in np.asarray(jax.device_get(prog.evaluate(state, vshared, vcell)))]
        else:  # as make_mse_eval: float chunk sums accumulated on the host, divided by the rows
            tot = [0] * Kp
            for sh, pcv in chunks:
                v = np.asarray(jax.device_get(prog.evaluate(state, sh, pcv)))
                tot = [t + float(x) for t, x in zip(tot, v)]
            vals = [t / n_val for t in tot]
        better = stop.update(vals, (epoch + 1) * spe, active)
        best = prog.select(better, state, best)
        active = active & ~stop.stopped
        bar.set_postfix(active=int(active[:K].sum()))
    bar.close()
    final = prog.select(np.array([b is None for b in stop.best]), state, best)  # never improved: the final state
    return final, setups, prog


def decoders(name: str, cfg, states, setups: list, cells: Sequence) -> list:
    """The single-model decoder objects (``NDT2Decoder``, ...) of the first ``len(cells)`` stacked states."""
    from brainvla_jax.baselines import ndt2, ndt3, nomad, spint

    mcfg = model_config(name, cfg)
    out = []
    for i, (su, c) in enumerate(zip(setups, cells)):
        model = engine.unstack(states, i).model()
        if name == "nomad":  # as train_nomad: the latent bank of the trained source model
            bank, sigma2 = nomad._latent_bank(model, su.dtr, mcfg.bank_size, c.seed)
            out.append(nomad.NoMADDecoder(model, su.y_mean, su.y_scale, mcfg, bank, sigma2))
            continue
        kind = {"ndt2": ndt2.NDT2Decoder, "ndt3": ndt3.NDT3Decoder, "spint": spint.SPINTDecoder}[name]
        out.append(kind(model, su.y_mean, su.y_scale, mcfg))
    return out


def fit_decode_group(store, cfg, cells: Sequence, mesh=None, data: BinnedData | None = None,
                     progress: bool = False) -> list[dict]:
    """Train a group of binned cells (batched where :data:`BATCHED`, else one by one) and decode the test
    sessions: per cell {session: float32 [T, D]}."""
    name = cells[0].variant
    data = data or binned_data(store, cfg)
    if name == "cyclegan":
        return [cyclegan_decode(data, cfg, c) for c in cells]
    states, setups, _ = fit_group(name, data, cfg, cells, mesh=mesh, progress=progress)
    return [decode(name, dec, data, cfg, c.seed) for dec, c in zip(decoders(name, cfg, states, setups, cells), cells)]
