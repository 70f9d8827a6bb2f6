"""The import rules of docs/architecture.md for the stage modules, checked on the source (no imports run).

- :mod:`brainvla_jax.report` is the only module of ``brainvla_jax`` and ``experiments`` that imports matplotlib;
- the stages never import the application layer above them (``pipeline``, ``cli``, ``experiments``), and their
  module-level imports of each other form no circle (build <- policy <- encoder <- rollout <- baselines <- cache);
- every module of ``brainvla_jax`` and ``vla_bridge`` stays within 500 lines and every function within 80 lines,
  unless a comment line starting with ``# long:`` in the function's first lines says why (issue 10).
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


MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
#: a function may run longer when one of its first lines (the ``def`` through the docstring, plus 3) starts with
#: this marker followed by the reason
LONG_MARKER = "# long:"
#: over the limits today in code other helpers are changing (issue 10); each entry must still be over its limit,
#: so an entry that is no longer needed fails here and gets removed
PENDING: dict[str, str] = {}


def _has_long_reason(lines: list[str], fn: ast.AST) -> bool:
    body = fn.body
    doc_end = body[0].end_lineno if body and isinstance(body[0], ast.Expr) and isinstance(
        getattr(body[0], "value", None), ast.Constant) and isinstance(body[0].value.value, str) else fn.lineno
    head = lines[fn.lineno - 1:min(doc_end + 3, fn.end_lineno)]
    return any(line.strip().startswith(LONG_MARKER) for line in head)


def size_violations(paths: list[Path], root: Path) -> dict[str, int]:
    """{"path" or "path::function": lines} of every module over MAX_MODULE_LINES and every function over
    MAX_FUNCTION_LINES without a LONG_MARKER reason at its top."""
    out = {}
    for p in paths:
        rel = p.relative_to(root).as_posix()
        text = p.read_text()
        lines = text.splitlines()
        if len(lines) > MAX_MODULE_LINES:
            out[rel] = len(lines)
        for n in ast.walk(ast.parse(text)):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = n.end_lineno - n.lineno + 1
                if length > MAX_FUNCTION_LINES and not _has_long_reason(lines, n):
                    out[f"{rel}::{n.name}"] = length
    return out


def _library_modules(root: Path) -> list[Path]:
    return sorted(list((root / "brainvla_jax").rglob("*.py")) + list((root / "vla_bridge").rglob("*.py")))


def test_every_module_and_function_stays_small():
    found = size_violations(_library_modules(ROOT), ROOT)
    over = {k: v for k, v in found.items() if k not in PENDING}
    assert not over, (f"over {MAX_MODULE_LINES} lines per module / {MAX_FUNCTION_LINES} per function (split it, or "
                      f"put a '{LONG_MARKER} <reason>' line at the function's top): {over}")
    stale = sorted(set(PENDING) - set(found))
    assert not stale, f"no longer over the limits, remove from PENDING: {stale}"


def test_size_check_sees_a_planted_long_module_and_function(tmp_path):
    pkg = tmp_path / "brainvla_jax"
    pkg.mkdir()
    (pkg / "big.py").write_text("\n".join(f"x{i} = {i}" for i in range(600)) + "\n")
    body = "".join(f"    y{i} = {i}\n" for i in range(90))
    (pkg / "fns.py").write_text(
        "def plain():\n" + body
        + 'def reasoned():\n    """Doc."""\n    # long: one table, read top to bottom\n' + body
        + "def late_reason():\n" + body + "    # long: too late, not at the top\n"
        + "def short():\n    return 1\n")
    found = size_violations(_library_modules(tmp_path), tmp_path)
    assert found == {"brainvla_jax/big.py": 600, "brainvla_jax/fns.py::plain": 91,
                     "brainvla_jax/fns.py::late_reason": 91}, found
