"""`brainvla quickstart` runs its datasets side by side, one fresh interpreter each (ours, to use both cores):
rows and timings come back in dataset order, each child's output lands in its own log, and a failing (or
silently dying) dataset stops the others and raises with the end of its log. The per-dataset work below is a
stand-in (``job``, importable by name in the child); the real one is exercised by the broken-file test."""

import os
import shutil
import signal
import subprocess
import sys
import time

from pathlib import Path

import pytest

from brainvla_jax import pipeline

JOB = "tests.test_quickstart_parallel:{}"  # the children start in the repository root (pytest's rootdir)


def rows_job(cfg, data, ds, d, baselines, progress, tick):
    """Stand-in for ``pipeline._dataset_rows``: one row per baseline, from the child's own process."""
    t0 = time.time()
    print(f"child {ds} says hello", flush=True)  # stdout goes to OUT/<ds>/quickstart.log
    tick(f"{ds} stage B", t0)
    rows = [dict(method=b, dataset=cfg.dataset, r2_mean=0.1 * len(ds) + i, pid=os.getpid(), preset=cfg.name)
            for i, b in enumerate(baselines)]
    return rows, dict(test=dict(top1=0.5), data=str(data))


def failing_job(cfg, data, ds, d, baselines, progress, tick):
    """m2 fails at once; h1 would take a minute and then leave a marker."""
    if ds == "m2":
        raise ValueError("a planted failure in m2")
    time.sleep(60)
    (d / "finished").write_text("h1 ran to the end")
    return [], {}


def dying_job(cfg, data, ds, d, baselines, progress, tick):
    if ds == "m2":
        os._exit(3)  # no message, no traceback: as a process killed for memory
    time.sleep(60)
    return [], {}


def sleeping_job(cfg, data, ds, d, baselines, progress, tick):
    (d / "pid").write_text(str(os.getpid()))
    time.sleep(120)
    return [], {}


def _run(tmp_path, job, timings=None):
    return pipeline._datasets_in_parallel("tiny", tmp_path / "data", tmp_path, ["h1", "m2"], ("wiener", "lstm"),
                                          False, {} if timings is None else timings, job=JOB.format(job))


def test_parallel_datasets_come_back_in_order_from_their_own_processes(tmp_path):
    timings = {}
    done = _run(tmp_path, "rows_job", timings)
    assert set(done) == {"h1", "m2"}
    for ds, preset in (("h1", "tiny-d1"), ("m2", "tiny-d2")):
        rows, retrieval = done[ds]
        assert [r["method"] for r in rows] == ["wiener", "lstm"] and {r["preset"] for r in rows} == {preset}
        assert rows[1]["r2_mean"] == pytest.approx(0.2 + 1) and retrieval == dict(test=dict(top1=0.5),
                                                                                  data=str(tmp_path / "data"))
        assert rows[0]["pid"] != os.getpid()
        assert f"child {ds} says hello" in (tmp_path / ds / "quickstart.log").read_text()
    assert done["h1"][0][0]["pid"] != done["m2"][0][0]["pid"]
    assert set(timings) == {"h1 stage B", "m2 stage B"} and all(v >= 0 for v in timings.values())


def test_a_failing_dataset_stops_the_others_and_raises_with_its_log(tmp_path):
    t0 = time.time()
    with pytest.raises(RuntimeError, match="dataset m2 failed \\(ValueError: a planted failure in m2\\)") as e:
        _run(tmp_path, "failing_job")
    assert time.time() - t0 < 50  # did not wait for h1's minute
    assert str(tmp_path / "m2" / "quickstart.log") in str(e.value) and "Traceback" in str(e.value)
    time.sleep(1)
    assert not (tmp_path / "h1" / "finished").exists()  # h1 was stopped, not left to finish


def test_a_dataset_dying_without_a_word_is_reported(tmp_path):
    with pytest.raises(RuntimeError, match="dataset m2 failed \\(the process exited with code 3\\)"):
        _run(tmp_path, "dying_job")


def test_quickstart_with_a_broken_recording_fails_loudly_in_parallel(debug_stores, tmp_path):
    """The real per-dataset work in the child: an unreadable M2 file stops the run with the reader's error."""
    out = tmp_path / "q"
    shutil.copytree(debug_stores["data"], out / "data")  # quickstart skips `synth` when the tree exists
    broken = [f for f in (out / "data").rglob("*.nwb") if "MonkeyN" in str(f)]
    assert broken
    for f in broken:
        f.write_bytes(b"this is not an HDF5 file")
    with pytest.raises(RuntimeError, match="dataset m2 failed \\(ValueError: .*file HDF5 cannot open"):
        pipeline.quickstart(out, preset="debug", progress=False, baselines=("wiener",), parallel=True)
    assert not (out / "table1.md").exists() and not (out / "h1" / "rollout").exists()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    st = Path(f"/proc/{pid}/stat")
    return not (st.exists() and st.read_text().split(")")[-1].split()[0] == "Z")  # a zombie has ended


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_children_do_not_outlive_a_killed_parent(tmp_path):
    """A parent killed outright (SIGKILL: no finally runs) must not leave its datasets training, orphaned."""
    code = ("import sys; from pathlib import Path; from brainvla_jax import pipeline; "
            "pipeline._datasets_in_parallel('tiny', Path(sys.argv[1]) / 'data', Path(sys.argv[1]), ['h1', 'm2'], (), "
            f"False, {{}}, job={JOB.format('sleeping_job')!r})")
    parent = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)])
    pids = []
    for _ in range(300):  # the children write their pid once they run the job
        pids = [int(f.read_text()) for f in tmp_path.glob("*/pid") if f.read_text()]
        if len(pids) == 2:
            break
        time.sleep(0.1)
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    for _ in range(100):
        if not any(_alive(p) for p in pids):
            break
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids), "a child outlived its killed parent"


def test_a_child_that_cannot_start_leaks_no_pipe_and_stops_the_started_one(tmp_path, monkeypatch):
    """Popen failing for the second dataset: the error reaches the caller, the first child is stopped, and no
    pipe end of either dataset stays open in this process."""
    import subprocess

    real = subprocess.Popen
    started = []

    def popen(args, **kw):
        if started:
            raise OSError("planted: cannot start the second child")
        started.append(real(args, **kw))
        return started[-1]

    monkeypatch.setattr(subprocess, "Popen", popen)
    before = set(os.listdir("/proc/self/fd"))
    with pytest.raises(OSError, match="planted"):
        _run(tmp_path, "sleeping_job")
    assert started and started[0].poll() is not None  # the started child was stopped
    leaked = {f for f in set(os.listdir("/proc/self/fd")) - before if os.path.exists(f"/proc/self/fd/{f}")}
    assert not [os.readlink(f"/proc/self/fd/{f}") for f in leaked if "pipe" in os.readlink(f"/proc/self/fd/{f}")]
