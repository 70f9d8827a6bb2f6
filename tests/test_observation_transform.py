"""The observation transform's sparse resampling is the dense antialiased bilinear ``jax.image.resize``
(the paper's crop + resize), to float32 rounding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brainvla_jax.envs import render as R


@pytest.mark.parametrize("size,out", [(256, 224), (128, 112), (256, 256), (64, 224)])
def test_sparse_resample_equals_dense_resize(size, out):
    x = jnp.asarray(np.random.default_rng(size + out).integers(0, 256, (3, size, size, 3)), jnp.uint8)
    side = R.crop_side(size)
    off = (size - side) // 2
    crop = x[..., off:off + side, off:off + side, :].astype(jnp.float32)
    ref = jax.image.resize(crop, (3, out, out, 3), method="bilinear", antialias=True)
    ref = np.asarray(jnp.round(jnp.clip(ref, 0, 255))).astype(np.int32)
    got = np.asarray(R.observation_transform(x, out_size=out)).astype(np.int32)
    d = np.abs(ref - got)
    assert d.max() <= 1 and (d > 0).mean() < 1e-4  # only exact .5 ties may round the other way


def test_resample_taps_are_the_dense_weights():
    idx, w = R._resample_taps(243, 224)
    dense = np.asarray(jax.image.resize(jnp.eye(243), (224, 243), method="bilinear", antialias=True))
    rebuilt = np.zeros_like(dense)
    np.put_along_axis(rebuilt, idx, w, 1)
    np.testing.assert_allclose(rebuilt, dense, atol=1e-5)  # float32 rounding of two evaluations
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)
    assert idx.shape[1] <= 3
