"""The episode store: layout, lazy reads, GT replay contents, clear errors on corrupted stores."""

import json

import h5py
import numpy as np
import pytest

from brainvla_jax.data import episodes as E
from brainvla_jax.data import instructions as instr
from brainvla_jax.data.episodes import EpisodeStore
from brainvla_jax.stages import build


def test_action_chunks_pad_and_mask():
    a = np.arange(10, dtype=np.float32).reshape(5, 2)
    c, m = E.action_chunks(a, chunk=8)
    assert c.shape == (5, 8, 2) and m.shape == (5, 8)
    np.testing.assert_array_equal(c[0, :5], a)
    assert m[0].sum() == 5 and m[4].sum() == 1
    assert (c[~m] == 0).all()


@pytest.mark.parametrize("ds", ["h1", "m2"])
def test_store_contents(debug_stores, ds):
    with EpisodeStore(debug_stores[ds]) as s:
        assert s.dataset == ds and s.chunk == 8
        assert s.n_units == (176 if ds == "h1" else 96)
        for split in ("train", "val", "test"):
            assert len(s.episode_ids(split)) > 0
        stats = s.stats
        D = 7 if ds == "h1" else 2
        assert len(stats["action"]["q01"]) == D and stats["num_trajectories"] == len(s.episode_ids("train"))
        e = s.episode(0)
        n = int(e["length"])
        assert e["action"].shape == (n, D) and e["pose"].shape == (n, D) and e["chunk"].shape == (n, 8, D)
        # pose is the running sum of the actions from the initial pose (the GT replay)
        np.testing.assert_allclose(e["pose"][1:], e["pose"][:1] + np.cumsum(e["action"][:-1], 0), atol=1e-5)
        np.testing.assert_allclose(e["pose"][0], e["init_pose"])
        # chunks are the next 8 actions
        np.testing.assert_array_equal(e["chunk"][0, :min(8, n)], e["action"][:8])
        # instructions are valid ids of the dataset's table
        ids = e["bin_instruction_id"]
        assert ((ids == -1) | ((ids >= 0) & (ids < len(instr.instructions(ds))))).all()
        if ds == "h1":
            tasks = [sg["task"] for sg in e["segments"] if sg["task"]]
            assert tasks == list(instr.TASKS)
            for sg in e["segments"]:
                if sg["task"]:
                    assert (ids[sg["start"]:sg["stop"]] == sg["instruction_id"]).all()
        # training rows carry an instruction and eval_mask
        rows = s.training_rows("train")
        b = s.bins(rows[:50], ["instruction_id", "eval_mask"])
        assert (b["instruction_id"] >= 0).all() and b["eval_mask"].all()


def test_statistics_file_beside_store(tmp_path, debug_stores):
    from brainvla_jax.data import normalize

    p = debug_stores["m2"].with_name("dataset_statistics.json")
    raw = json.loads(p.read_text())
    assert set(raw) == {"brainvla_h1", "brainvla_m2"}  # the H1 store beside it keeps its entry (merged)
    stats = normalize.load_statistics(p, "brainvla_m2", action_dim=2, proprio_dim=2)
    with EpisodeStore(debug_stores["m2"]) as s:
        np.testing.assert_allclose(stats["action"]["q99"], s.stats["action"]["q99"])


def _copy(src, dst):
    dst.write_bytes(src.read_bytes())
    return dst


def test_corrupted_and_mismatched_stores_fail_clearly(tmp_path, debug_stores):
    src = debug_stores["m2"]
    with pytest.raises(ValueError, match="does not exist"):
        EpisodeStore(tmp_path / "missing.h5")
    bad = tmp_path / "garbage.h5"
    bad.write_bytes(b"not an hdf5 file")
    with pytest.raises(ValueError, match="not a readable HDF5"):
        EpisodeStore(bad)
    p = _copy(src, tmp_path / "v.h5")
    with h5py.File(p, "r+") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(ValueError, match=f"schema_version.*expected {E.SCHEMA_VERSION}, found 99"):
        EpisodeStore(p)
    p = _copy(src, tmp_path / "g.h5")
    with h5py.File(p, "r+") as f:
        del f["segments"]
    with pytest.raises(ValueError, match="'segments'.*expected a group"):
        EpisodeStore(p)
    p = _copy(src, tmp_path / "l.h5")
    with h5py.File(p, "r+") as f:
        a = f["bins/action"][:]
        del f["bins/action"]
        f["bins/action"] = a[:-3]
    with pytest.raises(ValueError, match="bins/action.*rows"):
        EpisodeStore(p)
    p = _copy(src, tmp_path / "s.h5")
    with h5py.File(p, "r+") as f:
        name = sorted(f["sessions"].keys())[0]
        del f["sessions"][name]
    with pytest.raises(ValueError, match="sessions/"):
        EpisodeStore(p)
    with EpisodeStore(src) as s:
        with pytest.raises(ValueError, match="out of range"):
            s.episode(10_000)


def test_build_requires_training_sessions(tmp_path):
    with pytest.raises(ValueError, match="no training recordings"):
        build.build_from_recordings({"train": [], "test": []}, tmp_path / "x.h5", dataset="h1")
    with pytest.raises(ValueError, match="'h1' or 'm2'"):
        build.build_from_recordings({"train": [object()]}, tmp_path / "x.h5", dataset="h3")


@pytest.mark.parametrize("in_memory", [True, False])
def test_bins_gathers_the_stored_values_in_any_order_from_memory_or_file(debug_stores, monkeypatch, in_memory):
    """``EpisodeStore.bins`` returns each row's stored values in the order asked (unsorted, repeated rows),
    whether the column is kept in memory after its first read (small columns) or read per call (above
    ``MEM_COLUMN_BYTES``); kept columns are not read from the file again."""
    from brainvla_jax.data import episode_store

    if not in_memory:
        monkeypatch.setattr(episode_store, "MEM_COLUMN_BYTES", 0)
    names = ("pose", "chunk", "instruction_id", "eval_mask")
    with h5py.File(debug_stores["m2"], "r") as f:
        whole = {n: f["bins"][n][()] for n in names}
    rows = np.random.default_rng(0).integers(0, len(whole["pose"]), 300)  # unsorted, with repeats
    with EpisodeStore(debug_stores["m2"]) as s:
        reads = []
        real = s._read
        monkeypatch.setattr(s, "_read", lambda name, sel=(): reads.append(name) or real(name, sel))
        for _ in range(3):
            b = s.bins(rows, names)
            for n in names:
                np.testing.assert_array_equal(b[n], whole[n][rows], err_msg=n)
                assert b[n].dtype == whole[n].dtype
        assert s.bins(rows[:0], names)["chunk"].shape == (0, *whole["chunk"].shape[1:])
    per_name = {n: reads.count(f"bins/{n}") for n in names}
    assert set(per_name.values()) == ({1} if in_memory else {4}), per_name


def test_build_warns_with_the_share_of_movement_the_action_bounds_clip(tmp_path, debug_stores, monkeypatch):
    """`brainvla build` reports, per action dimension, how much of the training split's summed |velocity| the
    q01/q99 bounds clip away (the tiny D1's ty / tz lose about half: docs/method.md). With the limit at 0 every
    moving dimension is named, with the store's own numbers."""
    import re
    import warnings

    from brainvla_jax import datasets
    from brainvla_jax.data import normalize
    from brainvla_jax.stages import build

    monkeypatch.setattr(normalize, "CLIP_WARN_FRACTION", 0.0)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        out = build.build_store(debug_stores["data"], "h1", tmp_path / "h1.h5", progress=False)
    msgs = [str(w.message) for w in rec if "action bounds clip away" in str(w.message)]
    assert len(msgs) == 1, [str(w.message) for w in rec]
    with EpisodeStore(out) as s:
        a = np.concatenate([s.episode(int(k))["action"] for k in s.episode_ids("train")])
        frac = normalize.clipped_movement(a, s.stats["action"])
    named = dict(re.findall(r"(\w+) (\d+) %", msgs[0].split("(limit")[0]))
    want = {n: f"{100 * f:.0f}" for n, f in zip(datasets.H1.dim_labels, frac) if f > 0}
    assert named == want and len(want) >= 4
