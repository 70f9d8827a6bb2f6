"""Run records and training loggers (issue 15 item 6): ``train.rundir.write_record``, ``train.loggers``,
``report.loss_curves``."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from brainvla_jax.train import loggers, rundir
from brainvla_jax.train.run import LoopConfig, run_loop


def _step(state, batch, step):
    w = state["w"] - 0.1 * (state["w"] - batch)
    return {"w": w}, {"loss": float(((w - batch) ** 2).mean())}


def _eval(state):
    return {"loss": float((state["w"] ** 2).mean())}


def test_record_holds_config_versions_git_and_command(tmp_path):
    fp = rundir.fingerprint("stage_x", config={"lr": 0.1}, seed=3)
    path = rundir.write_record(tmp_path, fp, argv=["brainvla", "train-x", "--out", str(tmp_path)])
    rec = json.loads(path.read_text())
    assert rec["config"] == fp and rec["run_id"] == rundir.digest(fp)
    assert rec["command"] == ["brainvla", "train-x", "--out", str(tmp_path)]
    import jax
    import numpy

    assert rec["versions"]["jax"] == jax.__version__ and rec["versions"]["numpy"] == numpy.__version__
    assert {"flax", "optax", "orbax-checkpoint", "mujoco"} <= set(rec["versions"])
    assert ("torch" in rec["versions"]) == ("torch" in sys.modules)
    git = rundir.git_state()  # this checkout
    assert rec["git"] == git and len(git["commit"]) == 40 and isinstance(git["dirty"], bool)
    # once per run: a resume of the same run keeps the first record and appends its command line
    rundir.write_record(tmp_path, fp, argv=["brainvla", "train-x", "--resume"])
    rec2 = json.loads(path.read_text())
    assert rec2["started"] == rec["started"] and rec2["resumed"] == [["brainvla", "train-x", "--resume"]]
    # another run in the same directory (--force) gets its own record
    rundir.write_record(tmp_path, rundir.fingerprint("stage_x", config={"lr": 0.2}), argv=["b"])
    assert json.loads(path.read_text())["config"]["config"] == {"lr": 0.2}


def test_git_state_is_none_outside_a_checkout(tmp_path):
    assert rundir.git_state(tmp_path) is None


def test_prepare_run_dir_writes_the_record_next_to_the_fingerprint(tmp_path):
    fp = rundir.fingerprint("stage_b", config={"steps_per": 2})
    rd = rundir.prepare_run_dir(tmp_path / "run", fp, resume=False)
    rec = json.loads((tmp_path / "run" / rundir.RECORD_FILE).read_text())
    assert rec["run_id"] == rd.run_id == json.loads((tmp_path / "run" / "run.json").read_text())["run_id"]
    assert rec["config"] == fp and rec["command"] == sys.argv


def test_logger_receives_every_logged_row(tmp_path):
    seen = loggers.ListLogger()
    cfg = LoopConfig(total_steps=10, eval_every=3, log_every=2, log_path=str(tmp_path / "log.csv"), progress=False)
    _, hist = run_loop({"w": np.ones(3)}, _step, lambda s: np.zeros(3), cfg, eval_fn=_eval, loggers=[seen])
    assert seen.closed
    assert [r["step"] for r in seen.rows] == [r["step"] for r in hist.rows] == [2, 3, 4, 6, 8, 9, 10]
    for got, want in zip(seen.rows, hist.rows):
        assert got == want  # train metrics, val_* evaluations and time, as the CSV row
    assert sum("val_loss" in r for r in seen.rows) == 3
    # evaluations with a log of their own reach the loggers too
    seen2 = loggers.ListLogger()
    run_loop({"w": np.ones(3)}, _step, lambda s: np.zeros(3), cfg, eval_fn=_eval, loggers=[seen2],
             eval_log_path=tmp_path / "eval.csv", eval_prefix="")
    assert [r["step"] for r in seen2.rows if "loss" in r and len(r) == 2] == [3, 6, 9]


class _Writer:
    instances: list = []

    def __init__(self, log_dir):
        self.log_dir, self.scalars, self.closed = log_dir, [], False
        _Writer.instances.append(self)

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def flush(self):
        pass

    def close(self):
        self.closed = True


def test_tensorboard_logger_gets_every_scalar_of_every_row(tmp_path, monkeypatch):
    """"auto" uses a SummaryWriter whenever one imports (here a recording stand-in for tensorboardX)."""
    monkeypatch.setitem(sys.modules, "tensorboardX", types.SimpleNamespace(SummaryWriter=_Writer))
    monkeypatch.delenv(loggers.ENV, raising=False)
    _Writer.instances.clear()
    cfg = LoopConfig(total_steps=4, eval_every=2, log_path=str(tmp_path / "log.csv"), progress=False)
    _, hist = run_loop({"w": np.ones(3)}, _step, lambda s: np.zeros(3), cfg, eval_fn=_eval)
    (w,) = _Writer.instances
    assert w.log_dir == str(tmp_path / "tensorboard") and w.closed
    want = [(k, v, r["step"]) for r in hist.rows for k, v in r.items() if k != "step"]
    assert w.scalars == want and ("val_loss", hist.rows[1]["val_loss"], 2) in w.scalars


def test_no_tensorboard_without_a_writer_and_errors_when_asked(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import fails
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    assert loggers.make_loggers(tmp_path) == []  # auto: CSV only
    with pytest.raises(ValueError, match="tensorboardX"):
        loggers.make_loggers(tmp_path, "tensorboard")


def _read_scalars(event_file):
    """(step, tag, value) of every scalar in a TensorBoard event file (TFRecord framing of ``Event`` protos)."""
    import struct

    from tensorboardX.proto import event_pb2

    buf, i, out = Path(event_file).read_bytes(), 0, []
    while i < len(buf):
        (n,) = struct.unpack("<Q", buf[i:i + 8])
        ev = event_pb2.Event()
        ev.ParseFromString(buf[i + 12:i + 12 + n])
        out += [(ev.step, v.tag, v.simple_value) for v in ev.summary.value]
        i += 12 + n + 4
    return out


def test_tensorboard_writes_event_files_when_installed(tmp_path):
    """tensorboardX is in the test extras (scripts/setup.sh --test); the event file is read back, row by row
    (None and NaN, "not computed at this step", are left out)."""
    pytest.importorskip("tensorboardX")
    lg = loggers.TensorBoardLogger(tmp_path / "tb")
    lg.log({"step": 1, "loss": 0.5, "val_r2": None})
    lg.log({"step": 3, "loss": 0.25, "val_r2": 0.125, "action_loss": float("nan")})  # NaN: not computed
    lg.close()
    (f,) = (tmp_path / "tb").glob("events.out.tfevents.*")
    assert _read_scalars(f) == [(1, "loss", 0.5), (3, "loss", 0.25), (3, "val_r2", 0.125)]


def test_wandb_only_when_requested_with_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)
    monkeypatch.setitem(sys.modules, "tensorboardX", None)
    monkeypatch.setenv(loggers.ENV, "wandb")
    with pytest.raises(ValueError, match="pip install wandb"):
        loggers.make_loggers(tmp_path)
    monkeypatch.delenv(loggers.ENV)
    assert loggers.make_loggers(tmp_path) == []  # never imported unless asked
    with pytest.raises(ValueError, match="Did you mean 'tensorboard'"):
        loggers.requested("tensorbord")


def test_wandb_logger_logs_every_row_with_its_step_and_the_record(tmp_path, monkeypatch):
    logged, inits = [], []

    class Run:
        def log(self, d, step):
            logged.append((step, d))

        def finish(self):
            logged.append("finished")

    fake = types.SimpleNamespace(init=lambda **kw: inits.append(kw) or Run())
    monkeypatch.setitem(sys.modules, "wandb", fake)
    rundir.write_record(tmp_path, {"kind": "k"}, argv=["x"])
    (lg,) = loggers.make_loggers(tmp_path, "wandb")
    assert inits[0]["config"]["command"] == ["x"] and inits[0]["dir"] == str(tmp_path)
    lg.log({"step": 5, "loss": 1.0, "val_loss": None})
    lg.close()
    assert logged == [(5, {"loss": 1.0}), "finished"]


def test_loss_curves_plot_train_and_val_from_the_csv_logs(tmp_path):
    from PIL import Image

    from brainvla_jax import report

    assert report.loss_curves(tmp_path, tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()
    cfg = LoopConfig(total_steps=12, eval_every=4, log_path=str(tmp_path / "a" / "log.csv"), progress=False)
    run_loop({"w": np.ones(3)}, _step, lambda s: np.zeros(3), cfg, eval_fn=_eval, loggers=[])
    cols = report._read_log(tmp_path / "a" / "log.csv")
    assert len(cols["loss"]) == 12 and np.isfinite(cols["val_loss"]).sum() == 3
    p = report.loss_curves({"run": tmp_path}, tmp_path / "curves.png")
    img = np.asarray(Image.open(p).convert("L"))
    assert p.stat().st_size > 2000 and img.shape[0] > 100 and (img < 128).mean() > 0.005  # drawn, not blank


def test_cli_logger_flag_sets_the_loggers_of_the_process(monkeypatch):
    from typer.testing import CliRunner

    from brainvla_jax.cli import app

    # setenv records the variable's original state, so teardown restores it even though the CLI writes
    # os.environ directly (a delenv at the end would *restore* the CLI's value and leak it into later tests)
    monkeypatch.setenv(loggers.ENV, "auto")
    bad = CliRunner().invoke(app, ["--logger", "tensorbord", "synth", "--help"])
    assert bad.exit_code == 2 and "Did you mean 'tensorboard'" in bad.output
    ok = CliRunner().invoke(app, ["--logger", "wandb,tensorboard", "synth", "--help"])
    assert ok.exit_code == 0 and loggers.requested() == ["wandb", "tensorboard"]
