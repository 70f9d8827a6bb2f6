"""NWB input checks (issue #12 item 4): each malformed field is a ValueError naming the file, the field, what was
expected, what was found and the fix; the file itself is never changed; a bad file fails `build` with exit 2 and
leaves an earlier store as it was."""

import shutil
import warnings

import h5py
import numpy as np
import pytest
from test_falcon import H1_NAME, M2_NAME, write_h1, write_m2

from brainvla_jax.data.falcon import BIN, load_recording

from .conftest import assert_user_error, invoke, snapshot


def _set(path, key, data, **kw):
    """Replace dataset ``key`` of an NWB file by ``data`` (keeping its attributes)."""
    with h5py.File(path, "r+") as f:
        attrs = dict(f[key].attrs)
        del f[key]
        f.create_dataset(key, data=data, **kw)
        for k, v in attrs.items():
            f[key].attrs[k] = v
    return path


def _fails(path, *needles):
    """load_recording raises a ValueError holding the file name and every needle; the file is unchanged."""
    before = snapshot(path)
    with pytest.raises(ValueError) as ei:
        load_recording(path)
    msg = str(ei.value)
    assert msg.startswith(path.name + ": "), msg
    for n in needles:
        assert n in msg, (n, msg)
    assert snapshot(path) == before
    return msg


def test_all_spikes_outside_the_recording_is_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, spikes=[[5.0, 5.01], [7.0]])
    _fails(p, "units/spike_times", "all 3 spikes outside", "one clock")


def test_some_spikes_outside_are_counted_and_warned(tmp_path):
    p = write_h1(tmp_path / H1_NAME, spikes=[[0.005, 0.01, 5.0], [0.03]])
    with pytest.warns(UserWarning, match=r"1 of 4 spikes \(25.0%\) lie outside"):
        r = load_recording(p)
    assert r.n_spikes_outside == 1 and r.counts.sum() == 3


def test_a_valid_file_loads_without_a_warning(tmp_path):
    p = write_h1(tmp_path / H1_NAME, spikes=[[0.005, 0.05], [0.1]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = load_recording(p)
    assert r.n_spikes_outside == 0 and r.counts.sum() == 3


def test_inverted_epoch_is_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, epochs=[(0.0, 0.06, "Reach"), (0.1, 0.08, "Grasp")])
    _fails(p, "intervals/epochs/stop_time", "stop_time >= start_time", "epoch 1: start 0.1000 > stop 0.0800", "Swap")


def test_overlapping_epochs_are_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, epochs=[(0.0, 0.1, "Reach"), (0.06, 0.16, "Grasp")])
    _fails(p, "'intervals/epochs'", "non-overlapping epochs", "epoch 0 [0.0000, 0.1000) overlaps epoch 1")


def test_touching_epochs_are_fine(tmp_path):
    p = write_h1(tmp_path / H1_NAME, epochs=[(0.0, 0.1, "Reach"), (0.1, 0.16, "Grasp")])
    assert [s.task for s in load_recording(p).segments] == ["Reach", "Grasp"]


def test_nan_epoch_time_is_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, epochs=[(0.0, 0.06, "Reach"), (0.1, 0.14, "Grasp")])
    _set(p, "intervals/epochs/start_time", np.array([0.0, np.nan]))
    _fails(p, "intervals/epochs/start_time", "finite values", "1 NaN")


def test_inconsistent_epoch_tags_index_is_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, epochs=[(0.0, 0.06, "Reach"), (0.1, 0.14, "Grasp")])
    _set(p, "intervals/epochs/tags_index", np.array([1, 5], np.uint8))
    _fails(p, "intervals/epochs/tags_index", "ending at 2", "re-export")


def test_m2_inverted_trial_is_an_error(tmp_path):
    p = write_m2(tmp_path / M2_NAME)
    _set(p, "intervals/trials/stop_time", np.array([0.119, 0.05]))
    _fails(p, "intervals/trials/stop_time", "trial 1: start 0.1190 > stop 0.0500")


def test_m2_overlapping_trials_are_an_error(tmp_path):
    p = write_m2(tmp_path / M2_NAME)
    _set(p, "intervals/trials/stop_time", np.array([0.159, 0.219]))  # trial 0 runs into trial 1 (starts 0.119)
    _fails(p, "'intervals/trials'", "non-overlapping trials", "trial 0 [0.0190, 0.1590) overlaps trial 1")


def test_m2_nan_target_is_an_error(tmp_path):
    p = write_m2(tmp_path / M2_NAME)
    _set(p, "intervals/trials/tgt_loc", np.array([[0.5, np.nan], [0.7, 0.3]], np.float32))
    _fails(p, "intervals/trials/tgt_loc", "finite values", "NaN")


def test_duplicate_unit_ids_are_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, spikes=[[0.005], [0.01], [0.03]])
    _set(p, "units/id", np.array([0, 1, 1]))
    _fails(p, "units/id", "unique unit ids", "1 duplicate(s): id 1", "remove the duplicate rows")


def test_complex_positions_are_an_error_not_truncated(tmp_path):
    p = write_h1(tmp_path / H1_NAME)
    _set(p, "acquisition/OpenLoopKinematics/data", np.zeros((10, 7)) + 1j)
    _fails(p, "acquisition/OpenLoopKinematics/data", "complex numbers", "complex128", "real part")


def test_string_spike_times_are_an_error_naming_the_field(tmp_path):
    p = write_h1(tmp_path / H1_NAME)
    _set(p, "units/spike_times", np.array([b"0.005"]))
    msg = _fails(p, "units/spike_times", "byte strings", "numbers (float64/int), not text")
    assert "could not convert" not in msg


def test_object_string_trialnum_is_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME)
    _set(p, "acquisition/TrialNum/data", ["1"] * 10, dtype=h5py.string_dtype())
    _fails(p, "acquisition/TrialNum/data", "objects", "int/float")


def test_float_spike_index_is_an_error_not_truncated(tmp_path):
    p = write_h1(tmp_path / H1_NAME)
    _set(p, "units/spike_times_index", np.array([0.7, 1.0]))
    _fails(p, "units/spike_times_index", "integer", "float64")


def test_nan_eval_mask_is_an_error_not_true(tmp_path):
    p = write_h1(tmp_path / H1_NAME)
    _set(p, "acquisition/eval_mask/data", np.r_[np.ones(9), np.nan])
    _fails(p, "acquisition/eval_mask/data", "boolean mask", "1 other value(s)", "bin 9")


def test_m2_string_timestamps_are_an_error(tmp_path):
    p = write_m2(tmp_path / M2_NAME)
    _set(p, "acquisition/finger_vel/index/timestamps", np.array([b"%f" % (0.019 + k * BIN) for k in range(10)]))
    _fails(p, "acquisition/finger_vel/index/timestamps", "byte strings")


def test_nan_starting_time_is_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME)
    _set(p, "acquisition/OpenLoopKinematics/starting_time", np.nan)
    _fails(p, "acquisition/OpenLoopKinematics/starting_time", "finite start time", "nan")


def test_build_on_a_bad_nwb_exits_2_and_keeps_the_earlier_store(debug_stores, tmp_path):
    """The issue's case through the CLI: all spikes of one session off the clock used to build rc 0 with zero
    spikes; now `build` names the file and field, exits 2 and the store written before is untouched."""
    data = tmp_path / "data"
    shutil.copytree(debug_stores["data"] / "000953", data / "000953")
    bad = sorted((data / "000953").rglob("*held-in-calib*.nwb"))[0]
    with h5py.File(bad, "r+") as f:
        f["units/spike_times"][...] = f["units/spike_times"][()] + 1e4
    store = tmp_path / "m2.h5"
    shutil.copyfile(debug_stores["m2"], store)
    before = snapshot(tmp_path / "m2.h5")
    r = invoke("build", "--data", data, "--dataset", "m2", "--out", store)
    assert_user_error(r, bad.name, "units/spike_times", "spikes outside")
    assert snapshot(store) == before
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith((".tmp", ".lock"))]


def test_h1_without_any_trial_is_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, trial_num=np.zeros(10))
    _fails(p, "acquisition/TrialNum", "at least one trial", "values [0.0]", "1-indexed")


def test_h1_epochs_all_outside_the_trials_are_an_error(tmp_path):
    p = write_h1(tmp_path / H1_NAME, epochs=[(50.0, 50.1, "Reach"), (50.1, 50.2, "Grasp")])
    _fails(p, "'intervals/epochs'", "2 epoch(s), none starting inside a trial", "one clock")


def test_m2_empty_trials_table_is_an_error(tmp_path):
    p = write_m2(tmp_path / M2_NAME)
    for col, shape in (("start_time", (0,)), ("stop_time", (0,)), ("tgt_loc", (0, 2)), ("id", (0,))):
        _set(p, f"intervals/trials/{col}", np.zeros(shape))
    _fails(p, "'intervals/trials'", "at least one trial", "an empty trials table")
