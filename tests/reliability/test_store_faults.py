"""Episode stores: damaged or inconsistent stores are refused on open (or on the read that hits the damage),
naming the store, the field and the fix; writes are atomic, exclusive and never replace a foreign file."""

import errno
import json
import shutil

import h5py
import numpy as np
import pytest

from brainvla_jax import outputs
from brainvla_jax.data import episodes as E
from brainvla_jax.data.episodes import EpisodeStore

from .conftest import assert_user_error, invoke, leftovers, popen_py, snapshot


def test_intact_store_opens(store_copy):
    with EpisodeStore(store_copy) as s:
        assert s.dataset == "m2" and len(s) > 0 and len(s.content_id) == 64


def _flip_byte_in_chunk(path, name):
    with h5py.File(path, "r") as f:
        info = f[name].id.get_chunk_info(0)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        b = fh.read(1)
        fh.seek(-1, 1)
        fh.write(bytes([b[0] ^ 0x10]))


@pytest.mark.parametrize("name", ["episodes/init_pose", "episodes/offset", "bins/action", "bins/chunk"])
def test_flipped_bit_is_caught_by_the_checksum(store_copy, name):
    """Uncompressed (episodes/*) and gzip (bins/*) datasets: a flipped bit never reads back as data."""
    _flip_byte_in_chunk(store_copy, name)
    with pytest.raises(ValueError, match=f"{store_copy}.*{name}.*corrupt.*brainvla build"):
        with EpisodeStore(store_copy) as s:
            s.column(*name.split("/"))


def test_flipped_bit_in_spikes_names_store_and_dataset(store_copy):
    with EpisodeStore(store_copy) as s:
        sess = s.sessions[0]
    _flip_byte_in_chunk(store_copy, f"sessions/{sess}/spike_times")
    with EpisodeStore(store_copy) as s:
        with pytest.raises(ValueError, match=f"sessions/{sess}/spike_times.*corrupt"):
            s.session_spikes(sess)


def _replace(f, name, data, **kw):
    del f[name]
    f.create_dataset(name, data=data, **kw)


MUTATIONS = {
    "action_5_columns": (lambda f: _replace(f, "bins/action", np.zeros((f["bins/action"].shape[0], 5), np.float32)),
                         "bins/action.*shape"),
    "dataset_attr_changed": (lambda f: f.attrs.__setitem__("dataset", "h1"), "attributes changed"),
    "chunk_attr_changed": (lambda f: f.attrs.__setitem__("chunk", 4), "attributes changed"),
    "n_units_attr_changed": (lambda f: f.attrs.__setitem__("n_units", 3), "attributes changed"),
    "nan_action": (lambda f: f["bins/action"].__setitem__((5, 0), np.nan), "bins/action.*finite"),
    "inf_pose": (lambda f: f["bins/pose"].__setitem__((7, 1), np.inf), "bins/pose.*finite"),
    "nan_qpos": (lambda f: f["bins/qpos"].__setitem__((0, 0), np.nan), "bins/qpos.*finite"),
    "no_checksum": (lambda f: _replace(f, "bins/eval_mask", f["bins/eval_mask"][:]), "bins/eval_mask.*fletcher32"),
    "segment_out_of_range": (lambda f: f["bins/segment"].__setitem__(0, 10 ** 6), "bins/segment"),
    "goal_wrong_shape": (lambda f: _replace(f, "episodes/goal", np.zeros((f["episodes/goal"].shape[0], 3), np.float32),
                                            fletcher32=True), "episodes/goal.*shape"),
    "no_content_hash": (lambda f: f.attrs.__delitem__("content_sha256"), "content_sha256"),
    "old_schema": (lambda f: f.attrs.__setitem__("schema_version", 1), "schema_version.*expected 2, found 1"),
    "bad_layout": (lambda f: f["episodes/offset"].__setitem__(1, 0), "episodes/offset"),
    "missing_session": (lambda f: f["sessions"].__delitem__(sorted(f["sessions"])[0]), "sessions/"),
}


@pytest.mark.parametrize("case", sorted(MUTATIONS))
def test_inconsistent_store_is_refused_on_open(store_copy, case):
    mutate, pattern = MUTATIONS[case]
    with h5py.File(store_copy, "r+") as f:
        mutate(f)
    with pytest.raises(ValueError, match=pattern) as ei:
        EpisodeStore(store_copy)
    assert str(store_copy) in str(ei.value) and "brainvla build" in str(ei.value)


def test_spike_units_beyond_n_units_fail_on_read(store_copy):
    with EpisodeStore(store_copy) as s:
        sess, n = s.sessions[0], s.n_units
    with h5py.File(store_copy, "r+") as f:
        f[f"sessions/{sess}/spike_units"][0] = n + 5
    with EpisodeStore(store_copy) as s:
        with pytest.raises(ValueError, match="spike_units.*unit ids in"):
            s.session_spikes(sess)


@pytest.mark.parametrize("damage", ["truncated", "empty", "directory"])
def test_unreadable_store_files(store_copy, tmp_path, damage):
    if damage == "truncated":
        data = store_copy.read_bytes()
        store_copy.write_bytes(data[: len(data) // 2])
        target = store_copy
    elif damage == "empty":
        store_copy.write_bytes(b"")
        target = store_copy
    else:
        target = tmp_path / "adir"
        target.mkdir()
    r = invoke("render", "--store", target, "--out", tmp_path / "x.gif")
    assert_user_error(r, str(target))


def test_missing_store_is_a_clean_cli_error(tmp_path):
    r = invoke("baselines", "--store", tmp_path / "nope.h5", "--preset", "debug-d2", "--out", tmp_path / "b")
    assert_user_error(r, "does not exist", "brainvla build")


# ---- writing ------------------------------------------------------------------------------------------------

def test_write_store_round_trip_and_no_leftovers(tmp_path, payload):
    p = E.write_store(tmp_path / "s.h5", **payload)
    with EpisodeStore(p) as s:
        assert len(s) == 4 and s.dataset == "m2"
        np.testing.assert_array_equal(s.episode(1)["action"], payload["episodes"][1]["action"])
    assert leftovers(tmp_path) == []


def test_identical_content_has_identical_identity(tmp_path, payload):
    a, b = E.write_store(tmp_path / "a.h5", **payload), E.write_store(tmp_path / "b.h5", **payload)
    with EpisodeStore(a) as sa, EpisodeStore(b) as sb:
        assert sa.content_id == sb.content_id
    eps = [dict(e) for e in payload["episodes"]]
    eps[0] = dict(eps[0], action=eps[0]["action"] + 1e-3)
    c = E.write_store(tmp_path / "c.h5", **{**payload, "episodes": eps})
    with EpisodeStore(c) as sc, EpisodeStore(a) as sa:
        assert sc.content_id != sa.content_id


def test_build_refuses_to_replace_a_foreign_file(tmp_path, debug_stores):
    precious = tmp_path / "precious.txt"
    precious.write_text("my thesis")
    r = invoke("build", "--data", debug_stores["data"], "--dataset", "m2", "--out", precious)
    assert_user_error(r, "not an episode store", "--force")
    assert precious.read_text() == "my thesis" and leftovers(tmp_path) == []


def test_force_replaces_a_foreign_file(tmp_path, payload):
    precious = tmp_path / "precious.h5"
    precious.write_text("junk")
    with pytest.raises(ValueError, match="not an episode store"):
        E.write_store(precious, **payload)
    E.write_store(precious, force=True, **payload)
    assert E.is_episode_store(precious)


def test_rebuilding_a_store_in_place_is_allowed(tmp_path, payload):
    p = E.write_store(tmp_path / "s.h5", **payload)
    E.write_store(p, **{**payload, "episodes": payload["episodes"][:2]})
    with EpisodeStore(p) as s:
        assert len(s) == 2


def test_build_out_is_a_directory(tmp_path, debug_stores):
    r = invoke("build", "--data", debug_stores["data"], "--dataset", "m2", "--out", tmp_path)
    assert_user_error(r, "is a directory")


def test_build_data_missing(tmp_path):
    r = invoke("build", "--data", tmp_path / "nowhere", "--dataset", "m2", "--out", tmp_path / "s.h5")
    assert_user_error(r, "not a folder")


def test_build_unknown_dataset_lists_choices(tmp_path, debug_stores):
    r = invoke("build", "--data", debug_stores["data"], "--dataset", "h3", "--out", tmp_path / "s.h5")
    assert r.exit_code == 2 and "h1" in r.output and "m2" in r.output


def test_disk_full_during_store_write_keeps_the_old_store(tmp_path, payload, monkeypatch):
    p = E.write_store(tmp_path / "s.h5", **payload)
    before = snapshot(tmp_path)
    real = open

    class Full:
        def __init__(self, path, mode="r", *a, **k):
            self.f = real(path, mode, *a, **k)

        def write(self, b):
            self.f.write(b[: len(b) // 3])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *e):
            self.f.close()

    monkeypatch.setattr(outputs, "open", Full, raising=False)
    with pytest.raises(ValueError, match="no space left.*left intact"):
        E.write_store(p, **{**payload, "episodes": payload["episodes"][:1]})
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []
    with EpisodeStore(p) as s:
        assert len(s) == 4


def test_too_little_free_space_fails_before_writing(tmp_path, payload, monkeypatch):
    import collections

    monkeypatch.setattr(E.shutil, "disk_usage", lambda p: collections.namedtuple("U", "total used free")(1, 1, 10))
    with pytest.raises(ValueError, match="MB are free"):
        E.write_store(tmp_path / "s.h5", **payload)
    assert list(tmp_path.iterdir()) == []


def test_concurrent_build_fails_at_once_and_the_store_stays_valid(tmp_path, payload, debug_stores):
    target = tmp_path / "m2.h5"
    E.write_store(target, **payload)
    before = snapshot(target)
    holder = popen_py(f"from brainvla_jax import outputs; import time\n"
                      f"with outputs.exclusive({str(target)!r}):\n    print('held', flush=True); time.sleep(60)")
    try:
        assert holder.stdout.readline().strip() == "held"
        r = invoke("build", "--data", debug_stores["data"], "--dataset", "m2", "--out", target)
        assert_user_error(r, "another process is writing")
    finally:
        holder.kill()
        holder.wait()
    assert snapshot(target) == before
    EpisodeStore(target).close()


def test_two_store_writers_at_once_publish_one_valid_store(tmp_path, debug_stores):
    target = tmp_path / "race.h5"
    code = ("import warnings; warnings.simplefilter('ignore')\n"
            "from brainvla_jax.data import episodes as E\n"
            "from brainvla_jax.data.episodes import EpisodeStore\n"
            f"src = EpisodeStore({str(debug_stores['m2'])!r})\n"
            "kw = dict(dataset='m2', n_units=src.n_units, stats=src.stats, pose_map=src.pose_map, sessions=[], episodes=[])\n"
            "ok = 0\n"
            "for i in range(15):\n"
            "    try:\n"
            f"        E.write_store({str(target)!r}, **kw); ok += 1\n"
            "    except ValueError as e:\n"
            "        assert 'another process' in str(e), e\n"
            "print(ok)\n")
    procs = [popen_py(code) for _ in range(2)]
    outs = [p.communicate(timeout=180) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert sum(int(o[0].strip()) for o in outs) >= 1
    EpisodeStore(target).close()
    assert leftovers(tmp_path) == []


def test_sibling_statistics_are_merged_not_replaced(debug_stores):
    """The session fixture builds H1 then M2 into one folder: both entries survive."""
    p = debug_stores["m2"].with_name("dataset_statistics.json")
    assert set(json.loads(p.read_text())) == {"brainvla_h1", "brainvla_m2"}


def test_foreign_statistics_file_is_refused_before_the_build(tmp_path, debug_stores):
    (tmp_path / "dataset_statistics.json").write_text("my notes")
    r = invoke("build", "--data", debug_stores["data"], "--dataset", "m2", "--out", tmp_path / "m2.h5")
    assert_user_error(r, "dataset_statistics.json", "not valid JSON")
    assert (tmp_path / "dataset_statistics.json").read_text() == "my notes" and not (tmp_path / "m2.h5").exists()
