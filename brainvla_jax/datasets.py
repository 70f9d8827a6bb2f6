"""One vocabulary per dataset: a frozen :class:`DatasetSpec` for FALCON H1 (scene D1) and M2 (scene D2).

Everything that used to be chosen by ``dataset == "h1"`` tests is a field here: the paper's label, the
scene, the action dimension and its names, the D1 task list, the instruction set, the NWB timestamp and
session-id conventions, the DANDI names. ``get_dataset`` accepts the dataset keys (``h1``, ``m2``) and the
paper's labels (``d1``, ``d2``, any case).

Dimension names (one spelling, documented): ``dim_names`` are the covariate names FALCON's files carry
(H1 ``tx, ty, tz, rx, g1, g2, g3``; M2 ``index, mrs``) — stored NWB descriptions and the store keep them, so
existing files stay readable. ``dim_labels`` are the readable names for tables and plots, the scene's joint
names (H1 ``tx, ty, tz, roll, pinch, scoop, thumb``); the ``x, y, z, ...`` spelling is retired.

This module imports nothing of ``brainvla_jax`` at module level (``data``, ``envs`` and ``evaluate`` import it),
except the scene names, which are plain strings checked against ``brainvla_jax.envs`` by a test.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from typing import Literal

import numpy as np

D1_TASKS: tuple[str, ...] = ("Reach", "Orient", "Shape", "Grasp", "Carry", "Orient2", "Release")


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Fixed facts of one dataset.

    key: the dataset key used in paths and stores ("h1"/"m2"); label: the paper's name ("D1"/"D2");
    scene: the ``brainvla_jax.envs`` scene that replays it; action_dim: D; dim_names / dim_labels: see the
    module docstring; tasks: the D1 task segments scored (empty: the dataset is scored per trial);
    instructions: the instruction set key of ``data.instructions`` ("d1"/"d2"); timestamp: what an NWB bin
    timestamp marks ("end": H1, "start": M2); day_format / day_pattern: the recording day of a session id
    (``day_pattern``'s group 1, parsed with ``day_format``); session_format: the session id as a start time
    (None: the day); dandiset / subject / file_suffix: the DANDI names; seed_index: the dataset's entry in
    the synthetic simulator's seed sequence; meas_names: the per-bin measurements a store keeps for scoring.
    """

    key: str
    label: str
    scene: str
    action_dim: int
    dim_names: tuple[str, ...]
    dim_labels: tuple[str, ...]
    tasks: tuple[str, ...]
    instructions: str
    timestamp: Literal["end", "start"]
    day_format: str
    day_pattern: str
    session_format: str | None
    dandiset: str
    subject: str
    file_suffix: str
    seed_index: int
    meas_names: tuple[str, ...]

    def __post_init__(self):
        if len(self.dim_names) != self.action_dim or len(self.dim_labels) != self.action_dim:
            raise ValueError(f"{self.key}: expected {self.action_dim} dim names/labels, got "
                             f"{self.dim_names} / {self.dim_labels}")

    @property
    def scored_by_segment(self) -> bool:
        """True: success is scored per task segment from simulated measurements (D1); False: per trial (D2)."""
        return bool(self.tasks)

    def session_day(self, session_id: str) -> str:
        """Recording day of a session id (unrecognised ids are their own day)."""
        m = re.match(self.day_pattern, session_id)
        return m.group(1) if m else session_id

    def store_meas(self, meas: dict) -> dict:
        """Rollout/replay measurements under the store's names (D2: x [..., 2] -> x_index, x_mrs)."""
        if "x" in meas and "x" not in self.meas_names:
            return {f"x_{n}": meas["x"][..., i] for i, n in enumerate(self.dim_names)}
        return dict(meas)


H1 = DatasetSpec(
    key="h1", label="D1", scene="d1", action_dim=7,
    dim_names=("tx", "ty", "tz", "rx", "g1", "g2", "g3"),
    dim_labels=("tx", "ty", "tz", "roll", "pinch", "scoop", "thumb"),
    tasks=D1_TASKS, instructions="d1", timestamp="end",
    day_format="%Y%m%d", day_pattern=r"^(\d{8})T\d{6}$", session_format="%Y%m%dT%H%M%S",
    dandiset="000954", subject="HumanPitt", file_suffix="", seed_index=1,
    meas_names=("d_item", "d_target", "roll", "pinch", "scoop", "thumb"),
)
M2 = DatasetSpec(
    key="m2", label="D2", scene="d2", action_dim=2,
    dim_names=("index", "mrs"), dim_labels=("index", "mrs"),
    tasks=(), instructions="d2", timestamp="start",
    day_format="%Y-%m-%d", day_pattern=r"^(\d{4}-\d{2}-\d{2})(?:-Run\d+)?$", session_format=None,
    dandiset="000953", subject="MonkeyN", file_suffix="_behavior+ecephys", seed_index=2,
    meas_names=("x_index", "x_mrs"),
)

DATASETS: dict[str, DatasetSpec] = {s.key: s for s in (H1, M2)}
_ALIASES: dict[str, DatasetSpec] = {**DATASETS, **{s.label.lower(): s for s in DATASETS.values()}}


def get_dataset(name: str | DatasetSpec) -> DatasetSpec:
    """The spec of ``name``: "h1"/"m2" or the paper's "d1"/"d2" (any case); a spec passes through."""
    if isinstance(name, DatasetSpec):
        return name
    key = str(name).lower()
    if key in _ALIASES:
        return _ALIASES[key]
    close = difflib.get_close_matches(key, _ALIASES, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"Dataset {name!r} not found. Available: h1 (D1), m2 (D2){hint}")


def store_env(store, cfg=None, **kw):
    """The typed ``envs.Env`` of a store's scene (replaces ``pipeline.StoreEnv.for_store``).

    store: an ``EpisodeStore`` (its ``dataset`` and ``pose_map``); cfg: a ``PipelineConfig`` whose
    ``render_size`` / ``obs_size`` / ``frames`` / ``camera`` are used unless given in ``kw``; kw:
    ``envs.make_env`` options.
    """
    from brainvla_jax import envs

    if cfg is not None:
        kw.setdefault("render_size", cfg.render_size)
        kw.setdefault("obs_size", cfg.obs_size)
        kw.setdefault("frames", cfg.frames)
        kw.setdefault("camera", cfg.camera)
    scene = get_dataset(store.dataset).scene
    if scene == "d1":
        _check_d1_workspace(store, kw.get("camera", "front"))
    return envs.make_env(scene, pose_map=store.pose_map, **kw)


_CHECKED_D1: set = set()


#: (ours) the share of a D1 store's training frames that may show the hand outside a camera other than the
#: front one before :func:`store_env` warns (the workspace camera loses the first reach from the home position
#: of each session's first trial: about 1 % of the synthetic frames)
MAX_OUT_OF_VIEW = 0.10


def _check_d1_workspace(store, camera: str = "front") -> None:
    """Warn (once per store and camera) when a D1 store's training states put the hand outside the camera's view.
    Front camera: a store built before 2026-12-21, whose pose map spread the slides over their middle 90 % (the
    frames then show no hand, item or target; ``envs.d1_pose_map.slides_out_of_view``); rebuilding it fixes it.
    Another camera (the CPU presets' "workspace"): more than :data:`MAX_OUT_OF_VIEW` of 1,000 evenly spaced
    training frames show part of the hand outside its crop (``envs.d1_hand.hand_in_front_view`` > 1) — recorded
    movements spread wider than the synthetic ones; use ``camera="front"``."""
    import warnings

    from brainvla_jax.envs import d1_hand, d1_pose_map

    key = (getattr(store, "content_id", None) or id(store), camera)
    if key in _CHECKED_D1:
        return
    _CHECKED_D1.add(key)
    try:
        rows = store.training_rows("train")
        if len(rows) == 0:
            return
        qpos = store.column("bins", "qpos")[np.sort(rows)]
    except (KeyError, AttributeError, ValueError):  # a minimal or foreign store: nothing to check
        return
    where = f"D1 store {getattr(store, 'path', '')}"
    problem = d1_pose_map.slides_out_of_view(qpos[:, :3])
    if problem:
        warnings.warn(f"{where}: {problem}; it was built with the pose map before 2026-12-21, whose frames show no "
                      "hand, item or target. Rebuild it with `brainvla build`.", stacklevel=3)
    elif camera != "front":
        pick = qpos[np.linspace(0, len(qpos) - 1, min(1000, len(qpos))).astype(int)]
        out = float(np.mean([d1_hand.hand_in_front_view(q, camera=camera) > 1.0 for q in pick]))
        if out > MAX_OUT_OF_VIEW:
            warnings.warn(f"{where}: {out:.0%} of its training frames show the hand (partly) outside the {camera!r} "
                          f"camera's view (more than {MAX_OUT_OF_VIEW:.0%}); the policy then cannot see where it is. "
                          "Use the paper's camera: dataclasses.replace(cfg, camera='front').", stacklevel=3)
