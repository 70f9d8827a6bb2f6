"""Stage: an episode store exported as an RLDS dataset (TFDS layout, what OpenVLA-OFT's fine-tuning reads) or a
LeRobotDataset (codebase v3.0): `brainvla export` (docs/export.md).

Per step (one 20 ms bin t of an episode): the frame rendered on demand from the stored GT state (the full
frame resized to the preset's observation size, as stage B sees it before OFT's random-crop augmentation;
``frames=False`` leaves it out), the proprio (the store's ``pose``: the state before action t), the action
a_t, the action chunk a_t..a_{t+7} with its mask (the store's ``chunk``; OFT's RLDS loader builds its own
chunks from the per-step actions), the instruction text (empty where the store has no supported task:
instruction id −1), and the neural tokens of the causal 1 s window ending at the bin's end — exactly what
``data.windows.tokenize_windows`` gives the encoder (START tokens, spikes, END tokens), padded to one length L
per export with a mask, so every step has the same shape.
"""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from brainvla_jax.data.episodes import EpisodeStore

Format = Literal["rlds", "lerobot"]
FPS = 50  # 20 ms bins
SPLIT_ORDER = ("train", "val", "test")
RENDER_BATCH = 64


def select_episodes(store: EpisodeStore, episodes: Sequence[int] | None) -> list[int]:
    """The exported episode indices, grouped by split (train, val, test: LeRobot's splits are ranges)."""
    n = len(store)
    ids = list(range(n)) if episodes is None else [int(k) for k in episodes]
    bad = [k for k in ids if not 0 <= k < n]
    if bad:
        raise ValueError(f"--episodes {bad[0]} is out of range: the store {store.path} has {n} episodes (0..{n - 1})")
    if not ids:
        raise ValueError("no episodes to export: give --episodes indices of the store, or leave it out for all")
    split = [s.decode() for s in store.column("episodes", "split")]
    rank = {s: i for i, s in enumerate(SPLIT_ORDER)}
    return sorted(dict.fromkeys(ids), key=lambda k: (rank.get(split[k], len(rank)), split[k], k))


def token_length(store: EpisodeStore, eps: Sequence[int]) -> int:
    """One padded token length for every step of the export: the busiest window's tokens, bucketed."""
    from brainvla_jax.data import windows

    sess = store.column("episodes", "session")
    start, stop = store.column("episodes", "start_bin"), store.column("episodes", "stop_bin")
    mx = 0
    for s in sorted({sess[k].decode() for k in eps}):
        sp = store.session_spikes(s)
        for k in eps:
            if sess[k].decode() == s:
                mx = max(mx, windows.max_window_spikes(sp.spike_times, sp.bin_end[int(start[k]):int(stop[k])]))
    return windows.bucket_length(mx + 2 * store.n_units)


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def episode_steps(store: EpisodeStore, k: int, L: int, renderer=None, strings=()) -> dict:
    """The per-step arrays of episode ``k`` (module docstring). Keys: image (uint8 [T, H, W, 3], if a
    renderer is given), state, action [T, D], chunk [T, 8, D], chunk_mask [T, 8], instruction_id [T],
    instruction (T strings), eval_mask [T], unit / time / type / token_mask [T, L], and the episode's
    session, trial, split, start_bin."""
    from brainvla_jax.data import windows
    from brainvla_jax.data.instructions import instruction_texts

    e = store.episode(k)
    T, a = int(e["length"]), int(e["start_bin"])
    sp = store.session_spikes(e["session"])
    tok = windows.tokenize_windows(sp.spike_times, sp.spike_units, store.n_units, sp.bin_end[a:a + T],
                                   min_len=L, buckets=(L,))
    ins = np.asarray(e["bin_instruction_id"], np.int64)
    out = dict(state=np.asarray(e["pose"], np.float32), action=np.asarray(e["action"], np.float32),
               chunk=np.asarray(e["chunk"], np.float32), chunk_mask=np.asarray(e["chunk_mask"], bool),
               instruction_id=ins, instruction=instruction_texts(strings, ins),
               eval_mask=np.asarray(e["eval_mask"], bool), unit=tok.unit, time=tok.time, type=tok.type,
               token_mask=tok.mask, session=e["session"], trial=int(e["trial"]), split=e["split"], start_bin=a)
    if renderer is not None:
        out["image"] = render_frames(renderer, e["qpos"], e["mocap_pos"])
    return out


def render_frames(renderer, qpos, mocap_pos, batch: int = RENDER_BATCH) -> np.ndarray:
    """Frames of T states in batches of ``batch`` (the last one padded), so the renderer compiles once."""
    T = len(qpos)
    out = []
    for i in range(0, T, batch):
        idx = np.minimum(np.arange(i, i + batch), T - 1)
        out.append(np.asarray(renderer(qpos[idx], mocap_pos[idx]))[: min(batch, T - i)])
    return np.concatenate(out).astype(np.uint8)


def _rlds_features(D: int, L: int, image_shape, chunk: int):
    from brainvla_jax.data.rlds import Feature as F

    obs = {"state": F("tensor", (D,), doc="proprio: the store's pose (state before the step's action)"),
           "neural": {"unit": F("tensor", (L,), "int32"), "time": F("tensor", (L,), "float32"),
                      "type": F("tensor", (L,), "int32"), "mask": F("tensor", (L,), "bool")}}
    if image_shape is not None:
        obs = {"image": F("image", tuple(image_shape), "uint8"), **obs}
    steps = {"observation": obs, "action": F("tensor", (D,)), "action_chunk": F("tensor", (chunk, D)),
             "action_chunk_mask": F("tensor", (chunk,), "bool"), "language_instruction": F("text", (), "string"),
             "instruction_id": F("tensor", (), "int32"), "eval_mask": F("tensor", (), "bool"),
             "is_first": F("tensor", (), "bool"), "is_last": F("tensor", (), "bool"),
             "is_terminal": F("tensor", (), "bool"), "reward": F("scalar", (), "float32"),
             "discount": F("scalar", (), "float32")}
    meta = {"session": F("text", (), "string"), "trial": F("tensor", (), "int32"),
            "episode": F("tensor", (), "int32"), "split": F("text", (), "string"),
            "dataset": F("text", (), "string"), "start_bin": F("tensor", (), "int32"),
            "file_path": F("text", (), "string")}
    return steps, meta


def _rlds_steps(s: dict) -> dict:
    T = len(s["action"])
    last = np.arange(T) == T - 1
    out = {"observation/state": s["state"], "observation/neural/unit": s["unit"],
           "observation/neural/time": s["time"], "observation/neural/type": s["type"],
           "observation/neural/mask": s["token_mask"], "action": s["action"], "action_chunk": s["chunk"],
           "action_chunk_mask": s["chunk_mask"], "language_instruction": s["instruction"],
           "instruction_id": s["instruction_id"], "eval_mask": s["eval_mask"], "is_first": np.arange(T) == 0,
           "is_last": last, "is_terminal": last, "reward": last.astype(np.float32),
           "discount": np.ones(T, np.float32)}
    if "image" in s:
        out["observation/image"] = [png_bytes(im) for im in s["image"]]
    return out


def _lerobot_features(D: int, L: int, image_shape, chunk: int, dim_labels) -> dict:
    f = {"observation.state": {"dtype": "float32", "shape": [D], "names": list(dim_labels)},
         "action": {"dtype": "float32", "shape": [D], "names": list(dim_labels)},
         "action_chunk": {"dtype": "float32", "shape": [chunk, D], "names": None},
         "action_chunk_mask": {"dtype": "bool", "shape": [chunk], "names": None},
         "observation.neural.unit": {"dtype": "int32", "shape": [L], "names": None},
         "observation.neural.time": {"dtype": "float32", "shape": [L], "names": None},
         "observation.neural.type": {"dtype": "int32", "shape": [L], "names": None},
         "observation.neural.mask": {"dtype": "bool", "shape": [L], "names": None},
         "instruction_id": {"dtype": "int32", "shape": [1], "names": None},
         "eval_mask": {"dtype": "bool", "shape": [1], "names": None},
         "next.done": {"dtype": "bool", "shape": [1], "names": None}}
    if image_shape is not None:
        f = {"observation.image": {"dtype": "image", "shape": list(image_shape),
                                   "names": ["height", "width", "channel"]}, **f}
    return f


def _lerobot_frames(s: dict) -> dict:
    T = len(s["action"])
    out = {"observation.state": s["state"], "action": s["action"], "action_chunk": s["chunk"],
           "action_chunk_mask": s["chunk_mask"], "observation.neural.unit": s["unit"],
           "observation.neural.time": s["time"], "observation.neural.type": s["type"],
           "observation.neural.mask": s["token_mask"], "instruction_id": s["instruction_id"],
           "eval_mask": s["eval_mask"], "next.done": np.arange(T) == T - 1}
    if "image" in s:
        out["observation.image"] = [png_bytes(im) for im in s["image"]]
    return out


class _ImageStats:
    """Per-channel min / max / mean / std of the exported frames in [0, 1] (LeRobot's stats shape [3, 1, 1]),
    exact, from per-channel histograms of the uint8 pixels."""

    def __init__(self):
        self.hist, self.n = np.zeros((3, 256), np.int64), 0

    def add(self, imgs: np.ndarray) -> None:
        x = np.asarray(imgs, np.uint8).reshape(-1, 3)
        for c in range(3):
            self.hist[c] += np.bincount(x[:, c], minlength=256)
        self.n += len(imgs)

    def as_json(self) -> dict:
        v = np.arange(256) / 255.0
        px = self.hist.sum(1)
        mean = self.hist @ v / px
        std = np.sqrt(np.maximum(self.hist @ (v * v) / px - mean * mean, 0.0))
        lo = np.array([v[np.nonzero(h)[0][0]] for h in self.hist])
        hi = np.array([v[np.nonzero(h)[0][-1]] for h in self.hist])
        return {nm: a.reshape(3, 1, 1).tolist() for nm, a in (("min", lo), ("max", hi), ("mean", mean),
                                                               ("std", std))} | {"count": [self.n]}


def _prepare_out(out: Path) -> Path:
    """The temporary sibling the export is written into (renamed to ``out`` at the end)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out} exists and is not an empty folder; give a new folder (or remove it)")
    tmp = out.parent / f".{out.name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)  # left by a killed export of the same --out (we hold its lock)
    tmp.mkdir(parents=True)
    return tmp


# long: one loop over episodes that feeds either writer; splitting it would only pass its locals around
def export_store(store_path, fmt: Format, out, episodes: Sequence[int] | None = None, frames: bool = True,
                 preset: str | None = None, name: str | None = None, progress: bool = True,
                 renderer=None) -> dict:
    """`brainvla export`: write the store's episodes as RLDS (``out/<name>/1.0.0/``, TFDS layout) or as a
    LeRobotDataset v3.0 (``out/meta``, ``out/data``). Returns a summary (paths, counts, token length).

    renderer: a ``FrameRenderer`` of this store's scene to reuse (its compiled program), instead of one built
    from ``preset``."""
    from tqdm import tqdm

    from brainvla_jax import datasets, outputs
    from brainvla_jax.data import instructions
    from brainvla_jax.envs.sim import FrameRenderer

    if fmt not in ("rlds", "lerobot"):
        raise ValueError(f"--format must be rlds or lerobot, got {fmt!r}")
    out = Path(out)
    store = EpisodeStore(store_path)
    spec = datasets.get_dataset(store.dataset)
    eps = select_episodes(store, episodes)
    L = token_length(store, eps)
    image_shape = None
    if not frames:
        renderer = None
    elif renderer is not None:
        e0 = store.episode(eps[0])
        image_shape = render_frames(renderer, e0["qpos"][:1], e0["mocap_pos"][:1]).shape[1:]
    else:
        cfg = None
        if preset is not None:
            from brainvla_jax.config import get_pipeline

            cfg = get_pipeline(preset)
        env = datasets.store_env(store, cfg)
        renderer = FrameRenderer(env, crop=False)  # the full frame, as stage B (OFT random-crops in training)
        image_shape = (env.params.obs_size, env.params.obs_size, 3)
    D, chunk = int(spec.action_dim), store.chunk
    strings = instructions.instructions(store.dataset)
    name = name or f"brainvla_{spec.key}"
    with outputs.exclusive(out, "dataset export"):
        tmp = _prepare_out(out)
        if fmt == "rlds":
            from brainvla_jax.data.rlds import RLDSWriter

            st, meta = _rlds_features(D, L, image_shape, chunk)
            writer = RLDSWriter(tmp, name, st, meta,
                                description=f"BrainVLA-JAX episodes of {spec.label} ({spec.key}) from {store.path.name}")
        else:
            from brainvla_jax.data.lerobot import LeRobotWriter

            writer = LeRobotWriter(tmp, _lerobot_features(D, L, image_shape, chunk, spec.dim_labels), FPS,
                                   robot_type=f"brainvla_{spec.scene}")
        img_stats, n_steps = _ImageStats(), 0
        for k in tqdm(eps, desc=f"export {fmt}", unit="episode", disable=not progress):
            s = episode_steps(store, k, L, renderer, strings)
            n_steps += len(s["action"])
            if fmt == "rlds":
                writer.add(s["split"], _rlds_steps(s), dict(
                    session=s["session"], trial=s["trial"], episode=k, split=s["split"], dataset=spec.key,
                    start_bin=s["start_bin"], file_path=str(store.path)))
            else:
                if "image" in s:
                    img_stats.add(s["image"])
                writer.add(_lerobot_frames(s), s["instruction"], s["split"],
                           extra=dict(session=s["session"], trial=s["trial"], store_episode=k))
        if fmt == "rlds":
            writer.close()
        else:
            writer.close(image_stats={"observation.image": img_stats.as_json()} if frames else None)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    store.close()
    root = out / name / "1.0.0" if fmt == "rlds" else out
    return dict(format=fmt, out=str(root), episodes=len(eps), steps=n_steps, token_length=L,
                frames=bool(frames), image_shape=list(image_shape) if image_shape else None)
