"""Import rules of docs/architecture.md ("Boundaries"), checked on the source (AST) and by importing:

- the JAX core ``brainvla_jax`` never imports torch (no ``import torch`` anywhere in it, and every module
  imports with torch blocked);
- ``brainvla_jax.envs`` imports nothing of the project above it: only the standard library, jax, mujoco,
  numpy, flax and ``envs`` itself;
- ``brainvla_jax.data`` (readers, windows, samplers, the store format) imports no simulator and nothing above
  it: of the project only ``data`` itself, ``config``, ``datasets`` and ``outputs`` (DESIGN's first import
  layer: building a store replays in the env, so it is the stage ``stages.build``);
- no import circles among ``brainvla_jax`` modules (function-level imports included: a lazy import is still
  a dependency);
- matplotlib is imported only by the report module.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "brainvla_jax"

#: the only modules that may import matplotlib
ALLOWED_MATPLOTLIB = {"brainvla_jax.report"}
#: third-party roots envs may import (plus the standard library and envs itself)
ENVS_THIRD_PARTY = {"jax", "jaxlib", "mujoco", "numpy", "flax"}
#: project modules envs may import: the GL backend's child-process server (numpy + mujoco only, kept at the
#: package top so that the child does not import brainvla_jax.envs)
ENVS_PROJECT_EXTRA = {"brainvla_jax._gl_server"}
#: project modules data may import besides data itself (datasets imports nothing of the project at module level)
DATA_PROJECT = {"brainvla_jax.config", "brainvla_jax.datasets", "brainvla_jax.outputs"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules(pkg: Path = PKG) -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(pkg.rglob("*.py"))}


def imports_of(path: Path, name: str, known: set[str]) -> set[str]:
    """Every module ``path`` (module ``name``) imports, at any depth of the file. ``from a import b`` names
    ``a.b`` when that is a known module, else ``a``; relative imports are resolved."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base if is_pkg else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.add(sub if sub in known else mod)
    return out


def import_graph(pkg: Path = PKG) -> dict[str, set[str]]:
    mods = _modules(pkg)
    known = set(mods)
    return {m: imports_of(p, m, known) for m, p in mods.items()}


def _root(mod: str) -> str:
    return mod.split(".")[0]


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle among the graph's own modules (as a path a -> ... -> a), or None."""
    own = set(graph)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m] & own):
            if n == m:
                continue
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state:
                c = visit(n)
                if c:
                    return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(own):
        if m not in state:
            c = visit(m)
            if c:
                return c
    return None


def torch_importers(graph):
    return sorted(m for m, deps in graph.items() if any(_root(d) == "torch" for d in deps))


def envs_violations(graph):
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    bad = []
    for m, deps in graph.items():
        if not (m == "brainvla_jax.envs" or m.startswith("brainvla_jax.envs.")):
            continue
        for d in deps:
            ok = (_root(d) in stdlib or _root(d) in ENVS_THIRD_PARTY or d in ENVS_PROJECT_EXTRA
                  or d == "brainvla_jax.envs" or d.startswith("brainvla_jax.envs."))
            if not ok:
                bad.append(f"{m} imports {d}")
    return sorted(bad)


def data_violations(graph):
    bad = []
    for m, deps in graph.items():
        if not (m == "brainvla_jax.data" or m.startswith("brainvla_jax.data.")):
            continue
        for d in deps:
            own = d == "brainvla_jax" or d.startswith("brainvla_jax.")
            if own and not (d in DATA_PROJECT or d == "brainvla_jax.data" or d.startswith("brainvla_jax.data.")):
                bad.append(f"{m} imports {d}")
    return sorted(bad)


def matplotlib_importers(graph):
    return sorted(m for m, deps in graph.items() if any(_root(d) == "matplotlib" for d in deps))


# ------------------------------------------------------------------------------------------------ the rules


def test_core_never_imports_torch_in_source():
    assert torch_importers(import_graph()) == []


def test_every_core_module_imports_with_torch_blocked():
    mods = sorted(m for m in _modules() if m != "brainvla_jax.__main__")
    code = textwrap.dedent(f"""
        import importlib, sys
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        for m in {mods!r}:
            importlib.import_module(m)
        leaked = sorted(k for k in sys.modules if k.split(".")[0] in ("torch", "vla_bridge") and sys.modules[k])
        assert not leaked, leaked
        print("imported", len({mods!r}))
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"imported {len(mods)}" in r.stdout


def test_envs_imports_nothing_above_it():
    assert envs_violations(import_graph()) == []


def test_data_imports_no_simulator_and_nothing_above_it():
    assert data_violations(import_graph()) == []


def test_no_import_circles():
    assert find_cycle(import_graph()) is None


def test_matplotlib_only_in_report():
    assert set(matplotlib_importers(import_graph())) <= ALLOWED_MATPLOTLIB


# ----------------------------------------------------------------- each rule sees a planted violation


def _plant(tmp_path: Path, files: dict[str, str]) -> Path:
    """A fake ``brainvla_jax`` package under tmp_path (module paths relative to it -> source)."""
    for rel, src in files.items():
        p = tmp_path / "brainvla_jax" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(src))
    return tmp_path / "brainvla_jax"


@pytest.fixture
def planted(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)

    def make(files):
        return import_graph(_plant(tmp_path, {"__init__.py": "", **files}))

    return make


def test_rules_catch_planted_violations(planted):
    g = planted({
        "envs/__init__.py": "from brainvla_jax.envs import a\n",
        "envs/a.py": "import numpy\ndef f():\n    from brainvla_jax import rollout\n",
        "rollout.py": "from .envs import a\n",
        "evaluate.py": "def g():\n    import torch.nn\n    import matplotlib.pyplot as plt\n",
        "report.py": "import matplotlib\n",
        "x.py": "from brainvla_jax import y\n",
        "y.py": "def h():\n    from . import x\n",
        "datasets.py": "",
        "data/__init__.py": "",
        "data/s.py": "import numpy\nfrom brainvla_jax.data import w\nfrom brainvla_jax import datasets\n"
                     "def f():\n    from brainvla_jax.envs import a\n",
        "data/w.py": "from . import windows\nfrom ..stages import build\n",
    })
    assert torch_importers(g) == ["brainvla_jax.evaluate"]
    assert envs_violations(g) == ["brainvla_jax.envs.a imports brainvla_jax.rollout"]
    assert data_violations(g) == ["brainvla_jax.data.s imports brainvla_jax.envs.a",
                                  "brainvla_jax.data.w imports brainvla_jax.stages"]
    cyc = find_cycle(g)
    assert cyc is not None and cyc[0] == cyc[-1]
    assert set(cyc) in ({"brainvla_jax.envs.a", "brainvla_jax.rollout"}, {"brainvla_jax.x", "brainvla_jax.y"})
    assert matplotlib_importers(g) == ["brainvla_jax.evaluate", "brainvla_jax.report"]


def test_clean_planted_package_passes(planted):
    g = planted({"envs/__init__.py": "import functools, jax, mujoco\nfrom . import b\n", "envs/b.py": "import flax\n",
                 "rollout.py": "from brainvla_jax import envs\n", "data/__init__.py": "from . import c\n",
                 "config.py": "", "outputs.py": "", "data/c.py": "import h5py\nfrom brainvla_jax import config, outputs\n"})
    assert torch_importers(g) == [] and envs_violations(g) == [] and find_cycle(g) is None
    assert data_violations(g) == []
