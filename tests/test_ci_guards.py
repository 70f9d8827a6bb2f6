"""CI must not pass silently without the OpenGL parity tests: with CI=true a missing GL context fails them."""

import pytest

import test_render


def test_missing_gl_skips_locally_and_fails_in_ci(monkeypatch):
    monkeypatch.setattr(test_render, "_gl_error", lambda: "RuntimeError: no EGL display")
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no headless OpenGL context.*no EGL display"):
        test_render._need_gl()
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI must run the OpenGL parity tests"):
        test_render._need_gl()
    monkeypatch.setattr(test_render, "_gl_error", lambda: None)
    test_render._need_gl()  # a working context: nothing raised


def _conflict_markers(root):
    """(file, line number) of every git merge-conflict marker line in the text files under ``root``."""
    import re
    from pathlib import Path

    marker = re.compile(r"^(<{7} |>{7} |={7}$)")
    hits = []
    for p in Path(root).rglob("*"):
        if p.suffix not in {".py", ".md", ".toml", ".txt", ".sh", ".cfg", ".json", ".yaml", ".yml"} or not p.is_file():
            continue
        if any(part.startswith(".") or part in {"__pycache__", "node_modules"} for part in p.relative_to(root).parts):
            continue
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if marker.match(line):
                hits.append((str(p.relative_to(root)), i))
    return hits


def test_no_merge_conflict_markers_in_the_tree(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    assert _conflict_markers(root) == []
    # the check sees a planted conflict
    (tmp_path / "doc.md").write_text("a\n" + "<" * 7 + " HEAD\nb\n" + "=" * 7 + "\nc\n" + ">" * 7 + " branch\n")
    assert [n for _, n in _conflict_markers(tmp_path)] == [2, 4, 6]
