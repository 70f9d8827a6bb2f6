"""Stage A: the episode store. Building it from a FALCON tree (replaying every trial in the scene: this stage
composes ``data`` and ``envs``), reading sessions and episodes back out of it (binned arrays for the baselines,
the sessions of a split, an even subset of episodes). The env + renderer of a store's scene is
``datasets.store_env(store, cfg)`` (a typed ``envs.Env``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from brainvla_jax import datasets
from brainvla_jax.data import episodes
from brainvla_jax.data.episodes import EpisodeStore


def load_split_recordings(data: str | Path, dataset: str, progress: bool = True) -> dict[str, list]:
    """discover() + load_recording() for the paper's train / val / test split of ``dataset``."""
    from brainvla_jax.data import falcon, splits

    sp = splits.discover(data, dataset)
    out = {}
    for name in ("train", "val", "test"):
        paths = getattr(sp, name)
        out[name] = [falcon.load_recording(p) for p in paths]
    return out


def build_store(data: str | Path, dataset: str, out: str | Path, progress: bool = True, force: bool = False) -> Path:
    """`brainvla build`: FALCON tree -> episode store (+ dataset_statistics.json merged beside it)."""
    from brainvla_jax import outputs

    out = episodes.check_output_path(out, force)
    with outputs.exclusive(out, "episode store"):  # a concurrent build of the same store fails before reading
        recs = load_split_recordings(data, dataset, progress)
        return build_from_recordings(recs, out, dataset=dataset, progress=progress, force=force)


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

    out = episodes.check_output_path(out, force)
    stats_path = out.with_name("dataset_statistics.json")
    with outputs.exclusive(out, "episode store"), outputs.exclusive(stats_path, "dataset statistics"):
        if stats_path.exists():  # a foreign file there fails now, before the replay and before anything changes
            outputs.merge_json(stats_path, {}, "dataset statistics", force=force)
        return _build_locked(recordings_by_split, out, dataset=dataset, progress=progress, snap_tol=snap_tol,
                             force=force)


def _build_locked(recordings_by_split, out: Path, *, dataset, progress, snap_tol, force) -> Path:
    from brainvla_jax import envs  # the simulator is imported by the functions that replay (a light module import)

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

    sessions, eps = [], []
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
                eps.append(ep)
    _write_with_statistics(out, dataset=dataset, n_units=n_units, pose_map=(scale, offset), sessions=sessions,
                           eps=eps, force=force)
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
    from brainvla_jax.envs import d2_fingers, sim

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
    rep = sim.gt_replay(params, init, vel)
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


def _write_with_statistics(out: Path, *, dataset, n_units, pose_map, sessions, eps, force) -> None:
    """Normalisation statistics of the training episodes, then the store and its ``dataset_statistics.json``
    entry (under the statistics file's lock)."""
    from brainvla_jax import outputs
    from brainvla_jax.data import normalize

    tr = [e for e in eps if e["split"] == "train"]
    if not tr:
        raise ValueError("build: the training recordings produced no episodes (no trials with ≥ 2 bins and "
                         "finite kinematics)")
    actions = np.concatenate([e["action"] for e in tr])
    stats = normalize.compute_statistics(actions, np.concatenate([e["pose"] for e in tr]), num_trajectories=len(tr))
    name = f"brainvla_{dataset}"
    normalize.warn_clipped_movement(actions, stats, f"build {dataset}", names=datasets.get_dataset(dataset).dim_labels)
    normalize.validate_statistics(stats, name=name)
    stats_path = out.with_name("dataset_statistics.json")
    entry = json.loads(json.dumps(stats, default=lambda o: np.asarray(o).tolist()))
    with outputs.exclusive(stats_path, "dataset statistics"):
        episodes.write_store(out, dataset=dataset, n_units=n_units, stats=stats, pose_map=pose_map,
                             sessions=sessions, episodes=eps, force=force)
        outputs.merge_json(stats_path, {name: entry}, "dataset statistics", force=force)


def session_arrays(store: EpisodeStore, session: str) -> dict:
    """Binned counts [T, N] of a whole session, GT velocity [T, D] (NaN outside episodes) and the training
    mask (eval-mask bins inside episodes)."""
    from brainvla_jax.data import falcon

    sp = store.session_spikes(session)
    counts = falcon.bin_spikes(sp.spike_times, sp.spike_units, store.n_units, sp.bin_end)
    T = len(sp.bin_end)
    eps = store.episode_ids(session=session)
    D = store.episode(int(eps[0]))["action"].shape[1] if len(eps) else 1
    vel = np.full((T, D), np.nan, np.float32)
    mask = np.zeros(T, bool)
    for k in eps:
        e = store.episode(int(k))
        a, b = int(e["start_bin"]), int(e["stop_bin"])
        vel[a:b] = e["action"]
        mask[a:b] = e["eval_mask"]
    return dict(counts=counts, velocity=vel, mask=mask, episodes=eps)


def _episode_sessions(store: EpisodeStore, eps: np.ndarray) -> np.ndarray:
    col = store.column("episodes", "session")
    return np.array([col[int(k)].decode() for k in eps], dtype=object)


def sessions_of(store: EpisodeStore, split: str) -> list[str]:
    return sorted(set(_episode_sessions(store, store.episode_ids(split))))


def limit_episodes(store: EpisodeStore, eps: np.ndarray, max_n: int | None) -> np.ndarray:
    """At most ``max_n`` episodes, spread evenly over the sessions (keeps every session represented)."""
    if max_n is None or len(eps) <= max_n:
        return eps
    sess = _episode_sessions(store, eps)
    picks, names = [], sorted(set(sess))
    per = max(1, max_n // len(names))
    for s in names:
        picks.extend(eps[sess == s][:per])
    return np.array(sorted(picks[:max(max_n, len(names))]))


def _episode_segments(store: EpisodeStore, arrays: dict) -> dict[str, list[tuple[int, int]]]:
    """{session: [(start_bin, stop_bin)] of its episodes} (trial bounds: unlabelled structure)."""
    starts, stops = store.column("episodes", "start_bin"), store.column("episodes", "stop_bin")
    return {s: [(int(starts[k]), int(stops[k])) for k in a["episodes"]] for s, a in arrays.items()}
