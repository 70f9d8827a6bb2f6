"""Run directories that know who they are: a fingerprint of a run's inputs in ``run.json``.

Every training command (stage B ``train-policy``, stage C ``train-encoder``) writes ``run.json`` into its
output directory before its first step: ``{"fingerprint": {...}, "run_id": sha256(fingerprint), "budget":
{...}}``. The fingerprint holds what decides the run's numbers — the kind of run, the resolved config, the data
identity (the store's ``content_sha256``), the seed and any other input (the stage B policy of a stage C run);
the budget (total steps) is recorded but not compared, so ``--resume --steps N`` may extend a run.

:func:`prepare_run_dir` applies the rules of issue #12:

- ``--resume`` into a directory of another run (fingerprint differs) is refused and the differing fields named;
- a fresh run refuses a directory that already holds checkpoints/logs of any run (same run: "pass --resume";
  another or an unknown run: "pick another --out"), unless ``force`` — then exactly those artifacts are removed
  (other files are left alone);
- ``--resume`` into an empty directory says so and starts at step 0.

Checkpoints carry the ``run_id`` in their metadata; a resume skips (and reports) any checkpoint of another run.

Beside ``run.json`` every run directory gets a **run record**, ``record.json`` (:func:`write_record`; written by
:func:`prepare_run_dir` for the training stages, by the baselines stage for its directory): the resolved
config (the fingerprint), the versions of the packages that make the numbers (jax, flax, optax, orbax, numpy,
mujoco; torch if the process loaded it), the git commit of the code with a dirty flag (None outside a git
checkout) and the command line. It is written once per run: a resume of the same run keeps the first record
and appends its own command line to ``resumed``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping

from brainvla_jax import outputs
from brainvla_jax.config import OMIT_AT_DEFAULT

RUN_FILE = "run.json"
RECORD_FILE = "record.json"
#: distributions whose versions the run record holds (torch only when the process imported it)
RECORD_PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "mujoco", "mujoco-mjx")


def _jsonable(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)
                if not (f.metadata.get("fingerprint") == OMIT_AT_DEFAULT["fingerprint"]
                        and getattr(x, f.name) == f.default)}
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    if hasattr(x, "tolist"):
        return x.tolist()
    return repr(x)


def digest(obj) -> str:
    """sha256 of the canonical JSON of ``obj``."""
    return hashlib.sha256(json.dumps(_jsonable(obj), sort_keys=True).encode()).hexdigest()


def store_identity(store) -> dict:
    """Data identity of an :class:`~brainvla_jax.data.episodes.EpisodeStore` (content, not path)."""
    return {"dataset": store.dataset, "content_sha256": store.content_id}


def run_identity(directory: str | os.PathLike) -> dict:
    """Identity of an upstream run directory (e.g. the stage B policy of stage C): its run_id if it has one."""
    d = Path(directory)
    try:
        rec = json.loads((d / RUN_FILE).read_text())
        return {"run_id": rec["run_id"]}
    except (OSError, ValueError, KeyError, TypeError):
        return {"path": os.path.abspath(d)}


def config_without(cfg, *budget_fields: str) -> dict:
    """``cfg`` (a dataclass) as a JSON dict without the budget fields (recorded in run.json's budget instead)."""
    return {k: v for k, v in _jsonable(cfg).items() if k not in budget_fields}


def fingerprint(kind: str, **inputs: Any) -> dict:
    """The fingerprint of a run: ``kind`` plus its inputs, normalised to JSON (dataclasses become dicts)."""
    return {"kind": kind, **{k: _jsonable(v) for k, v in inputs.items()}}


@dataclasses.dataclass
class RunDir:
    path: Path
    run_id: str
    fingerprint: dict
    resume: bool  # True: continue from this run's checkpoints (if any)

    def report(self, msg: str) -> None:
        print(f"{self.path}: {msg}", file=sys.stderr, flush=True)


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, "<absent>"), b.get(k, "<absent>"), f"{prefix}.{k}" if prefix else k)
        return out
    return [] if a == b else [f"{prefix}: {_short(a)} (that run) vs {_short(b)} (this one)"]


def _short(v) -> str:
    s = json.dumps(v) if not isinstance(v, str) else repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def _present(path: Path, artifacts: Iterable[str]) -> list[Path]:
    found = []
    for pat in artifacts:
        found += [p for p in path.glob(pat) if p.exists() or p.is_symlink()]
    return sorted(set(found))


def _remove(paths: Iterable[Path]) -> None:
    for p in paths:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def prepare_run_dir(out: str | os.PathLike, fp: dict, *, resume: bool, force: bool = False,
                    artifacts: Iterable[str] = ("ckpt*", "checkpoint-*", "log.csv", "final"),
                    budget: Mapping | None = None) -> RunDir:
    """Check ``out`` against the run fingerprint ``fp`` and record it (see the module docstring).

    artifacts: glob patterns of what this kind of run writes into ``out`` (checked, and removed by ``force``).
    Raises ValueError (with the fix) when the directory belongs to another run or a fresh run would mix with
    an earlier one.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory; give a run directory (new or of this run).")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(outputs.os_error_message(out, e, "create the run directory")) from e
    run_id = digest(fp)
    rec_path = out / RUN_FILE
    outputs.hold_dir(out, "run directory")  # no lock file: a killed run leaves nothing behind
    # what a killed run (or an older version's run.json lock) left: lock files no one holds, dead temporaries
    stale = outputs.remove_stale_locks(out) + outputs.remove_temporaries(out)
    found = _present(out, artifacts)
    prev = None
    if rec_path.exists():
        try:
            prev = json.loads(rec_path.read_text())
            prev_fp, prev_id = prev["fingerprint"], prev["run_id"]
        except (ValueError, KeyError, TypeError) as e:
            if not force:
                raise ValueError(f"{rec_path} is unreadable ({e}); the run in {out} cannot be identified. Pick "
                                 "another --out, or pass --force to discard its checkpoints and start over.") from None
            prev = None
    rd = RunDir(out, run_id, fp, resume)
    if stale:
        rd.report(f"removed {len(stale)} leftover(s) of a killed run: {', '.join(p.name for p in stale[:3])}")
    if prev is None:
        if found and not force:
            names = ", ".join(p.name for p in found[:3])
            raise ValueError(f"--out {out} holds outputs of an unidentified run ({names}; no {RUN_FILE}: another or "
                             "an older version's run), which would be mixed with or resumed as this one. Pick "
                             "another --out, or pass --force to discard them.")
        if found:
            _remove(found)
            rd.report(f"--force: removed {len(found)} outputs of an unidentified earlier run")
        if resume:
            rd.report("--resume: no earlier run here; starting from step 0")
        rd.resume = False
    elif prev_id != run_id:
        diffs = _diff(prev_fp, fp)
        if not force:
            raise ValueError(f"--out {out} holds another run (run.json differs in {'; '.join(diffs[:3])}"
                             f"{'; ...' if len(diffs) > 3 else ''}). "
                             + ("--resume continues only the same run; " if resume else "")
                             + "pick another --out, or pass --force to discard that run and start over.")
        _remove(found)
        rd.report(f"--force: discarded the earlier run ({len(found)} outputs; it differed in {diffs[0]})")
        rd.resume = False
    elif not resume and found:
        if not force:
            raise ValueError(f"--out {out} already holds this run ({', '.join(p.name for p in found[:3])}); pass "
                             "--resume to continue it, or --force to discard it and start over.")
        _remove(found)
        rd.report(f"--force: discarded the earlier outputs of this run ({len(found)})")
    outputs.write_json(rec_path, {"run_id": run_id, "fingerprint": fp, "budget": _jsonable(dict(budget or {}))},
                       "run fingerprint", indent=1)
    write_record(out, fp, run_id)
    return rd


def package_versions() -> dict:
    """{distribution: version or None} of :data:`RECORD_PACKAGES`, plus torch when it is loaded."""
    from importlib import metadata

    names = list(RECORD_PACKAGES) + (["torch"] if "torch" in sys.modules else [])
    out = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    out["python"] = sys.version.split()[0]
    return out


def git_state(root: str | os.PathLike | None = None) -> dict | None:
    """{"commit": sha, "dirty": bool} of the git checkout holding ``root`` (default: this package's source);
    None when it is not a git checkout (an installed wheel) or git is missing."""
    import subprocess

    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=20)
        if sha.returncode != 0:
            return None
        st = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                            capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": sha.stdout.strip(), "dirty": bool(st.stdout.strip()) if st.returncode == 0 else None}


def write_record(out: str | os.PathLike, config: Any, run_id: str | None = None,
                 argv: list[str] | None = None) -> Path:
    """Write the run record ``out/record.json`` (see the module docstring) atomically, once per run.

    config: the resolved config of the run (a dataclass or a JSON-able fingerprint). run_id: the run's id
    (default: the digest of ``config``). argv: the command line (default ``sys.argv``). A record of the same
    run already there is kept and the new command line appended to its ``resumed`` list.
    """
    path = Path(out) / RECORD_FILE
    run_id = run_id or digest(config)
    argv = list(sys.argv if argv is None else argv)
    if path.is_file():
        try:
            prev = json.loads(path.read_text())
        except ValueError:
            prev = None
        if isinstance(prev, dict) and prev.get("run_id") == run_id:
            prev["resumed"] = list(prev.get("resumed", [])) + [argv]
            outputs.write_json(path, prev, "run record", indent=1)
            return path
    import datetime

    rec = {"run_id": run_id, "config": _jsonable(config), "versions": package_versions(), "git": git_state(),
           "command": argv, "cwd": os.getcwd(),
           "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    outputs.write_json(path, rec, "run record", indent=1)
    return path


def count(value: int | None, default: int, name: str = "--steps") -> int:
    """``value`` if given (must be >= 1), else ``default``: never the ``value or default`` idiom (0 is not None)."""
    if value is None:
        return int(default)
    if int(value) < 1:
        raise ValueError(f"{name} must be >= 1, got {value}; omit it to use the preset's {default}.")
    return int(value)


def truncate_csv(path: str | os.PathLike, step: int) -> bool:
    """Keep the header and the rows with step <= ``step`` of a CSV log (atomically; rows cut short by a kill
    or unparsable are dropped). Returns False if there is no usable log (then start a new one)."""
    import csv
    import io

    path = Path(path)
    if not path.is_file():
        return False
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return False
    keep = [rows[0]] + [r for r in rows[1:] if len(r) == len(rows[0]) and r[0].isdigit() and int(r[0]) <= step]
    buf = io.StringIO()
    csv.writer(buf).writerows(keep)
    outputs.write_text(path, buf.getvalue(), "training log", lock=False)
    return True
