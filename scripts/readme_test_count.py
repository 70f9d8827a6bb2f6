#!/usr/bin/env python
"""Keep the README's test count generated: ``python scripts/readme_test_count.py`` collects the suite
(``pytest --collect-only -q``) and rewrites the count in the README's "(`.ci/run`: … s, N tests)" line;
``--check`` only compares and exits 1 on a mismatch. ``tests/test_readme_count.py`` checks the same thing
inside the test session (free when the whole suite runs)."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PATTERN = re.compile(r"(\(`\.ci/run`: [^,()]+, )(\d+)( tests\))")


def readme_count(text: str | None = None) -> int:
    text = README.read_text() if text is None else text
    m = PATTERN.search(text)
    if m is None:
        raise ValueError(f"{README}: expected a line with '(`.ci/run`: <time>, <N> tests)'; found none. Fix: "
                         "restore that phrase (scripts/readme_test_count.py rewrites the number in it).")
    return int(m.group(2))


def collected_count(python: str = sys.executable) -> int:
    """Number of tests pytest collects from tests/ (the README's test command)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([python, "-m", "pytest", "--collect-only", "-q", "tests"], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    m = re.search(r"(\d+) tests? collected", p.stdout)
    if p.returncode != 0 or m is None:
        raise ValueError(f"pytest --collect-only failed (rc {p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    return int(m.group(1))


def rewrite(text: str, n: int) -> str:
    readme_count(text)
    return PATTERN.sub(lambda m: f"{m.group(1)}{n}{m.group(3)}", text, count=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--check", action="store_true", help="compare only; exit 1 when the README is stale")
    a = ap.parse_args(argv)
    n, old = collected_count(), readme_count()
    if a.check:
        print(f"README: {old} tests, collected: {n}")
        return 0 if n == old else 1
    README.write_text(rewrite(README.read_text(), n))
    print(f"README test count: {old} -> {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
