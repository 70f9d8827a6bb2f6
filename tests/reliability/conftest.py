"""Fixtures of the fault-injection suite: the session's debug stores (tests/conftest.py), a tiny store payload
for instant writes, one stage B policy run, and helpers that snapshot a directory (nothing earlier lost)."""

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[2]


def invoke(*args):
    """Run the CLI in-process; returns the click Result (exit_code, output incl. stderr)."""
    from brainvla_jax.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def assert_user_error(r, *needles):
    """Exit status 2, an `Error:` of at most two lines, no traceback, every needle in the message."""
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    assert "Traceback" not in r.output, r.output
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert len(lines) <= 2 or "Usage" in r.output, r.output  # click usage errors: a usage line + the error
    for n in needles:
        assert n in r.output, (n, r.output)


def snapshot(path: Path) -> dict:
    """{relative path: sha256} of every file under ``path`` (or of the file), symlinks as their target."""
    path = Path(path)
    out = {}
    items = [path] if path.is_file() else sorted(path.rglob("*"))
    for p in items:
        rel = "." if p == path else str(p.relative_to(path))
        if p.is_symlink():
            out[rel] = "-> " + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def leftovers(d: Path) -> list[str]:
    """Temporaries or lock files left in ``d``."""
    return sorted(p.name for p in Path(d).iterdir() if p.name.endswith((".tmp", ".lock")))


def run_py(code: str, timeout=120, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env, **kw)


def popen_py(code: str):
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)


@pytest.fixture(scope="session")
def payload(debug_stores):
    """write_store keyword arguments for a 4-episode M2 store read back from the debug store."""
    from brainvla_jax.data.episodes import EpisodeStore

    with EpisodeStore(debug_stores["m2"]) as s:
        eps = []
        for k in range(4):
            e = s.episode(k)
            eps.append(dict(session=e["session"], trial=int(e["trial"]), start_bin=int(e["start_bin"]),
                            stop_bin=int(e["stop_bin"]), split=e["split"], init_pose=e["init_pose"],
                            item_pos=e["item_pos"], target_pos=e["target_pos"], goal=e["goal"],
                            instruction_id=int(e["instruction_id"]), pose=e["pose"], action=e["action"],
                            instruction_id_bins=e["bin_instruction_id"],
                            eval_mask=e["eval_mask"], qpos=e["qpos"], mocap_pos=e["mocap_pos"],
                            meas={k[5:]: v for k, v in e.items() if k.startswith("meas_")}, segments=[]))
        names = sorted({e["session"] for e in eps})
        sessions = []
        for n in names:
            sp = s.session_spikes(n)
            sessions.append(dict(session_id=n, path="x.nwb", split="train", day=0, spike_times=sp.spike_times,
                                 spike_units=sp.spike_units, bin_end=sp.bin_end))
        return dict(dataset="m2", n_units=s.n_units, stats=s.stats, pose_map=s.pose_map, sessions=sessions,
                    episodes=eps)


@pytest.fixture()
def store_copy(debug_stores, tmp_path):
    """A private copy of the debug M2 store (to damage)."""
    dst = tmp_path / "m2.h5"
    shutil.copyfile(debug_stores["m2"], dst)
    return dst


@pytest.fixture(scope="session")
def policy_run(debug_stores, tmp_path_factory):
    """One stage B run (debug-d2, 2 steps) through the CLI: dict(dir=..., store=...)."""
    d = tmp_path_factory.mktemp("rel_policy") / "policy"
    r = invoke("train-policy", "--store", debug_stores["m2"], "--out", d, "--preset", "debug-d2", "--steps", 2)
    assert r.exit_code == 0, r.output
    return dict(dir=d, store=debug_stores["m2"])
