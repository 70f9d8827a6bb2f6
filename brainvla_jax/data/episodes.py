"""Writing and building the episode store (`brainvla build`); the layout and the reader are
:mod:`brainvla_jax.data.episode_store` (:class:`EpisodeStore` is re-exported here, where callers import it).

One HDF5 file per dataset holds, per session, the spike data (for causal windows) and the 20 ms grid, and per
episode (D1: a trial with its task segments; D2: a trial) the ground-truth replay: env states (qpos, mocap),
proprio, actions, action chunks, instruction ids, segment bounds and tasks, eval mask, GT measurements for the
success criteria and the item/target placement. Frames are **rendered on demand** from the stored states
(batched on the accelerator); ``brainvla build --export-frames`` writes them out.

Writing (:func:`write_store`) is atomic and exclusive (:mod:`brainvla_jax.outputs`): the file is assembled in
memory, its size checked against the free space, written under a unique temporary name beside the target,
fsync-ed and renamed, under an advisory lock; a file at the target that is not an episode store is refused
unless ``force``. ``dataset_statistics.json`` beside the store is merged (other datasets' entries kept).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np

from brainvla_jax import datasets
from brainvla_jax.data.episode_store import (ACTION_DIM, CHUNK, SCHEMA_VERSION, EpisodeStore, attrs_digest,
                                             is_episode_store)


def action_chunks(actions: np.ndarray, chunk: int = CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Chunks of the next ``chunk`` actions for every bin of one episode.

    actions: [n, D] -> (chunks [n, chunk, D], mask [n, chunk]); steps past the episode end are zero and masked
    (ours: OFT pads the tail of an episode; masking keeps the L1 loss honest).

    >>> c, m = action_chunks(np.arange(3.0)[:, None], chunk=2)
    >>> c[:, :, 0].tolist(), m.tolist()
    ([[0.0, 1.0], [1.0, 2.0], [2.0, 0.0]], [[True, True], [True, True], [True, False]])
    """
    n, d = actions.shape
    idx = np.arange(n)[:, None] + np.arange(chunk)[None, :]
    mask = idx < n
    chunks = np.where(mask[..., None], actions[np.minimum(idx, n - 1)], 0.0).astype(np.float32)
    return chunks, mask


# ------------------------------------------------------------------------------------------------------------
# Writing

class _Writer:
    """Datasets with fletcher32 checksums (chunked; empty ones get a resizable 1-row chunk) and a running
    sha256 of everything written (the store's ``content_sha256``)."""

    COMP = dict(compression="gzip", compression_opts=4, shuffle=True)

    def __init__(self):
        self.h = hashlib.sha256()

    def __call__(self, group, name, data, compress=False):
        data = np.asarray(data)
        kw = dict(fletcher32=True, **(self.COMP if compress and data.size else {}))
        if data.size:
            kw["chunks"] = True
        elif 0 in data.shape[1:]:
            kw = {}  # nothing to checksum, and HDF5 cannot chunk a zero-width row
        else:
            kw.update(chunks=(1,) + data.shape[1:] if data.ndim else None, maxshape=(None,) + data.shape[1:])
        group.create_dataset(name, data=data, **kw)
        self.h.update(f"{group.name}/{name}:{data.dtype.str}:{data.shape}".encode())
        self.h.update(np.ascontiguousarray(data).tobytes())


def check_output_path(path: str | Path, force: bool = False) -> Path:
    """Refuse to replace something at ``path`` that is not an episode store (unless ``force``)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--out {path} is a directory; give the episode store file to write, e.g. {path}/episodes.h5")
    if path.exists() and not force and not is_episode_store(path):
        raise ValueError(f"--out {path} exists and is not an episode store; refusing to replace it. Pick another "
                         "path, or pass --force to replace it.")
    return path


def write_store(path: str | Path, *, dataset: str, n_units: int, stats: dict, pose_map: tuple[np.ndarray, np.ndarray],
                sessions: Sequence[dict], episodes: Sequence[dict], chunk: int = CHUNK, force: bool = False) -> Path:
    """Write a store atomically and exclusively (see the module docstring).

    sessions: dicts with session_id, path, split, day, spike_times, spike_units, bin_end.
    episodes: dicts with session, trial, start_bin, stop_bin, split, init_pose [D], item_pos [3], target_pos [3],
      goal [2], instruction_id, and per-bin arrays pose [n,D], action [n,D], instruction_id_bins [n],
      eval_mask [n], qpos [n,nq], mocap_pos [n,nm,3], meas {name: [n]}, segments list of dicts
      (start, stop, task or None, instruction_id).
    A file at ``path`` that is not an episode store is refused unless ``force``; the previous store stays intact
    on any failure (disk full, read-only, killed).
    """
    from brainvla_jax import outputs

    path = check_output_path(path, force)
    with outputs.exclusive(path, "episode store"):
        outputs.remove_temporaries(path.parent, path.name)
        image = _store_image(dataset=dataset, n_units=n_units, stats=stats, pose_map=pose_map, sessions=sessions,
                             episodes=episodes, chunk=chunk)
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        if free is not None and free < len(image):
            raise ValueError(f"could not write {path}: the store needs {len(image) / 1e6:.1f} MB but only "
                             f"{free / 1e6:.1f} MB are free on that device; free some space or pick another --out. "
                             "Any earlier store there is left intact.")
        outputs.write_bytes(path, image, "episode store", lock=False)
    return path


def _store_image(*, dataset, n_units, stats, pose_map, sessions, episodes, chunk) -> bytes:
    """The HDF5 file image of a store, assembled in memory (so an I/O error of the real write is a Python
    OSError, never a crash inside HDF5)."""
    lengths = np.array([len(e["action"]) for e in episodes], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if len(episodes) else np.zeros(0, np.int64)
    w = _Writer()
    D = ACTION_DIM.get(dataset, 1)
    f = h5py.File(f"mem-{os.getpid()}-{id(w)}.h5", "w", driver="core", backing_store=False, libver="latest")
    try:
        attrs = dict(schema_version=SCHEMA_VERSION, dataset=dataset, chunk=chunk, n_units=n_units,
                     pose_map_scale=np.asarray(pose_map[0], np.float64),
                     pose_map_offset=np.asarray(pose_map[1], np.float64), stats_json=json.dumps(stats))
        f.attrs.update(attrs)
        gs = f.create_group("sessions")
        for s in sessions:
            g = gs.create_group(s["session_id"])
            g.attrs.update(path=str(s["path"]), split=s["split"], day=s["day"])
            w(g, "spike_times", np.asarray(s["spike_times"], np.float64), compress=True)
            w(g, "spike_units", np.asarray(s["spike_units"], np.int32), compress=True)
            w(g, "bin_end", np.asarray(s["bin_end"], np.float64), compress=True)
        ge = f.create_group("episodes")
        cols = {
            "session": np.array([e["session"].encode() for e in episodes], dtype="S64"),
            "trial": np.array([e["trial"] for e in episodes], np.int32),
            "start_bin": np.array([e["start_bin"] for e in episodes], np.int64),
            "stop_bin": np.array([e["stop_bin"] for e in episodes], np.int64),
            "offset": offsets, "length": lengths,
            "split": np.array([e["split"].encode() for e in episodes], dtype="S16"),
            "init_pose": np.array([e["init_pose"] for e in episodes], np.float32).reshape(-1, D),
            "item_pos": np.array([e["item_pos"] for e in episodes], np.float32).reshape(-1, 3),
            "target_pos": np.array([e["target_pos"] for e in episodes], np.float32).reshape(-1, 3),
            "goal": np.array([e["goal"] for e in episodes], np.float32).reshape(-1, 2),
            "instruction_id": np.array([e["instruction_id"] for e in episodes], np.int32),
        }
        for k, v in cols.items():
            w(ge, k, v)
        gb = f.create_group("bins")
        empty = {"pose": (0, D), "action": (0, D), "qpos": (0, 0), "mocap_pos": (0, 0, 3)}
        cat = lambda key, dt: (np.concatenate([np.asarray(e[key], dt) for e in episodes]) if episodes
                               else np.zeros(empty.get(key, (0,)), dt))
        ch = [action_chunks(np.asarray(e["action"], np.float32), chunk) for e in episodes]
        seg_rows, seg_of_bin, r = [], [], 0
        for k, e in enumerate(episodes):
            sb = np.full(len(e["action"]), -1, np.int32)
            for s in e["segments"]:
                seg_rows.append((k, s["start"], s["stop"], (s["task"] or "").encode(), s["instruction_id"]))
                sb[s["start"]:s["stop"]] = r
                r += 1
            seg_of_bin.append(sb)
        bins = {
            "pose": cat("pose", np.float32), "action": cat("action", np.float32),
            "chunk": np.concatenate([c for c, _ in ch]) if ch else np.zeros((0, chunk, D), np.float32),
            "chunk_mask": np.concatenate([m for _, m in ch]) if ch else np.zeros((0, chunk), bool),
            "instruction_id": cat("instruction_id_bins", np.int32), "eval_mask": cat("eval_mask", bool),
            "segment": np.concatenate(seg_of_bin) if seg_of_bin else np.zeros(0, np.int32),
            "qpos": cat("qpos", np.float32), "mocap_pos": cat("mocap_pos", np.float32),
        }
        for name in (episodes[0]["meas"] if episodes else {}):
            bins[f"meas_{name}"] = np.concatenate([np.asarray(e["meas"][name], np.float32) for e in episodes])
        for k, v in bins.items():
            w(gb, k, v, compress=True)
        gseg = f.create_group("segments")
        seg_arr = list(zip(*seg_rows)) if seg_rows else [[], [], [], [], []]
        w(gseg, "episode", np.array(seg_arr[0], np.int32))
        w(gseg, "start", np.array(seg_arr[1], np.int32))
        w(gseg, "stop", np.array(seg_arr[2], np.int32))
        w(gseg, "task", np.array(seg_arr[3], dtype="S16"))
        w(gseg, "instruction_id", np.array(seg_arr[4], np.int32))
        digest = attrs_digest(f.attrs)
        w.h.update(digest.encode())
        f.attrs["attrs_sha256"] = digest
        f.attrs["content_sha256"] = w.h.hexdigest()
        f.flush()
        return f.id.get_file_image()
    finally:
        f.close()


# ------------------------------------------------------------------------------------------------------------
# Building a store from recordings (ground-truth replay in the env)

def _pow2(n: int) -> int:
    return 1 << max(0, int(np.ceil(np.log2(max(n, 1)))))


_REPLAY_CACHE: dict = {}


def _gt_replay_fn():
    """jit(params, init, actions [n, D]) -> (qpos [n, nq], mocap [n, nm, 3] before each action, meas after)."""
    if "fn" not in _REPLAY_CACHE:
        import jax

        from brainvla_jax import envs

        def run(params, init, actions):
            scene = envs.scene_of(params)  # static: one lookup per trace
            s0 = scene.reset(params, init)

            def body(s, a):
                s2 = scene.step(params, s, a)
                return s2, (s.qpos, s.mocap_pos, scene.measurements(params, s2))

            _, out = jax.lax.scan(body, s0, actions)
            return out

        _REPLAY_CACHE["fn"] = jax.jit(run)
    return _REPLAY_CACHE["fn"]


def gt_replay(params, init, actions: np.ndarray) -> dict:
    """Replay ground-truth per-bin actions [n, D] from ``init``; numpy results for the n bins.

    Returns qpos [n, nq] and mocap_pos [n, nm, 3] of the state *before* each bin's action (what a frame at
    that bin shows) and the measurements *after* it (what the success criteria read at that bin). The action
    sequence is zero-padded to a power of two so few lengths compile.
    """
    import jax.numpy as jnp

    n, d = actions.shape
    pad = np.zeros((_pow2(n), d), np.float32)
    pad[:n] = actions
    qpos, mocap, meas = _gt_replay_fn()(params, init, jnp.asarray(pad))
    return dict(qpos=np.asarray(qpos)[:n], mocap_pos=np.asarray(mocap)[:n],
                meas={k: np.asarray(v)[:n] for k, v in meas.items()})


def _segment_end(segs, task):
    ends = [s.stop for s in segs if s.task == task]
    return max(ends) if ends else None


def build_from_recordings(recordings_by_split: dict[str, list], out: str | Path, *, dataset: str,
                          progress: bool = True, snap_tol: float = 0.03, force: bool = False) -> Path:
    """Replay every trial of every recording and write the episode store + ``dataset_statistics.json``.

    recordings_by_split: {"train": [Recording...], "val": [...], "test": [...]}. The D1 pose map (recorded
    units → joint ranges) and the normalisation statistics are fitted on the training split only.

    D1 episodes are trials; the GT poses are the running sum of the recorded velocity from the trial's first
    recorded position (so replaying the GT actions reproduces them exactly). Item/target placement follows
    ``envs.d1_hand.placement_from_replay`` (ours): the item where the GT hand reference point is at the end
    of the Grasp segment (end of Reach if the trial has no Grasp), the target where the GT item is at the
    end of Carry (else Release; else the item position). D2 episodes are trials with x0 = the recorded
    position at the trial's first bin and goal = ``tgt_loc``.

    ``out`` is locked for the whole build (a concurrent build of the same store fails at once), a file there
    that is not an episode store is refused unless ``force``, and the ``brainvla_<dataset>`` entry of the
    sibling ``dataset_statistics.json`` is merged into it (other datasets' entries are kept).
    """
    from brainvla_jax import outputs

    out = check_output_path(out, force)
    stats_path = out.with_name("dataset_statistics.json")
    with outputs.exclusive(out, "episode store"), outputs.exclusive(stats_path, "dataset statistics"):
        if stats_path.exists():  # a foreign file there fails now, before the replay and before anything changes
            outputs.merge_json(stats_path, {}, "dataset statistics", force=force)
        return _build_locked(recordings_by_split, out, dataset=dataset, progress=progress, snap_tol=snap_tol,
                             force=force)


def _build_locked(recordings_by_split, out: Path, *, dataset, progress, snap_tol, force) -> Path:
    from brainvla_jax import envs

    if str(dataset).lower() not in datasets.DATASETS:
        raise ValueError(f"build: dataset must be 'h1' or 'm2', got {dataset!r}")
    spec = datasets.get_dataset(dataset)
    dataset = spec.key
    scene = envs.get_scene(spec.scene)
    train = recordings_by_split.get("train") or []
    if not train:
        raise ValueError("build: no training recordings; the pose map and normalisation statistics are "
                         "fitted on the training split (check the data folder and `discover`)")
    n_units = max(r.n_units for rs in recordings_by_split.values() for r in rs)
    params = _scene_params(scene, train)
    pose_map = params.pose_map
    scale, offset = np.asarray(pose_map.scale), np.asarray(pose_map.offset)

    sessions, episodes = [], []
    all_recs = [(split, r) for split in ("train", "val", "test") for r in recordings_by_split.get(split, [])]
    it = all_recs
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(all_recs, desc=f"build {dataset}", unit="session")
    for split, rec in it:
        sessions.append(dict(session_id=rec.session_id, path=rec.path, split=split, day=rec.day,
                             spike_times=rec.spike_times, spike_units=rec.spike_units, bin_end=rec.bin_end))
        for k in range(len(rec.trial_start)):
            ep = _trial_episode(rec, k, split, spec, params, snap_tol)
            if ep is not None:
                episodes.append(ep)
    _write_with_statistics(out, dataset=dataset, n_units=n_units, pose_map=(scale, offset), sessions=sessions,
                           episodes=episodes, force=force)
    return out


def _scene_params(scene, train):
    """The scene's env params; D1's pose map (recorded units -> joint ranges) fitted on the training split."""
    from brainvla_jax.envs import d1_hand

    if scene.fits_pose_map:
        return scene.make_params(pose_map=d1_hand.fit_pose_map(np.concatenate([r.position for r in train])))
    return scene.make_params()


def _trial_episode(rec, k: int, split: str, spec, params, snap_tol: float) -> dict | None:
    """Episode ``k`` of a recording (its GT replay and instructions), None for a trial the store skips (under 2
    bins, or no finite pose data: the paper skips trials without pose data)."""
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.envs import d2_fingers

    s, e = int(rec.trial_start[k]), int(rec.trial_stop[k])
    if e - s < 2:
        return None
    vel = np.asarray(rec.velocity[s:e], np.float32)
    if not np.all(np.isfinite(vel)) or not np.all(np.isfinite(rec.position[s])):
        return None  # the paper skips trials without pose data
    n = e - s
    pose0 = np.asarray(rec.position[s], np.float32)
    poses = (pose0[None] + np.concatenate([np.zeros((1, vel.shape[1]), np.float32),
                                           np.cumsum(vel, 0)[:-1]])).astype(np.float32)
    ins_bins = np.full(n, -1, np.int32)
    segs = []
    if spec.scored_by_segment:  # D1: trials with task segments, item/target placed from the replay
        item_pos, target_pos, init, segs = _d1_trial(rec, k, s, n, spec.key, params, poses, pose0, ins_bins,
                                                     snap_tol)
        goal = np.zeros(2, np.float32)  # store columns are shared by both datasets (one file schema);
        # the env init built above carries only the scene's own fields
        ep_iid = -1
    else:
        goal = np.asarray(rec.tgt_loc[k], np.float32)
        item_pos = target_pos = np.zeros(3, np.float32)
        init = d2_fingers.make_init(pose0, goal)
        try:
            ep_iid = instr.instruction_id(spec.key, instr.d2_instruction(pose0, goal))
        except ValueError:
            ep_iid = -1  # no displacement to describe (ours: scored, but not a training sample)
        ins_bins[:] = ep_iid
    rep = gt_replay(params, init, vel)
    meas = spec.store_meas(rep["meas"])
    return dict(session=rec.session_id, trial=k, start_bin=s, stop_bin=e, split=split,
                init_pose=pose0, item_pos=item_pos, target_pos=target_pos, goal=goal,
                instruction_id=ep_iid, pose=poses, action=vel, instruction_id_bins=ins_bins,
                eval_mask=np.asarray(rec.eval_mask[s:e], bool), qpos=rep["qpos"],
                mocap_pos=rep["mocap_pos"], meas=meas, segments=segs)


def _d1_trial(rec, k, s, n, dataset, params, poses, pose0, ins_bins, snap_tol):
    """A D1 trial's item/target placement (from the GT replay), env init and task segments; fills the per-bin
    instruction ids ``ins_bins`` in place. Returns (item_pos, target_pos, init, segments)."""
    from brainvla_jax.data import instructions as instr
    from brainvla_jax.envs import d1_hand

    tsegs = [sg for sg in rec.segments if sg.trial == k]
    ge = _segment_end(tsegs, "Grasp") or _segment_end(tsegs, "Reach") or n
    ce = _segment_end(tsegs, "Carry") or _segment_end(tsegs, "Release")
    grasp_end = min(max(ge - s, 0), n - 1)
    carry_end = min(max((ce if ce is not None else ge) - s, 0), n - 1)
    item_pos, target_pos = d1_hand.placement_from_replay(params, poses, grasp_end, carry_end, snap_tol)
    init = d1_hand.make_init(pose0, item_pos, target_pos)
    segs = []
    for sg in tsegs:
        a, b = max(sg.start - s, 0), min(sg.stop - s, n)
        if b <= a:
            continue
        iid = -1
        if sg.task is not None:
            text = instr.d1_instruction(sg.task, rec.position[sg.start:sg.stop])
            iid = instr.instruction_id(dataset, text)
            ins_bins[a:b] = iid
        segs.append(dict(start=a, stop=b, task=sg.task, instruction_id=iid))
    return item_pos, target_pos, init, segs


def _write_with_statistics(out: Path, *, dataset, n_units, pose_map, sessions, episodes, force) -> None:
    """Normalisation statistics of the training episodes, then the store and its ``dataset_statistics.json``
    entry (under the statistics file's lock)."""
    from brainvla_jax import outputs
    from brainvla_jax.data import normalize

    tr = [e for e in episodes if e["split"] == "train"]
    if not tr:
        raise ValueError("build: the training recordings produced no episodes (no trials with ≥ 2 bins and "
                         "finite kinematics)")
    stats = normalize.compute_statistics(np.concatenate([e["action"] for e in tr]),
                                         np.concatenate([e["pose"] for e in tr]), num_trajectories=len(tr))
    name = f"brainvla_{dataset}"
    normalize.validate_statistics(stats, name=name)
    stats_path = out.with_name("dataset_statistics.json")
    entry = json.loads(json.dumps(stats, default=lambda o: np.asarray(o).tolist()))
    with outputs.exclusive(stats_path, "dataset statistics"):
        write_store(out, dataset=dataset, n_units=n_units, stats=stats, pose_map=pose_map,
                    sessions=sessions, episodes=episodes, force=force)
        outputs.merge_json(stats_path, {name: entry}, "dataset statistics", force=force)


__all__ = ["CHUNK", "SCHEMA_VERSION", "EpisodeStore", "action_chunks", "build_from_recordings", "check_output_path",
           "gt_replay", "is_episode_store", "write_store"]
