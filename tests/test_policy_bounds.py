"""The pure-JAX policies' normalisation (``policy.Bounds``) is OpenVLA-OFT's bounds_q99, as in ``data.normalize``."""

import jax.numpy as jnp
import numpy as np

from brainvla_jax.data.normalize import normalize_bounds_q99, unnormalize_bounds_q99
from brainvla_jax.policy import Bounds


def test_policy_bounds_equal_bounds_q99_inside_and_outside_the_range():
    rng = np.random.default_rng(0)
    q01 = rng.normal(size=5).astype(np.float32)
    q99 = q01 + rng.uniform(0.5, 2.0, size=5).astype(np.float32)
    x = q01 + (q99 - q01) * rng.uniform(-1.0, 2.0, size=(64, 5)).astype(np.float32)  # a third beyond the bounds
    b = Bounds(jnp.asarray(q01), jnp.asarray(q99))
    ref = normalize_bounds_q99(x.astype(np.float64), q01.astype(np.float64), q99.astype(np.float64))
    got = np.asarray(b.normalize(jnp.asarray(x)))
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert got.min() == -1.0 and got.max() == 1.0  # clipped like OpenVLA's
    xn = rng.uniform(-1, 1, size=(64, 5)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(b.unnormalize(jnp.asarray(xn))),
                               unnormalize_bounds_q99(xn.astype(np.float64), q01.astype(np.float64),
                                                      q99.astype(np.float64)), rtol=1e-5, atol=1e-5)
