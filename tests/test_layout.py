"""The import rules of docs/architecture.md for the stage modules, checked on the source (no imports run).

- :mod:`brainvla_jax.report` is the only module of ``brainvla_jax`` and ``experiments`` that imports matplotlib;
- the stages never import the application layer above them (``pipeline``, ``cli``, ``experiments``), and their
  module-level imports of each other form no circle (build <- policy <- encoder <- rollout <- baselines <- cache);
- stage modules stay under 500 lines and their functions under ~80 lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = sorted((ROOT / "brainvla_jax" / "stages").glob("*.py"))


def _imports(path: Path, top_level_only: bool = False) -> set[str]:
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    out = set()
    for n in nodes:
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.module:
            out.add(n.module)
            out |= {f"{n.module}.{a.name}" for a in n.names}
    return out


def test_only_report_imports_matplotlib():
    files = list((ROOT / "brainvla_jax").rglob("*.py")) + list((ROOT / "experiments").glob("*.py"))
    users = sorted(str(p.relative_to(ROOT)) for p in files
                   if any(m == "matplotlib" or m.startswith("matplotlib.") for m in _imports(p)))
    assert users == ["brainvla_jax/report.py"], users


def test_stages_import_nothing_above_them_and_no_circle():
    graph = {}
    for p in STAGES:
        mods = _imports(p)
        above = sorted(m for m in mods if m.split(".")[0] == "experiments"
                       or m in ("brainvla_jax.pipeline", "brainvla_jax.cli"))
        assert not above, (p.name, above)
        top = _imports(p, top_level_only=True)
        graph[p.stem] = {s.stem for s in STAGES if s != p and f"brainvla_jax.stages.{s.stem}" in top}

    def visit(node, path):
        assert node not in path, f"import circle among stages: {' -> '.join(path + [node])}"
        for nxt in graph.get(node, ()):
            visit(nxt, path + [node])

    for node in graph:
        visit(node, [])
    assert "build" in graph and not graph["build"], graph  # the store stage is the bottom of the stack


def test_stage_modules_and_functions_stay_small():
    for p in STAGES + [ROOT / "brainvla_jax" / "report.py", ROOT / "brainvla_jax" / "pipeline.py"]:
        text = p.read_text()
        assert len(text.splitlines()) <= 500, (p.name, len(text.splitlines()))
        for n in ast.walk(ast.parse(text)):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                assert n.end_lineno - n.lineno + 1 <= 85, (p.name, n.name, n.end_lineno - n.lineno + 1)
