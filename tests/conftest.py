"""Test session setup: 8 fake CPU devices (sharding tests), a persistent JAX compile cache, no GPU."""

import os

# Must happen before JAX initialises its backends.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import jax  # noqa: E402

_cache = os.environ.get("BRAINVLA_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def debug_stores(tmp_path_factory):
    """Synthetic debug FALCON tree + both episode stores, built once per test session.

    Returns dict(data=root, h1=store path, m2=store path).
    """
    return build_debug_stores(tmp_path_factory.mktemp("debug_tree"))


def build_debug_stores(root):
    """The ``debug_stores`` fixture's tree and stores under ``root`` (also scripts/record_behaviour_lock.py)."""
    import warnings

    from brainvla_jax.data import synthetic
    from brainvla_jax.stages import build

    synthetic.write_synthetic(root / "data", preset="debug", progress=False)
    out = {"data": root / "data"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for ds in ("h1", "m2"):
            out[ds] = build.build_store(root / "data", ds, root / f"{ds}.h5", progress=False)
    return out


@pytest.fixture(scope="session")
def debug_policy_m2(debug_stores, tmp_path_factory):
    """A stage B policy (debug-d2 preset, 2 steps) on the debug M2 store, trained once per test session."""
    import numpy as np

    from brainvla_jax.config import get_pipeline
    from brainvla_jax.stages import policy as policy_stage

    out = tmp_path_factory.mktemp("policy_m2")
    res = policy_stage.train_policy(get_pipeline("debug-d2"), debug_stores["m2"], out, steps=2, progress=False)
    assert res["step"] == 2 and np.isfinite(res["loss"])
    return out


_DESELECTED = []


@pytest.fixture
def cell_programs(monkeypatch):
    """Every ``sweep.engine.CellProgram`` built during the test, in order (for compile-count assertions)."""
    from brainvla_jax.sweep import engine

    progs = []

    class Recording(engine.CellProgram):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            progs.append(self)

    monkeypatch.setattr(engine, "CellProgram", Recording)
    return progs


def pytest_deselected(items):
    _DESELECTED.extend(items)


@pytest.fixture(scope="session")
def collected_suite(request):
    """(number of collected tests, whether that is the whole tests/ suite: every test file, nothing deselected)."""
    from pathlib import Path

    items = request.session.items
    files = {Path(str(i.fspath)).name for i in items}
    every = {p.name for p in Path(__file__).parent.glob("test_*.py")}
    return len(items), (not _DESELECTED and every <= files)
