"""The README's test count is generated (scripts/readme_test_count.py) and must match the suite."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("readme_test_count", ROOT / "scripts" / "readme_test_count.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_test_count_matches_the_collected_suite(collected_suite):
    mod = _script()
    n, whole = collected_suite
    if not whole:  # a subset runs: count the whole suite (one extra collection)
        n = mod.collected_count()
    assert mod.readme_count() == n, (f"README says {mod.readme_count()} tests, the suite has {n}: run "
                                     "`python scripts/readme_test_count.py`")
    # the rewrite touches only the number
    text = (ROOT / "README.md").read_text()
    new = mod.rewrite(text, n + 1)
    assert mod.readme_count(new) == n + 1 and new.replace(str(n + 1) + " tests)", "") == \
        text.replace(str(mod.readme_count()) + " tests)", "")
