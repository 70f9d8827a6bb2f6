"""Language instructions of the paper (appendix tables "D1 language instructions" and "D2 suggested language
instructions") and the rules that pick one from the recorded behaviour of a segment (D1) or trial (D2).

An instruction's id is its index in :data:`D1_INSTRUCTIONS` / :data:`D2_INSTRUCTIONS`; the tuples are fixed
(never reorder them: ids are stored in episode files and used as contrastive-loss labels).

D1 pose dimensions are ``(tx, ty, tz, rx, g1, g2, g3)`` with g1 = pinch, g2 = scoop, g3 = thumb (FALCON H1;
grasp dims run 0..1). D2 positions are ``(index, mrs)`` in [0, 1] with 0 = extended, 1 = flexed (FALCON M2).

>>> len(D1_INSTRUCTIONS), len(D2_INSTRUCTIONS)
(18, 17)
>>> instruction_id("d1", "reach toward the red item")
0
>>> d2_instruction([0.5, 0.5], [0.8, 0.5])
'flex the index finger toward the red target marker while keeping the MRS finger group centered'
"""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np

from brainvla_jax.config import did_you_mean
from brainvla_jax.datasets import D1_TASKS

#: The paper's seven D1 task labels, in task order (defined once, in ``datasets``).
TASKS = D1_TASKS

_DIRECTIONS = ("clockwise", "counter-clockwise")
_ACTIONS = ("pinch", "grasp", "scoop")
_HOLDING = ("pinching", "grasping", "scooping")

#: The 18 D1 instruction strings, grouped by task in :data:`TASKS` order.
D1_INSTRUCTIONS: tuple[str, ...] = (
    ("reach toward the red item",)
    + tuple(f"rotate the wrist {d} to align the hand with the red item" for d in _DIRECTIONS)
    + ("move the thumb inward", "spread the thumb")
    + tuple(f"{a} the red item" for a in _ACTIONS)
    + tuple(f"carry the red item toward the green target while {h} it" for h in _HOLDING)
    + tuple(
        f"keep {h} the red item and rotate the wrist {d} to align with the green target"
        for h in _HOLDING
        for d in _DIRECTIONS
    )
    + ("release the red item on the green target",)
)

#: Which D1 task each instruction belongs to (same order as :data:`D1_INSTRUCTIONS`).
D1_INSTRUCTION_TASKS: tuple[str, ...] = (
    ("Reach",) + ("Orient",) * 2 + ("Shape",) * 2 + ("Grasp",) * 3 + ("Carry",) * 3 + ("Orient2",) * 6
    + ("Release",)
)

_MOTIONS = ("flex", "extend")
_OPPOSITE = {"flex": "extend", "extend": "flex"}
D2_INITIALISATION = "hold both finger groups at their corresponding colored center target markers"
_D2_TEMPLATES = {
    ("outward", "index"): "{m} the index finger toward the red target marker while keeping the MRS finger group centered",
    ("outward", "mrs"): "{m} the MRS finger group toward the yellow target marker while keeping the index finger centered",
    ("outward", "same"): "{m} both finger groups toward their corresponding colored target markers",
    ("outward", "opposite"): "{m} the index finger toward the red target marker and {o} the MRS finger group toward the yellow target marker",
    ("return", "index"): "{m} the index finger back toward the red center target marker while keeping the MRS finger group centered",
    ("return", "mrs"): "{m} the MRS finger group back toward the yellow center target marker while keeping the index finger centered",
    ("return", "same"): "{m} both finger groups back toward their corresponding colored center target markers",
    ("return", "opposite"): "{m} the index finger back toward the red center target marker and {o} the MRS finger group back toward the yellow center target marker",
}

#: The 17 D2 instruction strings: initialisation, then outward and return × index / MRS / both-same /
#: both-opposite × flex / extend (for "opposite", the motion names the index finger's direction).
D2_INSTRUCTIONS: tuple[str, ...] = (D2_INITIALISATION,) + tuple(
    _D2_TEMPLATES[(phase, pattern)].format(m=m, o=_OPPOSITE[m])
    for phase in ("outward", "return")
    for pattern in ("index", "mrs", "same", "opposite")
    for m in _MOTIONS
)

_BY_DATASET = {"d1": D1_INSTRUCTIONS, "d2": D2_INSTRUCTIONS}
_DATASET_ALIASES = {"d1": "d1", "h1": "d1", "d2": "d2", "m2": "d2"}
_INDEX = {k: {s: i for i, s in enumerate(v)} for k, v in _BY_DATASET.items()}

#: Column indices of the D1 pose.
ROLL, PINCH, SCOOP, THUMB = 3, 4, 5, 6


def _dataset_key(dataset: str) -> str:
    key = _DATASET_ALIASES.get(str(dataset).lower())
    if key is None:
        raise ValueError(
            f"unknown dataset {dataset!r}: expected one of 'd1' (alias 'h1') or 'd2' (alias 'm2')."
            + did_you_mean(str(dataset).lower(), _DATASET_ALIASES)
        )
    return key


def instructions(dataset: str) -> tuple[str, ...]:
    """All instruction strings of ``dataset`` ('d1'/'h1' or 'd2'/'m2'); an id is the index in this tuple."""
    return _BY_DATASET[_dataset_key(dataset)]


def instruction_texts(table: Sequence[str], ids) -> list[str]:
    """The strings of instruction ``ids`` in ``table``; id -1 (the stores' "no task instruction": a hold between
    task segments) is the empty instruction "" (never Python's last element).

    >>> instruction_texts(("a", "b"), [1, -1, 0])
    ['b', '', 'a']
    """
    return [table[int(i)] if i >= 0 else "" for i in np.asarray(ids).reshape(-1)]


def instruction_id(dataset: str, text: str) -> int:
    """The stable id of instruction ``text`` (exact string match) in ``dataset``."""
    key = _dataset_key(dataset)
    try:
        return _INDEX[key][text]
    except KeyError:
        raise ValueError(
            f"unknown {key.upper()} instruction {text!r}: expected one of the {len(_BY_DATASET[key])} strings "
            f"of brainvla_jax.data.instructions.instructions({key!r})." + did_you_mean(text, _BY_DATASET[key])
        ) from None


def _finite_ends(x: np.ndarray) -> tuple[float, float]:
    """First and last finite value of a 1-D series (nan, nan if none)."""
    ok = np.flatnonzero(np.isfinite(x))
    if ok.size == 0:
        return float("nan"), float("nan")
    return float(x[ok[0]]), float(x[ok[-1]])


def roll_direction(roll: np.ndarray) -> str:
    """'clockwise' or 'counter-clockwise' from the net roll change over a segment.

    (ours) The recorded roll ``rx`` follows the right-hand rule about the forearm axis, so an increasing
    angle is counter-clockwise seen from the tip of that axis; hence a **decrease** of roll (last − first
    finite value < 0) is "clockwise" and an increase (or no change) is "counter-clockwise".
    """
    first, last = _finite_ends(np.asarray(roll, dtype=np.float64))
    return "clockwise" if last - first < 0 else "counter-clockwise"


def closure_action(pinch: np.ndarray, scoop: np.ndarray, rise_tol: float = 0.1) -> str:
    """'pinch' / 'scoop' / 'grasp' from which closure coordinate rises during a Grasp segment.

    (ours) The rise of a coordinate is its peak finite value minus its first finite value. A rise ≥
    ``rise_tol`` (default 0.1 of the 0..1 grasp range) is "meaningful": pinch if only g1 rises meaningfully,
    scoop if only g2 does, grasp if both do — and also grasp if neither does (the neutral variant, whose
    success closure is max(pinch, scoop)).
    """
    rises = []
    for g in (pinch, scoop):
        g = np.asarray(g, dtype=np.float64)
        first, _ = _finite_ends(g)
        rises.append(np.nanmax(g) - first if np.isfinite(first) else 0.0)
    p, s = (r >= rise_tol for r in rises)
    if p and not s:
        return "pinch"
    if s and not p:
        return "scoop"
    return "grasp"


def holding_mode(pinch: np.ndarray, scoop: np.ndarray, high: float = 0.5) -> str:
    """'pinching' / 'scooping' / 'grasping' from which closure coordinate is high during a segment.

    (ours) A coordinate is high when its mean over the segment's finite values is ≥ ``high`` (default 0.5,
    the middle of the 0..1 grasp range): pinching if only g1 is high, scooping if only g2 is, grasping if
    both are or neither is (neutral variant, success closure max(pinch, scoop)).
    """
    hi = []
    for g in (pinch, scoop):
        g = np.asarray(g, dtype=np.float64)
        hi.append(bool(np.isfinite(g).any() and np.nanmean(g) >= high))
    if hi[0] and not hi[1]:
        return "pinching"
    if hi[1] and not hi[0]:
        return "scooping"
    return "grasping"


def d1_instruction(task: str, position_segment, *, rise_tol: float = 0.1, high: float = 0.5) -> str:
    """The D1 instruction of one task segment, chosen from its recorded pose.

    Args:
      task: one of :data:`TASKS`.
      position_segment: float [n, 7] recorded pose over the segment, dims (tx, ty, tz, rx, g1=pinch,
        g2=scoop, g3=thumb). NaNs are ignored (first/last *finite* values are used).
      rise_tol, high: thresholds of :func:`closure_action` and :func:`holding_mode` (ours).

    Rules: Orient/Orient2 direction from :func:`roll_direction`; Shape "move the thumb inward" when the
    thumb g3 decreases (last − first < 0), "spread the thumb" otherwise (ours for no change); Grasp action
    from :func:`closure_action`; Carry/Orient2 holding from :func:`holding_mode`.

    >>> pos = np.zeros((10, 7)); pos[:, 6] = np.linspace(0.5, 0.2, 10)
    >>> d1_instruction("Shape", pos)
    'move the thumb inward'
    """
    if task not in TASKS:
        raise ValueError(f"unknown D1 task {task!r}: expected one of {', '.join(TASKS)}." + did_you_mean(task, TASKS))
    pos = np.asarray(position_segment, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 7 or pos.shape[0] < 1:
        raise ValueError(
            f"position_segment must be [n, 7] (tx, ty, tz, rx, g1, g2, g3) with n >= 1; got shape {pos.shape}."
        )
    if task == "Reach":
        return D1_INSTRUCTIONS[0]
    if task == "Release":
        return D1_INSTRUCTIONS[-1]
    if task == "Orient":
        return f"rotate the wrist {roll_direction(pos[:, ROLL])} to align the hand with the red item"
    if task == "Shape":
        first, last = _finite_ends(pos[:, THUMB])
        return "move the thumb inward" if last - first < 0 else "spread the thumb"
    if task == "Grasp":
        return f"{closure_action(pos[:, PINCH], pos[:, SCOOP], rise_tol)} the red item"
    hold = holding_mode(pos[:, PINCH], pos[:, SCOOP], high)
    if task == "Carry":
        return f"carry the red item toward the green target while {hold} it"
    direction = roll_direction(pos[:, ROLL])
    return f"keep {hold} the red item and rotate the wrist {direction} to align with the green target"


D2Phase = Literal["auto", "initialisation", "outward", "return"]


def d2_phase(x0, goal, centre=(0.5, 0.5), tol: float = 0.05) -> str:
    """'initialisation' / 'outward' / 'return' of a D2 trial from its start position and target.

    A goal within ``tol`` (per coordinate) of the centre is a return trial, unless the trial also starts
    within ``tol`` of the centre, which is initialisation (ours); any other goal is outward.
    """
    x0, goal, c = (np.asarray(v, dtype=np.float64).reshape(2) for v in (x0, goal, centre))
    if np.all(np.abs(goal - c) < tol):
        return "initialisation" if np.all(np.abs(x0 - c) < tol) else "return"
    return "outward"


def d2_instruction(x0, goal, phase: D2Phase = "auto", *, centre=(0.5, 0.5), tol: float = 0.05) -> str:
    """The D2 instruction of one trial.

    Args:
      x0: float [2] recorded (index, mrs) position at the trial's first bin.
      goal: float [2] the trial's target ``tgt_loc``.
      phase: 'auto' (default: :func:`d2_phase`) or an explicit phase.
      centre: the centre target (0.5, 0.5).
      tol: (ours) a coordinate of the displacement counts as moving when its magnitude is ≥ ``tol``.

    The displacement is ``goal − centre`` for outward trials and ``goal − x0`` for return trials. Index-only /
    MRS-only / both-same / both-opposite follows from which coordinates move and their signs; motion is
    "flex" for a positive displacement (toward 1 = flexed) and "extend" for a negative one; for both-opposite
    the motion names the index finger's direction and the MRS group does the opposite.
    """
    x0a, ga, c = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (x0, goal, centre))
    for name, v in (("x0", x0a), ("goal", ga), ("centre", c)):
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be 2 finite values (index, mrs); got {v!r}.")
    if phase == "auto":
        phase = d2_phase(x0a, ga, c, tol)
    if phase == "initialisation":
        return D2_INITIALISATION
    if phase not in ("outward", "return"):
        raise ValueError(
            f"unknown D2 phase {phase!r}: expected 'auto', 'initialisation', 'outward' or 'return'."
            + did_you_mean(str(phase), ("auto", "initialisation", "outward", "return"))
        )
    d = ga - c if phase == "outward" else ga - x0a
    moving = np.abs(d) >= tol
    if not moving.any():
        raise ValueError(
            f"a {phase} D2 trial needs a displacement of at least tol={tol} in some coordinate; got "
            f"{'goal - centre' if phase == 'outward' else 'goal - x0'} = {d.tolist()}. Use phase='auto' "
            "(which gives 'initialisation' for such trials) or a smaller tol."
        )
    if moving.all():
        pattern = "same" if np.sign(d[0]) == np.sign(d[1]) else "opposite"
        lead = d[0]
    else:
        pattern = "index" if moving[0] else "mrs"
        lead = d[0] if moving[0] else d[1]
    m = "flex" if lead > 0 else "extend"
    return _D2_TEMPLATES[(phase, pattern)].format(m=m, o=_OPPOSITE[m])
