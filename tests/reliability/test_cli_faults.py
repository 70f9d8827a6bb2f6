"""CLI hygiene: expected errors are one line + exit 2; choices in --help; tracebacks only with --debug."""

import pytest

from .conftest import assert_user_error, invoke


@pytest.mark.parametrize("args, needle", [
    (["rollout", "--split", "tset"], "train"),
    (["rollout", "--modality", "brain"], "neural+vision"),
    (["train-encoder", "--objective", "foo"], "align"),
    (["synth", "--dataset", "h3"], "both"),
])
def test_bad_choice_is_a_usage_error_listing_the_choices(debug_stores, tmp_path, args, needle):
    base = {"rollout": ["--store", debug_stores["m2"], "--policy", tmp_path], "train-encoder": ["--out", tmp_path / "o"],
            "synth": ["--out", tmp_path / "d"]}[args[0]]
    r = invoke(*args, *base)
    assert r.exit_code == 2 and needle in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("cmd, opt", [("build", "--dataset"), ("rollout", "--split"), ("rollout", "--modality"),
                                      ("train-encoder", "--objective"), ("train-policy", "--preset")])
def test_help_shows_the_choices(cmd, opt):
    from typer.testing import CliRunner

    from brainvla_jax.cli import app

    r = CliRunner().invoke(app, [cmd, "--help"], env={"COLUMNS": "250"})
    want = {"--dataset": "h1|m2", "--split": "train|val|test", "--modality": "neural+vision",
            "--objective": "align|action|both|poyo", "--preset": "debug-d2"}[opt]
    flat = "".join(ch for ch in r.output if ch not in " \n│")  # rich wraps the help in a box
    assert r.exit_code == 0 and want in flat, r.output


def test_cli_modalities_match_the_policy_registry():
    from brainvla_jax.cli import Modality
    from brainvla_jax.policy import MODALITIES

    assert [m.value for m in Modality] == list(MODALITIES) + ["all"]


def test_bad_baseline_name(debug_stores, tmp_path):
    r = invoke("baselines", "--store", debug_stores["m2"], "--preset", "debug-d2", "--which", "wiener,kalman",
               "--out", tmp_path / "b")
    assert_user_error(r, "kalman", "Available: wiener, lstm")
    assert not (tmp_path / "b").exists()


def test_render_episode_out_of_range(debug_stores, tmp_path):
    r = invoke("render", "--store", debug_stores["m2"], "--episode", "9999", "--out", tmp_path / "x.gif")
    assert_user_error(r, "out of range")
    r = invoke("render", "--store", debug_stores["m2"], "--episode", "-1", "--out", tmp_path / "x.gif")
    assert r.exit_code == 2 and "--episode" in r.output


def test_rollout_policy_dir_missing(debug_stores, tmp_path):
    r = invoke("rollout", "--store", debug_stores["m2"], "--preset", "debug-d2", "--policy", tmp_path / "nope",
               "--out", tmp_path / "r")
    assert_user_error(r, "--policy", "not a directory")


def test_debug_flag_shows_the_traceback(tmp_path):
    r = invoke("--debug", "render", "--store", tmp_path / "nope.h5")
    assert r.exit_code != 0 and isinstance(r.exception, ValueError) and "does not exist" in str(r.exception)


def test_a_real_bug_keeps_its_traceback(monkeypatch, tmp_path, debug_stores):
    from brainvla_jax import report

    def boom(*a, **k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(report, "render_episode", boom)
    r = invoke("render", "--store", debug_stores["m2"], "--out", tmp_path / "x.gif")
    assert r.exit_code == 1 and isinstance(r.exception, RuntimeError)
