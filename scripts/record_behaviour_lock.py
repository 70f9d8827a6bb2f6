#!/usr/bin/env python
"""Record tests/data/behaviour_lock.json: the numbers of the debug-preset stages (tests/test_behaviour_lock.py).

Builds the same debug stores as the tests' ``debug_stores`` fixture (synthetic ``debug`` tree, seed 0; both
episode stores), runs ``compute_numbers`` of the test module on them, and writes the numbers with the commit
they were recorded at. ``--check`` runs it again and reports the numbers that differ (determinism check).

    PYTHONPATH=$PWD python scripts/record_behaviour_lock.py [--work /tmp/lock] [--check]

Re-record only when a change of the numbers is intended, and say why in the commit message.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import tempfile
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")  # as tests/conftest.py
os.environ.setdefault("MUJOCO_GL", "egl")


def _lock_module():
    spec = importlib.util.spec_from_file_location("test_behaviour_lock", ROOT / "tests" / "test_behaviour_lock.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def debug_stores(root: Path) -> dict:
    """What tests/conftest.py's ``debug_stores`` fixture builds."""
    from brainvla_jax import pipeline
    from brainvla_jax.data import synthetic

    synthetic.write_synthetic(root / "data", preset="debug", progress=False)
    out = {"data": root / "data"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for ds in ("h1", "m2"):
            out[ds] = pipeline.build_store(root / "data", ds, root / f"{ds}.h5", progress=False)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--check", action="store_true", help="compare against the lock file instead of writing it")
    args = ap.parse_args()
    mod = _lock_module()
    work = args.work or Path(tempfile.mkdtemp(prefix="behaviour_lock_"))
    stores = debug_stores(work / "stores")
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


if __name__ == "__main__":
    main()
