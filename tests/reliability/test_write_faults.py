"""Writes that used to bypass brainvla_jax.outputs (issue #12 item 1, second pass): the synth NWB writer, reports,
tables, plots, videos, exported frames; run-directory locks that a killed run leaves behind; fsync of every file
of a directory output (stage B checkpoints) before its rename. Each failure keeps the earlier output."""

import errno
import json
import os
import signal

import numpy as np
import pytest

from brainvla_jax import evaluate, outputs
from brainvla_jax.train import rundir

from .conftest import leftovers, popen_py, run_py, snapshot
from .test_outputs_faults import _failing_open


def _enospc(*a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


# ----------------------------------------------------------------------------------------------- synth writer


@pytest.fixture(scope="module")
def session():
    from brainvla_jax.data import synthetic as S

    cfg = S.get_config("debug")
    split, sid = cfg.sessions("m2")[0]
    return S.simulate_session("m2", sid, split, cfg, seed=0)


def test_synth_nwb_disk_full_keeps_the_old_file_and_no_temporary(session, tmp_path, monkeypatch):
    from pynwb import NWBHDF5IO

    from brainvla_jax.data import synthetic
    from brainvla_jax.data.falcon import load_recording

    p = synthetic.write_session_nwb(tmp_path / "s.nwb", session)
    before = snapshot(p)
    real = NWBHDF5IO.write

    def half(self, *a, **k):  # the real writer gets going, then the disk fills
        real(self, *a, **k)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(NWBHDF5IO, "write", half)
    with pytest.raises(ValueError, match="no space left") as ei:
        synthetic.write_session_nwb(p, session)
    assert str(p) in str(ei.value) and "left intact" in str(ei.value)
    assert snapshot(p) == before and leftovers(tmp_path) == []
    assert load_recording(p, dataset="m2").n_units == len(session.spike_times)


def test_synth_ground_truth_failure_keeps_the_old_npz(session, tmp_path, monkeypatch):
    from brainvla_jax.data import synth_nwb

    nwb = tmp_path / "s.nwb"
    synth_nwb.write_groundtruth(nwb, session, save_rates=False)
    npz, js = synth_nwb.groundtruth_paths(nwb)
    before = snapshot(tmp_path)
    monkeypatch.setattr(np, "savez", _enospc)
    with pytest.raises(ValueError, match="no space left"):
        synth_nwb.write_groundtruth(nwb, session, save_rates=False)
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []
    assert set(np.load(npz).files) == set(session.params) and json.loads(js.read_text()) == json.loads(
        json.dumps(session.info))


# ----------------------------------------------------------------------------------------------- reports


def test_report_json_that_cannot_be_serialised_keeps_the_old_report(tmp_path):
    p = tmp_path / "rollout_full.json"
    evaluate.save_json({"r2": 0.5}, p)
    with pytest.raises(TypeError):
        evaluate.save_json({"r2": object()}, p)
    assert json.loads(p.read_text()) == {"r2": 0.5} and leftovers(tmp_path) == []


def test_report_json_disk_full_is_clean_and_keeps_the_old_report(tmp_path, monkeypatch):
    p = tmp_path / "baselines" / "wiener.json"
    evaluate.save_json({"r2": np.float32(0.25)}, p)
    monkeypatch.setattr(outputs, "open", _failing_open(errno.ENOSPC), raising=False)
    with pytest.raises(ValueError, match="no space left") as ei:
        evaluate.save_json({"r2": 0.9}, p)
    assert str(p) in str(ei.value)
    assert json.loads(p.read_text()) == {"r2": 0.25} and leftovers(p.parent) == []


def test_tables_disk_full_keep_both_old_tables(tmp_path, monkeypatch):
    row = dict(method="m", dataset="m2", r2_mean=0.5, r2_std=0.1, sr_mean=0.2, sr_std=0.0, sr_pooled=0.2,
               n_scored=3, n_sessions=1)
    md, cs = evaluate.write_table([row], tmp_path, "rollout")
    before = snapshot(tmp_path)
    monkeypatch.setattr(outputs, "open", _failing_open(errno.EROFS), raising=False)
    with pytest.raises(ValueError, match="read-only"):
        evaluate.write_table([dict(row, method="new")], tmp_path, "rollout")
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []
    assert "| m | m2 | 0.50±0.10 |" in md.read_text()


def test_plot_failure_mid_write_keeps_the_old_png(tmp_path):
    class Fig:  # savefig writes part of the image, then the disk fills
        def savefig(self, fname, format=None, **kw):
            with open(fname, "wb") as f:
                f.write(b"\x89PNG half")
            _enospc()

    p = tmp_path / "per_dimension_r2.png"
    p.write_bytes(b"old png")
    with pytest.raises(ValueError, match="no space left"):
        outputs.save_figure(Fig(), p, dpi=120)
    assert p.read_bytes() == b"old png" and leftovers(tmp_path) == []


def test_video_failure_mid_write_keeps_the_old_gif_and_no_temporaries(tmp_path, monkeypatch):
    import imageio.v2 as imageio

    frames = [np.zeros((8, 8, 3), np.uint8), np.full((8, 8, 3), 255, np.uint8)]
    gif = outputs.write_image(tmp_path / "rollout_s_trial0.gif", frames, "video", duration=0.16)
    before = snapshot(tmp_path)
    assert imageio.mimread(gif)[1].max() == 255

    def boom(uri, ims, **kw):
        open(uri, "wb").write(b"GIF89a half")
        raise RuntimeError("encoder crashed")

    monkeypatch.setattr(imageio, "mimsave", boom)
    with pytest.raises(RuntimeError, match="encoder crashed"):
        outputs.write_image(gif, frames, "video", duration=0.16)
    assert snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rollout_s_trial0.gif"]  # no temporary of any name


def test_export_frames_into_a_folder_being_exported_fails_at_once(debug_stores, tmp_path):
    from brainvla_jax import report

    out = tmp_path / "frames"
    (out / "s").mkdir(parents=True)
    (out / "s" / "bin_00000.png").write_bytes(b"earlier frame")
    before = snapshot(out)
    holder = popen_py(f"from brainvla_jax import outputs; import time\n"
                      f"with outputs.exclusive({str(out)!r}, 'frame export'):\n"
                      f"    print('held', flush=True); time.sleep(60)")
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ValueError, match="another process is writing the frame export"):
            report.export_frames(debug_stores["m2"], out, max_frames=1)
    finally:
        holder.kill()
        holder.wait()
    assert snapshot(out) == before


# ----------------------------------------------------------------------------------------------- run locks


def test_a_killed_training_run_leaves_no_lock_file(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    w = popen_py(f"from brainvla_jax.train import rundir; import time\n"  # a training run, killed mid-run
                 f"rundir.prepare_run_dir({str(d)!r}, rundir.fingerprint('test', seed=0), resume=False)\n"
                 f"print('held', flush=True); time.sleep(60)")
    assert w.stdout.readline().strip() == "held", w.stderr.read()
    r = run_py(f"from brainvla_jax import outputs\noutputs.hold_dir({str(d)!r})")
    assert r.returncode != 0 and "another process is writing the run directory" in r.stderr
    w.send_signal(signal.SIGKILL)
    w.wait()
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt", "record.json", "run.json"]  # nothing hidden left behind (record.json: the run record)
    r = run_py(f"from brainvla_jax import outputs\noutputs.hold_dir({str(d)!r}); print('ok')")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_stale_run_json_lock_of_a_killed_run_is_removed(tmp_path, capsys):
    d = tmp_path / "run"
    d.mkdir()
    w = popen_py(f"from brainvla_jax import outputs; import time\n"  # how the previous version held a run
                 f"outputs.hold({str(d / 'run.json')!r}); print('held', flush=True); time.sleep(60)")
    assert w.stdout.readline().strip() == "held"
    w.send_signal(signal.SIGKILL)
    w.wait()
    assert (d / ".run.json.lock").exists()
    (d / "notes.txt").write_text("mine")
    rd = rundir.prepare_run_dir(d, rundir.fingerprint("test", seed=0), resume=False)
    assert "removed 1 leftover(s) of a killed run: .run.json.lock" in capsys.readouterr().err
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt", "record.json", "run.json"]
    assert json.loads((d / "run.json").read_text())["run_id"] == rd.run_id and (d / "notes.txt").read_text() == "mine"


def test_the_sweep_leaves_a_live_writers_lock_alone(tmp_path):
    target = tmp_path / "store.h5"
    holder = popen_py(f"from brainvla_jax import outputs; import time\n"
                      f"with outputs.exclusive({str(target)!r}):\n    print('held', flush=True); time.sleep(60)")
    try:
        assert holder.stdout.readline().strip() == "held"
        assert outputs.remove_stale_locks(tmp_path) == []
        assert (tmp_path / ".store.h5.lock").exists()
        with pytest.raises(ValueError, match="another process is writing"):
            outputs.write_text(target, "mine")
    finally:
        holder.kill()
        holder.wait()
    assert not target.exists()


def test_dead_checkpoint_temporary_is_removed_and_checkpoints_kept(tmp_path, capsys):
    d = tmp_path / "run"
    dead = run_py("import os; print(os.getpid())").stdout.strip()
    tmp_ck = d / f".checkpoint-000002.{dead}.0badc0de.tmp"
    tmp_ck.mkdir(parents=True)
    (tmp_ck / "trainer_state.pt").write_bytes(b"half")
    live = d / f".checkpoint-000003.{os.getpid()}.0badc0de.tmp"  # this process's own: never swept
    live.mkdir()
    fp = rundir.fingerprint("test", seed=1)
    rundir.prepare_run_dir(d, fp, resume=False)
    assert not tmp_ck.exists() and live.is_dir()
    assert f".checkpoint-000002.{dead}" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------- fsync


def test_directory_output_fsyncs_every_file_before_the_rename(tmp_path, monkeypatch):
    """What stage B's checkpoint save relies on (vla_bridge/train.py: atomic_write of checkpoint-N/)."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(a, b):
        events.append(("replace", str(a)))
        return real_replace(a, b)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    ck = tmp_path / "checkpoint-000002"
    with outputs.atomic_write(ck, "checkpoint") as tmp:
        (tmp / "lora_adapter").mkdir(parents=True)
        for name in ("config.json", "trainer_state.pt", "lora_adapter/adapter_model.safetensors"):
            (tmp / name).write_bytes(b"x" * 100)
        tmp_name = str(tmp)
    i_rename = events.index(("replace", tmp_name))
    synced = {p for kind, p in events[:i_rename] if kind == "fsync"}
    for name in ("config.json", "trainer_state.pt", "lora_adapter/adapter_model.safetensors", "lora_adapter", ""):
        assert os.path.join(tmp_name, name).rstrip("/") in synced, (name, events)
    assert (ck / "lora_adapter" / "adapter_model.safetensors").read_bytes() == b"x" * 100
    assert leftovers(tmp_path) == []
