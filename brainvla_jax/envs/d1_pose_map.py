"""D1's pose map (ours; the paper is silent): the per-dimension affine map from recorded H1 pose units to the
hand's joint coordinates, fitted on the training sessions and stored with the episode store
(:mod:`brainvla_jax.envs.d1_hand` re-exports everything here)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from brainvla_jax.envs import base

# (ours) Joint sub-ranges that fit_pose_map maps the recorded 1st..99th percentiles onto. Slides: the box in which
# every hand geom stays inside the front camera's 90 % crop at any roll/closure/thumb angle (hand_in_front_view
# <= 0.85, tests/test_envs.py); the slides' middle 90 % put the hand in view in 3 % of the frames and the item
# and target in none (docs/method.md). Roll, pinch, scoop: middle 90 % of the range; thumb: +-1 rad.
TARGET_RANGES = np.array(
    [
        [-0.47, -0.07],
        [-0.26, 0.06],
        [-0.16, 0.16],
        [0.4895, 3.0005],
        [0.055, 1.045],
        [0.055, 1.045],
        [-1.0, 1.0],
    ],
    np.float64,
)


def default_pose_map() -> base.PoseMap:
    """Recorded pose 0 -> the centre of each joint's target sub-range, unit scale (before fitting)."""
    return base.PoseMap(
        scale=jnp.ones(7, jnp.float32), offset=jnp.asarray(TARGET_RANGES.mean(1).astype(np.float32))
    )


def fit_pose_map(positions, lo_pct: float = 1.0, hi_pct: float = 99.0) -> base.PoseMap:
    """Fit the per-dimension affine map from recorded pose units to joint coordinates (ours).

    Each recorded dim's [lo_pct, hi_pct] percentile interval (over training sessions) is mapped onto
    ``TARGET_RANGES`` (slides: the front-view box; roll, pinch, scoop: the middle 90 %; thumb +-1 rad). Roll keeps radians
    (scale 1) when the recorded interval fits the target sub-range: unchanged when already inside it,
    otherwise shifted to the sub-range centre. A constant dim maps its median to the sub-range
    centre with scale 1.

    Args:
      positions: float [n, 7] recorded poses (tx, ty, tz, rx, g1, g2, g3); NaN rows are ignored.
    Returns:
      PoseMap(scale [7], offset [7]) with joint = scale * pose + offset (then clipped).
    """
    x = np.asarray(positions, np.float64)
    if x.ndim != 2 or x.shape[1] != 7:
        raise ValueError(f"expected positions [n, 7] (tx, ty, tz, rx, g1, g2, g3), got shape {x.shape}")
    x = x[np.all(np.isfinite(x), 1)]
    if x.shape[0] < 2:
        raise ValueError(f"expected at least 2 finite pose rows to fit the pose map, got {x.shape[0]}")
    p_lo, p_hi = np.percentile(x, lo_pct, 0), np.percentile(x, hi_pct, 0)
    med = np.median(x, 0)
    t_lo, t_hi = TARGET_RANGES[:, 0], TARGET_RANGES[:, 1]
    centre = (t_lo + t_hi) / 2
    scale, offset = np.ones(7), np.zeros(7)
    for i in range(7):
        span = p_hi[i] - p_lo[i]
        if span < 1e-6:
            scale[i], offset[i] = 1.0, centre[i] - med[i]
        elif i == 3 and span <= t_hi[i] - t_lo[i]:
            inside = p_lo[i] >= t_lo[i] and p_hi[i] <= t_hi[i]
            scale[i], offset[i] = 1.0, 0.0 if inside else centre[i] - (p_lo[i] + p_hi[i]) / 2
        else:
            scale[i] = (t_hi[i] - t_lo[i]) / span
            offset[i] = t_lo[i] - scale[i] * p_lo[i]
    return base.PoseMap(scale=jnp.asarray(scale, jnp.float32), offset=jnp.asarray(offset, jnp.float32))


def slides_out_of_view(slides, margin: float = 0.02) -> str | None:
    """Why states with these slide joints [n, 3] (metres) leave the front camera's view — their 1st..99th
    percentiles reach more than ``margin`` past the slides' ``TARGET_RANGES`` box — or None when they stay in it."""
    lo, hi = np.percentile(slides, 1, 0), np.percentile(slides, 99, 0)
    box = TARGET_RANGES[:3]
    if np.any(lo < box[:, 0] - margin) or np.any(hi > box[:, 1] + margin):
        return (f"its training states put the hand outside the front camera's view (slides' 1st-99th percentiles "
                f"{np.round(lo.astype(float), 2).tolist()} .. {np.round(hi.astype(float), 2).tolist()} m, outside "
                f"the front-view box {box.tolist()})")
    return None
