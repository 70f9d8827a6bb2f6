"""FALCON H1 / M2 session names, DANDI file names and the paper's train / validation / test splits.

File names follow the DANDI archives (``specs/falcon.md``, "Splits and names"):

- H1 (dandiset 000954): ``sub-HumanPitt-held-in-calib/sub-HumanPitt-held-in-calib_ses-19250108T111022.nwb``
- M2 (dandiset 000953): ``sub-MonkeyN-held-in-calib/sub-MonkeyN-held-in-calib_ses-2020-10-27-Run2_behavior+ecephys.nwb``

The paper's protocol (its Table "Validation session"): validation = the listed held-in-calib sessions,
training = every other held-in-calib session, test = every held-out-calib session (zero-shot).

>>> info = parse_name("sub-MonkeyN-held-out-calib_ses-2020-11-24-Run2_behavior+ecephys.nwb")
>>> info.dataset, info.split, info.session_id, info.day
('m2', 'held-out-calib', '2020-11-24-Run2', '2020-11-24')
>>> dandi_filename("h1", "held-in-minival", "19250101T111740")
'sub-HumanPitt-held-in-minival/sub-HumanPitt-held-in-minival_ses-19250101T111740.nwb'
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from brainvla_jax import datasets

Dataset = Literal["h1", "m2"]
DATASETS: tuple[str, ...] = tuple(datasets.DATASETS)

#: DANDI dandiset id per dataset (``DatasetSpec.dandiset``).
DANDISET: dict[str, str] = {k: s.dandiset for k, s in datasets.DATASETS.items()}
#: DANDI subject name per dataset (``DatasetSpec.subject``).
SUBJECT: dict[str, str] = {k: s.subject for k, s in datasets.DATASETS.items()}
#: File-name suffix after the session id (M2 files carry ``_behavior+ecephys``, H1 files none).
SUFFIX: dict[str, str] = {k: s.file_suffix for k, s in datasets.DATASETS.items()}

SPLIT_NAMES: tuple[str, ...] = (
    "held-in-calib",
    "held-in-minival",
    "held-out-calib",
    "held-out-minival",
    "held-in-eval",
    "held-out-eval",
)

H1_HELD_IN: tuple[str, ...] = (
    "19250101T111740", "19250101T112404", "19250108T110520", "19250108T111022", "19250108T111455",
    "19250113T120811", "19250113T121303", "19250115T110633", "19250115T111328", "19250119T113543",
    "19250119T114045", "19250120T115044", "19250120T115537",
)
H1_HELD_OUT: tuple[str, ...] = (
    "19250126T113454", "19250126T114029", "19250127T120333", "19250127T120826", "19250129T112555",
    "19250129T113059", "19250202T113958", "19250202T114452", "19250203T113515", "19250203T114018",
    "19250206T112219", "19250206T112712", "19250209T111826", "19250209T112327",
)
M2_HELD_IN: tuple[str, ...] = (
    "2020-10-19-Run1", "2020-10-19-Run2", "2020-10-20-Run1", "2020-10-20-Run2",
    "2020-10-27-Run1", "2020-10-27-Run2", "2020-10-28-Run1",
)
M2_HELD_OUT: tuple[str, ...] = (
    "2020-10-30-Run1", "2020-10-30-Run2", "2020-11-18-Run1", "2020-11-19-Run1",
    "2020-11-24-Run1", "2020-11-24-Run2",
)

HELD_IN: dict[str, tuple[str, ...]] = {"h1": H1_HELD_IN, "m2": M2_HELD_IN}
HELD_OUT: dict[str, tuple[str, ...]] = {"h1": H1_HELD_OUT, "m2": M2_HELD_OUT}

#: The paper's validation sessions (held-in-calib), Table "Validation session".
PAPER_VAL: dict[str, tuple[str, ...]] = {
    "h1": ("19250108T111022", "19250119T114045", "19250120T115537"),
    "m2": ("2020-10-27-Run2",),
}
#: The paper's training sessions: held-in minus validation.
PAPER_TRAIN: dict[str, tuple[str, ...]] = {
    d: tuple(s for s in HELD_IN[d] if s not in PAPER_VAL[d]) for d in DATASETS
}
#: The paper's test sessions: every held-out session.
PAPER_TEST: dict[str, tuple[str, ...]] = dict(HELD_OUT)

_NAME_RE = re.compile(
    r"^sub-(?P<subject>[A-Za-z0-9]+)-(?P<split>held-(?:in|out)-(?:calib|minival|eval))"
    r"_ses-(?P<session>[^_]+?)(?P<suffix>_[^/]*)?\.nwb$"
)
_SUBJECT_TO_DATASET = {v.lower(): k for k, v in SUBJECT.items()}


def check_dataset(dataset: str) -> str:
    """Return ``dataset`` lower-cased if it is ``"h1"`` or ``"m2"``; else a ValueError."""
    d = str(dataset).lower()
    if d not in DATASETS:
        raise ValueError(f"dataset: expected one of {DATASETS}, found {dataset!r}.")
    return d


def session_day(dataset: str, session_id: str) -> str:
    """Recording day of a session: H1 the date part ``19250108`` of ``19250108T111022``;
    M2 the date ``2020-10-27`` of ``2020-10-27-Run2``. Unrecognised ids are their own day."""
    return datasets.get_dataset(dataset).session_day(session_id)


@dataclass(frozen=True)
class NameInfo:
    """What a DANDI file name says: dataset (None if the subject is unknown), split, session id, day."""

    dataset: str | None
    split: str
    session_id: str
    day: str


def parse_name(path: str | Path) -> NameInfo | None:
    """Parse a DANDI FALCON file name; None if the name does not follow the DANDI pattern."""
    name = Path(path).name
    m = _NAME_RE.match(name)
    if m is None:
        return None
    dataset = _SUBJECT_TO_DATASET.get(m.group("subject").lower())
    sid = m.group("session")
    day = session_day(dataset, sid) if dataset else sid
    return NameInfo(dataset=dataset, split=m.group("split"), session_id=sid, day=day)


def dandi_filename(dataset: str, split: str, session_id: str) -> str:
    """Relative path of a session inside its dandiset folder, exactly as DANDI names it."""
    d = check_dataset(dataset)
    if split not in SPLIT_NAMES:
        raise ValueError(f"split: expected one of {SPLIT_NAMES}, found {split!r}.")
    stem = f"sub-{SUBJECT[d]}-{split}"
    return f"{stem}/{stem}_ses-{session_id}{SUFFIX[d]}.nwb"


def held_split(dataset: str, session_id: str) -> str:
    """``"held-in"`` or ``"held-out"`` for a known session id; ValueError (with the known ids) otherwise."""
    d = check_dataset(dataset)
    if session_id in HELD_IN[d]:
        return "held-in"
    if session_id in HELD_OUT[d]:
        return "held-out"
    raise ValueError(
        f"session id: expected one of the {d.upper()} sessions {HELD_IN[d] + HELD_OUT[d]}, found {session_id!r}."
    )


@dataclass(frozen=True)
class Splits:
    """The paper's session split of one dataset, as found on disk.

    ``train``/``val``/``test`` hold held-in-calib (minus validation) / the paper's validation sessions
    (held-in-calib) / held-out-calib files, each sorted by session id. ``minival`` lists held-in-minival
    files (not part of the paper's protocol; for completeness). ``missing`` names the expected sessions
    (``"<split>_ses-<id>"``) that were not found; a warning is raised when it is non-empty.
    """

    train: list[Path]
    val: list[Path]
    test: list[Path]
    minival: list[Path] = field(default_factory=list)
    missing: tuple[str, ...] = ()
    root: Path | None = None
    dataset: str = "h1"

    def session_ids(self, which: str) -> list[str]:
        """Session ids of ``which`` in ("train", "val", "test", "minival")."""
        if which not in ("train", "val", "test", "minival"):
            raise ValueError(f"which: expected 'train', 'val', 'test' or 'minival', found {which!r}.")
        return [parse_name(p).session_id for p in getattr(self, which)]


def _search_roots(root: Path, dataset: str) -> list[Path]:
    """The dandiset folder itself, or its parent (``root/000954``), or a folder holding both."""
    cands = [root, root / DANDISET[dataset], root / dataset]
    return [c for c in cands if c.is_dir()]


def discover(root: str | Path, dataset: str) -> Splits:
    """Find the FALCON files of ``dataset`` under ``root`` and return the paper's split.

    ``root`` may be a dandiset folder (``.../000954`` holding ``sub-HumanPitt-held-in-calib/...``) or its
    parent (holding ``000954/``); files are matched by their DANDI names in the ``sub-*`` folders below it
    (two levels deep at most), so a flat folder of DANDI-named files works too.
    Missing expected sessions are listed in ``Splits.missing`` (and warned about); a folder with no FALCON
    file of ``dataset`` at all is a ValueError, and so are two files with the same split and session id.
    """
    d = check_dataset(dataset)
    root = Path(root)
    if not root.is_dir():
        raise ValueError(
            f"root: expected a directory holding the FALCON {d.upper()} dandiset {DANDISET[d]} "
            f"(or its parent), found {'a file' if root.exists() else 'nothing'} at {str(root)!r}."
        )
    pattern = f"sub-{SUBJECT[d]}-held-*_ses-*.nwb"
    found: dict[tuple[str, str], Path] = {}
    for base in _search_roots(root, d):
        for p in sorted(list(base.glob(pattern)) + list(base.glob(f"*/{pattern}"))):
            info = parse_name(p)
            if info is None or info.dataset != d:
                continue
            key = (info.split, info.session_id)
            prev = found.get(key)
            if prev is not None and prev.resolve() != p.resolve():
                raise ValueError(
                    f"{p.name}: expected one file per split and session, found two: {str(prev)!r} and "
                    f"{str(p)!r}. Remove one copy."
                )
            found[key] = p
    if not found:
        raise ValueError(
            f"root: expected FALCON {d.upper()} files named like "
            f"'{dandi_filename(d, 'held-in-calib', HELD_IN[d][0])}' in {str(root)!r} or "
            f"{str(root / DANDISET[d])!r}, found none. Point root at the DANDI {DANDISET[d]} download "
            f"(or write synthetic files with brainvla_jax.data.synthetic.write_synthetic)."
        )

    def pick(split: str, keep) -> list[Path]:
        return [found[k] for k in sorted(found) if k[0] == split and keep(k[1])]

    val_ids = set(PAPER_VAL[d])
    train = pick("held-in-calib", lambda s: s not in val_ids)
    val = pick("held-in-calib", lambda s: s in val_ids)
    test = pick("held-out-calib", lambda s: True)
    minival = pick("held-in-minival", lambda s: True)
    missing = tuple(
        [f"held-in-calib_ses-{s}" for s in HELD_IN[d] if ("held-in-calib", s) not in found]
        + [f"held-out-calib_ses-{s}" for s in HELD_OUT[d] if ("held-out-calib", s) not in found]
    )
    if missing:
        warnings.warn(
            f"discover({str(root)!r}, {d!r}): {len(missing)} of {len(HELD_IN[d]) + len(HELD_OUT[d])} "
            f"FALCON {d.upper()} calib sessions not found: {', '.join(missing)}",
            stacklevel=2,
        )
    return Splits(train=train, val=val, test=test, minival=minival, missing=missing, root=root, dataset=d)
