"""The CLI and the package boundary (every command has --help; typos get "did you mean"; the JAX core
never imports torch)."""

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from brainvla_jax.cli import app

COMMANDS = ["synth", "build", "render", "train-policy", "train-encoder", "rollout", "baselines", "quickstart", "sweep"]


@pytest.mark.parametrize("cmd", COMMANDS)
def test_every_command_has_help(cmd):
    r = CliRunner().invoke(app, [cmd, "--help"])
    assert r.exit_code == 0, r.output
    assert "Usage" in r.output


def test_unknown_preset_gets_did_you_mean(tmp_path):
    r = CliRunner().invoke(app, ["baselines", "--store", str(tmp_path / "x.h5"), "--preset", "tiny-d"])
    assert r.exit_code != 0
    assert "Did you mean" in r.output and "tiny-d1" in r.output


def test_synth_preset_typo(tmp_path):
    r = CliRunner().invoke(app, ["synth", "--preset", "tinny", "--out", str(tmp_path)])
    assert r.exit_code != 0
    assert "Did you mean 'tiny'" in r.output


def test_jax_core_never_imports_torch():
    code = ("import sys; import brainvla_jax.rollout, brainvla_jax.evaluate, brainvla_jax.encoder.model, "
            "brainvla_jax.envs.render, brainvla_jax.data.episodes, brainvla_jax.data.samples, brainvla_jax.align, "
            "brainvla_jax.train.loop, brainvla_jax.baselines.poyo, brainvla_jax.baselines.lstm, "
            "brainvla_jax.baselines.wiener, brainvla_jax.policy, brainvla_jax.pipeline, brainvla_jax.stages.cache, "
            "brainvla_jax.report, brainvla_jax.cli; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("False")


def test_build_and_render_commands(tmp_path, debug_stores):
    r = CliRunner().invoke(app, ["build", "--data", str(debug_stores["data"]), "--dataset", "m2",
                                 "--out", str(tmp_path / "m2.h5"), "--export-frames", str(tmp_path / "frames"),
                                 "--max-frames", "2"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "m2.h5").exists() and (tmp_path / "dataset_statistics.json").exists()
    pngs = list((tmp_path / "frames").rglob("*.png"))
    assert len(pngs) >= 2
    r = CliRunner().invoke(app, ["render", "--store", str(tmp_path / "m2.h5"), "--episode", "0",
                                 "--out", str(tmp_path / "ep.gif")])
    assert r.exit_code == 0, r.output
    import imageio.v2 as imageio

    frames = imageio.mimread(tmp_path / "ep.gif")
    assert len(frames) > 2 and frames[0].shape[-1] in (3, 4)
    strip = imageio.imread(tmp_path / "ep.png")
    assert strip.shape[1] > strip.shape[0]  # a horizontal strip


def test_train_encoder_poyo_from_a_falcon_folder(tmp_path, debug_stores):
    """`brainvla train-encoder --objective poyo --data ...` trains the POYO baseline and reports held-out R²."""
    r = CliRunner().invoke(app, ["train-encoder", "--objective", "poyo", "--preset", "debug-d2",
                                 "--data", str(debug_stores["data"]), "--out", str(tmp_path / "poyo")])
    assert r.exit_code == 0, r.output
    assert "'method': 'POYO'" in r.output and "r2_mean" in r.output
    assert (tmp_path / "poyo" / "episodes.h5").exists() and (tmp_path / "poyo" / "baselines.md").exists()


def test_no_torch_import_statement_in_the_jax_core():
    """The JAX core reaches the torch policy only through vla_bridge (DESIGN.md)."""
    import re
    from pathlib import Path

    import brainvla_jax

    root = Path(brainvla_jax.__file__).parent
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py")
                 if re.search(r"^\s*(import torch|from torch)\b", p.read_text(), re.M)]
    assert offenders == []
