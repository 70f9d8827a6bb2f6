"""`brainvla export`: RLDS (TFDS layout) and LeRobotDataset v3.0 exports of the debug stores, read back and
compared step by step with the store itself (actions, proprio, chunks, instruction text, neural tokens, frames).

Readers: RLDS through TFDS's own parser and feature decoders (tensorflow-datasets without TensorFlow:
``builder_from_directory`` reads our dataset_info.json / features.json, ``ExampleParserNp`` and
``decode_example_np`` decode the records) and through our CRC-checked reader; LeRobot through pyarrow and pandas
(the parquet / pandas calls LeRobotDataset loads its files with; LeRobot itself needs torchvision and is not
installed here: docs/export.md). Under CI=true a missing reader library fails instead of skipping.
"""

from __future__ import annotations

import io
import json
import os

import numpy as np
import pytest

from brainvla_jax.data import instructions, rlds, windows
from brainvla_jax.data.episodes import EpisodeStore

M2_EPISODES = [40, 0, 20, 1]  # test, train, val, train: exported grouped by split (train 0, 1; val 20; test 40)
M2_ORDER = [0, 1, 20, 40]


def _need(module):
    try:
        return __import__(module, fromlist=["_"])
    except ImportError:
        if os.environ.get("CI") == "true":
            pytest.fail(f"{module} is not installed (scripts/setup.sh --test installs it)")
        pytest.skip(f"{module} not installed")


_RENDERERS = {}


def _renderer(store_path):
    """One FrameRenderer (one compiled program) per store for the exports and the truth frames of this module."""
    if store_path not in _RENDERERS:
        from brainvla_jax import datasets
        from brainvla_jax.config import get_pipeline
        from brainvla_jax.envs.sim import FrameRenderer

        with EpisodeStore(store_path) as s:
            _RENDERERS[store_path] = FrameRenderer(datasets.store_env(s, get_pipeline("debug-d2")), crop=False)
    return _RENDERERS[store_path]


@pytest.fixture(scope="module")
def exports(debug_stores, tmp_path_factory):
    from brainvla_jax.stages.export import export_store

    root = tmp_path_factory.mktemp("export")
    fr = _renderer(debug_stores["m2"])
    out = {"rlds": export_store(debug_stores["m2"], "rlds", root / "rlds", episodes=M2_EPISODES,
                                renderer=fr, progress=False),
           "rlds_h1": export_store(debug_stores["h1"], "rlds", root / "rlds_h1", episodes=[0], frames=False,
                                   progress=False)}
    if _has("pyarrow"):
        out["lerobot"] = export_store(debug_stores["m2"], "lerobot", root / "lerobot", episodes=M2_EPISODES,
                                      renderer=fr, progress=False)
    return out


def _has(module):
    try:
        __import__(module)
        return True
    except ImportError:
        return False


def _truth(store_path, k, L, frames_at=()):
    """What the export must hold for store episode ``k``, computed here from the store alone."""
    with EpisodeStore(store_path) as s:
        e = s.episode(k)
        sp = s.session_spikes(e["session"])
        a, T = int(e["start_bin"]), int(e["length"])
        tok = windows.tokenize_windows(sp.spike_times, sp.spike_units, s.n_units, sp.bin_end[a:a + T],
                                       min_len=L, buckets=(L,))
        strings = instructions.instructions(s.dataset)
        frames = {}
        if frames_at:  # rendered here from the store's states, padded to the export's batch of 64 (no recompile)
            from brainvla_jax.stages.export import RENDER_BATCH

            idx = np.array(list(frames_at) + [0] * (RENDER_BATCH - len(frames_at)))
            imgs = np.asarray(_renderer(store_path)(e["qpos"][idx], e["mocap_pos"][idx]))
            frames = dict(zip(frames_at, imgs))
        return dict(e=e, tok=tok, T=T, frames=frames,
                    text=[strings[i] if i >= 0 else "" for i in e["bin_instruction_id"]])


def _png(b):
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(b)).convert("RGB"))


def _check_steps(st, tr, image=None):
    """st: {field: per-step array stacked over steps} of one exported episode vs the store truth."""
    e, tok = tr["e"], tr["tok"]
    np.testing.assert_array_equal(st["action"], e["action"])
    np.testing.assert_array_equal(st["state"], e["pose"])
    np.testing.assert_array_equal(st["chunk"], e["chunk"])
    np.testing.assert_array_equal(st["chunk_mask"], e["chunk_mask"])
    np.testing.assert_array_equal(st["instruction_id"], e["bin_instruction_id"])
    assert list(st["text"]) == tr["text"]
    for f in ("unit", "time", "type", "mask"):
        np.testing.assert_array_equal(st[f], getattr(tok, f), err_msg=f"neural token {f}")
    for t, ref in tr["frames"].items():
        np.testing.assert_array_equal(image(t), ref, err_msg=f"frame {t}")


def _tfds_episodes(builder_dir, split):
    tfds = _need("tensorflow_datasets")
    from tensorflow_datasets.core import example_parser

    b = tfds.builder_from_directory(str(builder_dir))
    parser = example_parser.ExampleParserNp(b.info.features.get_serialized_info())
    n = b.info.splits[split].num_shards
    for i in range(n):
        for rec in rlds.read_records(builder_dir / f"{b.info.name}-{split}.tfrecord-{i:05d}-of-{n:05d}"):
            ep = b.info.features.decode_example_np(parser.parse_example(rec))
            yield [ep["steps"][t] for t in range(len(ep["steps"]))], ep["episode_metadata"]


def test_rlds_export_reads_back_through_tfds(exports, debug_stores):
    from pathlib import Path

    tfds = _need("tensorflow_datasets")
    d = Path(exports["rlds"]["out"])
    b = tfds.builder_from_directory(str(d))
    assert {s: b.info.splits[s].num_examples for s in b.info.splits} == {"train": 2, "val": 1, "test": 1}
    L = exports["rlds"]["token_length"]
    got = [ep for split in ("train", "val", "test") for ep in _tfds_episodes(d, split)]
    for k, (steps, meta) in zip(M2_ORDER, got):
        last = len(steps) - 1
        tr = _truth(debug_stores["m2"], k, L, frames_at=(0, last))
        assert int(meta["episode"]) == k and meta["session"].decode() == tr["e"]["session"]
        assert int(meta["trial"]) == int(tr["e"]["trial"])
        assert len(steps) == tr["T"]
        stack = {f: np.stack([s[f] for s in steps]) for f in ("action", "action_chunk", "action_chunk_mask",
                                                                "instruction_id")}
        obs = {f: np.stack([s["observation"]["neural"][f] for s in steps]) for f in ("unit", "time", "type", "mask")}
        _check_steps(dict(action=stack["action"], chunk=stack["action_chunk"], chunk_mask=stack["action_chunk_mask"],
                          instruction_id=stack["instruction_id"],
                          state=np.stack([s["observation"]["state"] for s in steps]),
                          text=[s["language_instruction"].decode() for s in steps], **obs),
                     tr, image=lambda t: steps[t]["observation"]["image"])
        assert [bool(s["is_first"]) for s in steps] == [t == 0 for t in range(tr["T"])]
        assert [bool(s["is_last"]) for s in steps] == [t == last for t in range(tr["T"])]


def test_rlds_export_own_reader_and_h1_instructions(exports, debug_stores):
    """Our reader (no TFDS): the H1 episode (no frames) with its per-segment instructions and the empty text
    of bins outside a supported task."""
    from pathlib import Path

    d = Path(exports["rlds_h1"]["out"])
    info = json.loads((d / "dataset_info.json").read_text())
    assert info["name"] == "brainvla_h1" and info["fileFormat"] == "tfrecord"
    feats = json.loads((d / "features.json").read_text())["content"]["features"]["steps"]
    assert "image" not in feats["sequence"]["feature"]["featuresDict"]["features"]["observation"][
        "featuresDict"]["features"]  # --no-frames
    (ep,) = list(rlds.read_episodes(d, "train"))
    L = exports["rlds_h1"]["token_length"]
    tr = _truth(debug_stores["h1"], 0, L)
    T, D = tr["T"], tr["e"]["action"].shape[1]
    assert "" in tr["text"] and len(set(tr["text"])) > 2  # the case this test is for
    _check_steps(dict(action=ep["steps/action"].reshape(T, D), state=ep["steps/observation/state"].reshape(T, D),
                      chunk=ep["steps/action_chunk"].reshape(T, -1, D),
                      chunk_mask=ep["steps/action_chunk_mask"].reshape(T, -1).astype(bool),
                      instruction_id=ep["steps/instruction_id"],
                      text=[t.decode() for t in ep["steps/language_instruction"]],
                      **{f: ep[f"steps/observation/neural/{f}"].reshape(T, L) for f in ("unit", "time", "type")},
                      mask=ep["steps/observation/neural/mask"].reshape(T, L).astype(bool)), tr)


def test_lerobot_export_reads_back(exports, debug_stores):
    from pathlib import Path

    pq = _need("pyarrow.parquet")
    import pandas as pd

    root = Path(exports["lerobot"]["out"])
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    data = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0)).to_pydict()
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert info["total_frames"] == len(data["index"]) and info["total_episodes"] == len(eps) == 4
    assert set(data) == set(info["features"])
    assert info["splits"] == {"train": "0:2", "val": "2:3", "test": "3:4"}
    np.testing.assert_array_equal(data["index"], np.arange(len(data["index"])))
    L = exports["lerobot"]["token_length"]
    for ep, k in zip(eps, M2_ORDER):
        a, b = ep["dataset_from_index"], ep["dataset_to_index"]
        rows = slice(a, b)
        assert ep["store_episode"] == k and set(data["episode_index"][rows]) == {ep["episode_index"]}
        np.testing.assert_array_equal(data["frame_index"][rows], np.arange(b - a))
        tr = _truth(debug_stores["m2"], k, L, frames_at=(0, b - a - 1))
        assert b - a == tr["T"] == ep["length"]
        col = {f: np.asarray(data[c][rows]) for f, c in (
            ("action", "action"), ("state", "observation.state"), ("chunk", "action_chunk"),
            ("chunk_mask", "action_chunk_mask"), ("instruction_id", "instruction_id"),
            ("unit", "observation.neural.unit"), ("time", "observation.neural.time"),
            ("type", "observation.neural.type"), ("mask", "observation.neural.mask"))}
        col["text"] = [tasks.index[i] for i in data["task_index"][rows]]
        _check_steps(col, tr, image=lambda t: _png(data["observation.image"][a + t]["bytes"]))
        assert ep["tasks"] == sorted(set(col["text"]), key=col["text"].index)
    for name, ft in info["features"].items():  # the schema info.json declares is what the parquet holds
        v = np.asarray(data[name][0]) if ft["dtype"] != "image" else _png(data[name][0]["bytes"])
        assert list(v.shape or (1,)) == ft["shape"], name
    stats = json.loads((root / "meta" / "stats.json").read_text())
    all_actions = np.asarray(data["action"])
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), rtol=1e-6)
    assert np.shape(stats["observation.image"]["mean"]) == (3, 1, 1)


def test_export_cli(debug_stores, tmp_path):
    from typer.testing import CliRunner

    from brainvla_jax.cli import app

    r = CliRunner().invoke(app, ["export", "--store", str(debug_stores["m2"]), "--format", "rlds", "--out",
                                 str(tmp_path / "x"), "--episodes", "2-3", "--no-frames"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output[r.output.rindex('{"format"'):])  # after the progress bar (stderr, mixed in here)
    assert res["episodes"] == 2 and not res["frames"]
    r = CliRunner().invoke(app, ["export", "--store", str(debug_stores["m2"]), "--format", "rlds", "--out",
                                 str(tmp_path / "x"), "--episodes", "2"])
    assert r.exit_code == 2 and "not an empty folder" in r.output
    r = CliRunner().invoke(app, ["export", "--store", str(debug_stores["m2"]), "--format", "lerobot", "--out",
                                 str(tmp_path / "y"), "--episodes", "999"])
    assert r.exit_code == 2 and "out of range" in r.output


def test_export_renders_at_the_presets_observation_size(debug_stores, tmp_path):
    """Without a renderer passed in, ``export_store`` builds its own from ``preset`` (`brainvla export --preset`):
    debug-d2 frames are 112² (the store's own default is the paper's 224²), equal to that preset's full-frame
    render."""
    _need("pyarrow")
    from pathlib import Path

    import pyarrow.parquet as pq

    from brainvla_jax import datasets
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.stages.export import RENDER_BATCH, export_store

    res = export_store(debug_stores["m2"], "lerobot", tmp_path / "x", episodes=[1], preset="debug-d2",
                       progress=False)
    root = Path(res["out"])
    info = json.loads((root / "meta" / "info.json").read_text())
    size = get_pipeline("debug-d2").obs_size
    with EpisodeStore(debug_stores["m2"]) as s:
        assert size != datasets.store_env(s, None).params.obs_size  # the test tells preset from default apart
        e = s.episode(1)
    assert info["features"]["observation.image"]["shape"][:2] == [size, size]
    data = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0)).to_pydict()
    idx = np.zeros(RENDER_BATCH, int)
    want = np.asarray(_renderer(debug_stores["m2"])(e["qpos"][idx], e["mocap_pos"][idx]))[0]
    got = _png(data["observation.image"][0]["bytes"])
    assert got.shape == (size, size, 3)
    np.testing.assert_array_equal(got, want)
