"""Atomic, exclusive outputs (brainvla_jax.outputs): failures leave the previous file and no temporaries."""

import errno
import json
import signal
import time

import pytest

from brainvla_jax import outputs

from .conftest import leftovers, popen_py, run_py


def _failing_open(err, after=3):
    real = open

    class F:
        def __init__(self, path, mode="r", *a, **k):
            self.f = real(path, mode, *a, **k)

        def write(self, b):
            self.f.write(b[:after])
            raise OSError(err, __import__("os").strerror(err))

        def __enter__(self):
            return self

        def __exit__(self, *e):
            self.f.close()

    return F


def test_exception_mid_write_keeps_old_file(tmp_path):
    p = outputs.write_text(tmp_path / "a.txt", "old")
    with pytest.raises(RuntimeError):
        with outputs.atomic_write(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert p.read_text() == "old" and leftovers(tmp_path) == []


@pytest.mark.parametrize("err, needle", [(errno.ENOSPC, "no space left"), (errno.EROFS, "read-only"),
                                         (errno.EACCES, "permission denied"), (errno.EDQUOT, "quota")])
def test_os_errors_are_clean_and_keep_old_file(tmp_path, monkeypatch, err, needle):
    p = outputs.write_text(tmp_path / "a.json", "old")
    monkeypatch.setattr(outputs, "open", _failing_open(err), raising=False)
    with pytest.raises(ValueError, match=needle) as ei:
        outputs.write_json(p, {"new": 1})
    assert str(p) in str(ei.value) and "left intact" in str(ei.value)
    assert p.read_text() == "old" and leftovers(tmp_path) == []


def test_temporary_names_are_unique_and_beside_the_target(tmp_path):
    names = {outputs.temp_name(tmp_path / "x.h5") for _ in range(50)}
    assert len(names) == 50 and all(n.parent == tmp_path and n.name.startswith(".x.h5.") for n in names)


def test_second_writer_fails_at_once(tmp_path):
    target = tmp_path / "store.h5"
    holder = popen_py(f"from brainvla_jax import outputs; import time, sys\n"
                      f"with outputs.exclusive({str(target)!r}):\n    print('held', flush=True); time.sleep(60)")
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.time()
        with pytest.raises(ValueError, match="another process is writing"):
            outputs.write_text(target, "mine")
        assert time.time() - t0 < 2 and not target.exists()
    finally:
        holder.kill()
        holder.wait()
    outputs.write_text(target, "mine")  # the lock dies with its process
    assert target.read_text() == "mine" and leftovers(tmp_path) == []


def test_sigkill_mid_write_keeps_old_file_and_next_write_cleans_up(tmp_path):
    p = outputs.write_text(tmp_path / "s.bin", "old")
    w = popen_py(f"from brainvla_jax import outputs; import time\n"
                 f"with outputs.atomic_write({str(p)!r}) as tmp:\n"
                 f"    open(tmp, 'wb').write(b'x' * 1000); print('writing', flush=True); time.sleep(60)")
    assert w.stdout.readline().strip() == "writing"
    w.send_signal(signal.SIGKILL)
    w.wait()
    assert p.read_text() == "old"
    assert any(n.endswith(".tmp") for n in leftovers(tmp_path))  # the dead writer's temporary
    removed = outputs.remove_temporaries(tmp_path, "s.bin")
    assert len(removed) == 1 and not any(n.endswith(".tmp") for n in leftovers(tmp_path))


def test_merge_json_keeps_other_entries(tmp_path):
    p = tmp_path / "dataset_statistics.json"
    outputs.merge_json(p, {"brainvla_h1": {"a": 1}})
    outputs.merge_json(p, {"brainvla_m2": {"b": 2}})
    assert json.loads(p.read_text()) == {"brainvla_h1": {"a": 1}, "brainvla_m2": {"b": 2}}


@pytest.mark.parametrize("content", ["not json {", "[1, 2]"])
def test_merge_json_refuses_a_foreign_file_unless_forced(tmp_path, content):
    p = tmp_path / "dataset_statistics.json"
    p.write_text(content)
    with pytest.raises(ValueError, match="--force"):
        outputs.merge_json(p, {"x": 1})
    assert p.read_text() == content
    outputs.merge_json(p, {"x": 1}, force=True)
    assert json.loads(p.read_text()) == {"x": 1}


def test_concurrent_writers_never_publish_a_mix(tmp_path):
    """Two processes writing the same file at once: each write is whole; the loser says why."""
    target = tmp_path / "t.txt"
    code = ("from brainvla_jax import outputs; import sys\n"
            "for i in range(40):\n"
            "    try:\n        outputs.write_text({t!r}, {c!r} * 100000)\n"
            "    except ValueError as e:\n        assert 'another process' in str(e), e\n")
    procs = [popen_py(code.format(t=str(target), c=c)) for c in "ab"]
    for p in procs:
        assert p.wait(timeout=120) == 0, p.stderr.read()
    text = target.read_text()
    assert text in ("a" * 100000, "b" * 100000)
    assert leftovers(tmp_path) == []
