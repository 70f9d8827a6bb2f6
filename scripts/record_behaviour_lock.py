#!/usr/bin/env python
"""Record tests/data/behaviour_lock.json: the numbers of the debug-preset stages (tests/test_behaviour_lock.py).

Builds the debug stores with the tests' own ``debug_stores`` builder (tests/conftest.py, which also sets up JAX
as in the test session: CPU, 8 host devices), runs ``compute_numbers`` of the test module on them, and writes
the numbers with the commit they were recorded at. ``--check`` runs it again and reports the numbers that differ (determinism check).

    PYTHONPATH=$PWD python scripts/record_behaviour_lock.py [--work /tmp/lock] [--check]

Re-record only when a change of the numbers is intended, and say why in the commit message.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--check", action="store_true", help="compare against the lock file instead of writing it")
    ap.add_argument("--session-norm", action="store_true",
                    help="also re-record tests/data/behaviour_lock_session_norm.json (the baselines with "
                         "baseline_norm='session'), e.g. after a change of the D1 scene that moves every D1 number")
    args = ap.parse_args()
    conftest = _load("conftest", ROOT / "tests" / "conftest.py")  # the test session's JAX setup too
    mod = _load("test_behaviour_lock", ROOT / "tests" / "test_behaviour_lock.py")
    work = args.work or Path(tempfile.mkdtemp(prefix="behaviour_lock_"))
    stores = conftest.build_debug_stores(work / "stores")
    numbers = mod.compute_numbers(stores, work / "run")
    if args.check:
        want = json.loads(mod.LOCK.read_text())["numbers"]
        bad = [k for k in sorted(set(want) | set(numbers))
               if k not in want or k not in numbers or not mod._same(want[k], numbers[k])]
        print(f"{len(numbers)} numbers, {len(bad)} differ" + "".join(f"\n  {k}: {want.get(k)} vs {numbers.get(k)}"
                                                                     for k in bad[:20]))
        raise SystemExit(1 if bad else 0)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    mod.LOCK.parent.mkdir(parents=True, exist_ok=True)
    mod.LOCK.write_text(json.dumps({"recorded_at_commit": commit, "script": "scripts/record_behaviour_lock.py",
                                    "numbers": numbers}, indent=1, sort_keys=True) + "\n")
    print(f"wrote {len(numbers)} numbers to {mod.LOCK}")
    if args.session_norm:
        import torch

        torch.set_num_threads(1)  # as the test computes them
        sess = mod.baseline_numbers(stores, work / "session_norm", {}, baseline_norm="session")
        note = ("the baseline numbers with baseline_norm='session' (the old whole-test-session z-scoring; first "
                "recorded before baseline_norm existed, from the code of that time), re-recorded by "
                "scripts/record_behaviour_lock.py --session-norm; tests/test_behaviour_lock.py checks them")
        mod.SESSION_LOCK.write_text(json.dumps({"note": note, "recorded_at_commit": commit, "numbers": sess},
                                               indent=1, sort_keys=True) + "\n")
        print(f"wrote {len(sess)} numbers to {mod.SESSION_LOCK}")


if __name__ == "__main__":
    main()
