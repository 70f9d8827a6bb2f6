"""Our decoders as FALCON ``BCIDecoder`` s, scored by FALCON's own evaluator (falcon-challenge 1.0.2).

``falcon_challenge.evaluator`` imports torch, so these adapters live here, outside the JAX core; the
streaming logic of the JAX baselines is :mod:`brainvla_jax.streaming`. Every decoder:

- ``reset(dataset_tags)``: one stream per tag (FALCON batches *sessions* side by side, not trials);
- ``predict(counts [B, N]) -> [B, D]``: the velocity of the bin just served, causally;
- ``on_done``: a no-op (H1 and M2 are continual: FALCON never calls it there);
- ``save(dir)`` / ``from_pretrained(dir)``: a self-describing bundle (``decoder.json`` + weights + the
  normalisation statistics of the training sessions), so decoding new recordings needs no store or preset.

Where the two protocols differ (docs/falcon.md): FALCON's evaluator scores held-in minival locally; its
held-out evaluation data exist only on EvalAI, so ``--split held_out`` here streams our held-out *calib* files
(the paper's zero-shot test sessions) through the same ``FalconEvaluator.predict_files`` and metric code.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

#: the official FALCON package these adapters implement (pinned: its interface and metric code are the reference)
FALCON_PIN = "falcon-challenge==1.0.2"


def require_falcon_challenge() -> None:
    """Fail with the fix when the official ``falcon-challenge`` package is not installed (it is the product's
    FALCON interface, evaluator and metrics; ``bash scripts/setup.sh`` installs it, the ``falcon`` extra too)."""
    import importlib

    try:
        importlib.import_module("falcon_challenge")
    except ImportError as e:
        raise ModuleNotFoundError(
            "the FALCON decoders and `brainvla falcon-eval` need the official FALCON package, which is not "
            f"installed here: `pip install '{FALCON_PIN}'` (or `pip install -e '.[falcon]'`; "
            "`bash scripts/setup.sh` installs it).", name="falcon_challenge") from e


require_falcon_challenge()

from falcon_challenge.config import FalconConfig, FalconTask  # noqa: E402
from falcon_challenge.interface import BCIDecoder  # noqa: E402

from brainvla_jax import bundles, streaming  # noqa: E402

TASKS = {"h1": FalconTask.h1, "m2": FalconTask.m2}


def _task(dataset: str) -> FalconTask:
    if dataset not in TASKS:
        raise ValueError(f"dataset must be one of {sorted(TASKS)} (FALCON H1 / M2); got {dataset!r}.")
    return TASKS[dataset]


class StreamingDecoder(BCIDecoder):
    """A :class:`brainvla_jax.streaming.StreamDecoder` behind FALCON's interface."""

    stream_cls: type = streaming.StreamDecoder

    def __init__(self, stream: streaming.StreamDecoder, dataset: str, batch_size: int = 1):
        super().__init__(FalconConfig(task=_task(dataset)), batch_size)
        self.stream, self.dataset = stream, dataset
        self.stream.reset(batch_size)

    def reset(self, dataset_tags: Sequence[str] = ("",)):
        self.stream.reset(len(dataset_tags))

    def predict(self, neural_observations: np.ndarray) -> np.ndarray:
        return self.stream.step(neural_observations)

    def on_done(self, dones: np.ndarray):
        return None

    def save(self, d: str | Path) -> Path:
        d = self.stream.save(d)
        meta = bundles.read_meta(d)
        meta["dataset"] = self.dataset
        (Path(d) / "decoder.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        return Path(d)

    @classmethod
    def from_pretrained(cls, d: str | Path, batch_size: int = 1) -> "StreamingDecoder":
        meta = bundles.read_meta(d)
        want = cls.stream_cls.kind
        if want and meta.get("kind") != want:
            raise ValueError(f"{d}: a {meta.get('kind')!r} bundle, not {want!r}; load it with "
                             f"load_decoder({str(d)!r}).")
        return cls(streaming.load_stream(d), meta["dataset"], batch_size)


class WienerDecoder(StreamingDecoder):
    stream_cls = streaming.WienerStream


class LSTMDecoder(StreamingDecoder):
    stream_cls = streaming.LSTMStream


class POYODecoder(StreamingDecoder):
    stream_cls = streaming.POYOStream


DECODERS = {"wiener": WienerDecoder, "lstm": LSTMDecoder, "poyo": POYODecoder}


def load_decoder(d: str | Path, batch_size: int = 1) -> BCIDecoder:
    """Any bundle written by ``save(dir)``: the baselines' or BrainVLA's (``decoder.json`` names the kind)."""
    kind = bundles.read_meta(d).get("kind")
    if kind == "brainvla":
        from vla_bridge.falcon_brainvla import BrainVLADecoder

        return BrainVLADecoder.from_pretrained(d, batch_size=batch_size)
    if kind not in DECODERS:
        raise ValueError(f"{d}: unknown decoder kind {kind!r}; expected one of {sorted(DECODERS) + ['brainvla']}.")
    return DECODERS[kind].from_pretrained(d, batch_size)


# ----------------------------------------------------------------------------------------------- data


def session_dicts(paths: Sequence[str | Path]) -> list[dict]:
    """Our reader's recordings as ``{counts, velocity, mask, session}`` (mask = the file's eval_mask)."""
    from brainvla_jax.data import falcon

    out = []
    for p in paths:
        r = falcon.load_recording(p)
        out.append(dict(counts=r.counts, velocity=r.velocity, mask=r.eval_mask & np.all(np.isfinite(r.velocity), 1),
                        session=r.session_id))
    return out


def eval_files(data: str | Path, dataset: str, split: str) -> list[Path]:
    """The files scored for ``split``: ``held_in`` = FALCON's own minival discovery (``EVAL_DATA_PATH`` set
    to ``data``: ``<data>/<000954|h1>/*minival/*val*.nwb``); ``held_out`` = our held-out calib files."""
    from falcon_challenge.evaluator import FalconEvaluator

    from brainvla_jax.data import splits

    if split == "held_in":
        root = Path(data)
        if (root / "sub-HumanPitt-held-in-minival").is_dir() or (root / "sub-MonkeyN-held-in-minival").is_dir():
            root = root.parent  # a dandiset folder: FALCON looks for <root>/<dandiset>
        old = os.environ.get("EVAL_DATA_PATH")
        os.environ["EVAL_DATA_PATH"] = str(root)
        try:
            return list(FalconEvaluator.get_eval_handles(False, _task(dataset), phase="minival"))
        finally:
            if old is None:
                os.environ.pop("EVAL_DATA_PATH", None)
            else:
                os.environ["EVAL_DATA_PATH"] = old
    if split == "held_out":
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*sessions not found.*")  # synthetic trees hold a subset
            files = splits.discover(data, dataset).test
        if not files:
            raise ValueError(f"no held-out calib files of {dataset} under {data}.")
        return files
    raise ValueError(f"split must be 'held_in' or 'held_out'; got {split!r}.")


# ----------------------------------------------------------------------------------------------- scoring


def falcon_predict(decoder: BCIDecoder, files: Sequence[Path], dataset: str):
    """FALCON's ``predict_files`` (its loader, batching, reset and bin-by-bin ``predict`` calls):
    ``(preds, targets, masks, latency)`` keyed by FALCON's dataset hash, ``latency`` = compute / neural time."""
    from falcon_challenge.evaluator import FalconEvaluator

    ev = FalconEvaluator(eval_remote=False, split=dataset, dataloader_workers=0)
    preds, tgts, masks, compute, neural = ev.predict_files(decoder, [Path(f) for f in files])
    return dict(preds), dict(tgts), dict(masks), float(np.sum(compute) / max(np.sum(neural), 1e-12))


def _submission_order(dataset: str, keys: Sequence[str]) -> list[str]:
    """The order in which FALCON's ``evaluate`` concatenates the datasets (M2: grouped by date, sorted)."""
    if dataset != "m2":
        return list(keys)
    grouped: dict[str, list[str]] = {}
    for k in keys:
        grouped.setdefault(k.split("_")[1], []).append(k)
    return [k for g in grouped.values() for k in sorted(g)]


def falcon_metrics(preds: dict, tgts: dict, masks: dict, dataset: str) -> dict:
    """FALCON's regression metrics exactly as its ``evaluate`` computes them (its
    ``compute_metrics_regression``: one variance-weighted R² per day, ``reduce_key``), plus its R² of each
    day alone. ``order_consistent`` is False when FALCON's day bounds (sorted day keys as text) do not follow
    the order it concatenates the data in — then its pooled numbers mix days (a quirk of falcon-challenge
    1.0.2, e.g. H1 'S12' sorts before 'S6'); the per-day values are unaffected."""
    from falcon_challenge.evaluator import FalconEvaluator, reduce_key

    order = _submission_order(dataset, list(preds))
    dset_lens: dict[str, list[int]] = {}
    for k in order:
        dset_lens.setdefault(reduce_key(k), []).append(masks[k].shape[0])
    pred = np.concatenate([preds[k][: masks[k].shape[0]] for k in order])
    tgt = np.concatenate([tgts[k][masks[k]] for k in order])
    mask = np.concatenate([masks[k] for k in order])
    pooled = FalconEvaluator.compute_metrics_regression(pred, tgt, mask, dset_lens)
    per_day = {}
    for day in sorted(dset_lens):
        ks = [k for k in order if reduce_key(k) == day]
        per_day[day] = float(FalconEvaluator.compute_metrics_regression(
            np.concatenate([preds[k][: masks[k].shape[0]] for k in ks]), np.concatenate([tgts[k][masks[k]] for k in ks]),
            np.concatenate([masks[k] for k in ks]), {day: [masks[k].shape[0] for k in ks]})["R2 Mean"])
    days_in_data_order = list(dict.fromkeys(reduce_key(k) for k in order))
    return {"R2 Mean": float(pooled["R2 Mean"]), "R2 Std.": float(pooled["R2 Std."]), "per_day": per_day,
            "order_consistent": days_in_data_order == sorted(dset_lens)}


def our_metrics(preds: dict, tgts: dict, masks: dict, hash_to_session: dict) -> dict:
    """Our R² (``brainvla_jax.metrics``) of the same predictions: per recording day (:func:`falcon_r2`) and
    per session (:func:`session_r2`)."""
    from brainvla_jax import metrics

    keys = list(preds)
    yt, yp, mm, sid = [], [], [], []
    for k in keys:
        m = masks[k]
        yt.append(tgts[k][: m.shape[0]])
        yp.append(preds[k][: m.shape[0]])
        mm.append(m)
        sid.append(hash_to_session[k])
    day = metrics.falcon_r2(yt, yp, sid, mm)
    ses = metrics.session_r2(yt, yp, sid, mm)
    return {"R2 Mean": day["mean"], "R2 Std.": day["std"], "per_day": day["per_day"],
            "per_session": ses["per_session"], "session_mean": ses["mean"], "session_std": ses["std"]}


def evaluate(decoder: BCIDecoder, files: Sequence[Path], dataset: str) -> dict:
    """Stream ``files`` through FALCON's evaluator and score the predictions with FALCON's metric code and
    ours. Returns ``{"falcon": ..., "ours": ..., "normalized_latency", "files", "sessions"}``."""
    from brainvla_jax.data import splits

    preds, tgts, masks, latency = falcon_predict(decoder, files, dataset)
    cfg = FalconConfig(task=_task(dataset))
    h2s = {cfg.hash_dataset(Path(f).stem): splits.parse_name(f).session_id for f in files}
    return {"falcon": falcon_metrics(preds, tgts, masks, dataset), "ours": our_metrics(preds, tgts, masks, h2s),
            "normalized_latency": latency, "files": [str(f) for f in files], "sessions": h2s}


def format_report(res: dict, decoder: str, split: str) -> str:
    f, o = res["falcon"], res["ours"]
    lines = [f"falcon-eval {decoder} ({split}): {len(res['files'])} files",
             f"  FALCON evaluator  R2 Mean {f['R2 Mean']:.4f}  R2 Std. {f['R2 Std.']:.4f}  "
             f"Normalized Latency {res['normalized_latency']:.4f}",
             f"  ours (per day)    R2 Mean {o['R2 Mean']:.4f}  R2 Std. {o['R2 Std.']:.4f}"]
    if not f["order_consistent"]:
        lines.append("  note: FALCON's pooled R² assigns bins to days by text-sorted day keys, not in the order "
                     "it concatenates them; its per-day values below are exact")
    lines.append("  per day: FALCON | ours")
    ours_days = list(o["per_day"].values())
    for (day, r), r2 in zip(sorted(f["per_day"].items(), key=lambda kv: _natural(kv[0])), ours_days):
        lines.append(f"    {day:>10s}  {r:.4f} | {r2:.4f}")
    lines.append("  per session (ours): " + ", ".join(f"{s} {r:.4f}" for s, r in o["per_session"].items()))
    return "\n".join(lines)


def _natural(s: str):
    import re

    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.findall(r"\d+|\D+", s)]


# ----------------------------------------------------------------------------------------------- CLI


def falcon_eval(decoder: str, data: str | Path, split: str, dataset: str = "h1", preset: str = "debug",
                bundle: str | Path | None = None, save: str | Path | None = None, batch_size: int = 1,
                progress: bool = False) -> dict:
    """`brainvla falcon-eval`: load a decoder bundle (``bundle``) or train the baseline on the held-in calib
    sessions of ``data`` (``preset`` budgets), optionally save its bundle, and score ``split``."""
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data import splits

    if decoder not in (*DECODERS, "brainvla"):
        raise ValueError(f"--decoder must be one of {sorted(DECODERS) + ['brainvla']}; got {decoder!r}.")
    if bundle is not None:
        dec = load_decoder(bundle, batch_size)
        kind = bundles.read_meta(bundle).get("kind")
        if kind != decoder:
            raise ValueError(f"--bundle {bundle} holds a {kind!r} decoder, not {decoder!r}.")
        dataset = dec.dataset
    elif decoder == "brainvla":
        raise ValueError("--decoder brainvla needs --bundle DIR (write one with BrainVLADecoder.save, e.g. "
                         "BrainVLADecoder.from_runs(store, policy_dir, encoder_dir).save(DIR)).")
    else:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*sessions not found.*")
            sp = splits.discover(data, dataset)
        if not sp.train:
            raise ValueError(f"no held-in calib training files of {dataset} under {data}.")
        # FALCON's streaming decoders keep its protocol: pooled training z-scores (streaming reads no baseline_norm)
        # and raw spike tokens — the CPU presets' spike-rate normalisation is not implemented there (ours)
        cfg = dataclasses.replace(get_pipeline(preset), spike_norm_s=0.0)
        stream = streaming.fit_stream(decoder, session_dicts(sp.train), session_dicts(sp.val), cfg, progress=progress)
        dec = DECODERS[decoder](stream, dataset, batch_size)
    if save is not None:
        dec.save(save)
    return evaluate(dec, eval_files(data, dataset, split), dataset)
