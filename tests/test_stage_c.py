"""Stage C as the pipeline runs it: the step ``stages.encoder.stage_c`` builds (its real encoder, its real
multi-positive alignment loss, its λ) is checked against finite differences of L_action + λ·L_align, and it
lowers the loss over a few steps on a debug-store batch.

The step is captured from inside ``stages.encoder.stage_c`` (a spy around ``vla_bridge.train.make_stage_c_step``
records what the pipeline passes and the first batch it feeds), so the test sees exactly what production runs.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from brainvla_jax.config import get_pipeline
from brainvla_jax.stages import encoder as encoder_stage

LAMBDA = 1.0  # large enough that the alignment term is far above float32 finite-difference noise


@pytest.fixture(scope="module")
def captured(debug_stores, debug_policy_m2, tmp_path_factory):
    import vla_bridge.train as vt

    real = vt.make_stage_c_step
    got = {}

    def spy(enc_apply, align_fn, tx, policy, lambda_align=0.01):
        got.update(enc_apply=enc_apply, align_fn=align_fn, tx=tx, policy=policy, lam=lambda_align)
        step = real(enc_apply, align_fn, tx, policy, lambda_align=lambda_align)

        def recording(params, opt_state, batch):
            if "batch" not in got:
                got.update(params=params, opt_state=opt_state, batch=batch)
            out = step(params, opt_state, batch)
            got.setdefault("metrics", out[2])
            return out

        return recording

    cfg = dataclasses.replace(get_pipeline("debug-d2"), lambda_align=LAMBDA)
    mp = pytest.MonkeyPatch()
    mp.setattr(vt, "make_stage_c_step", spy)
    try:
        encoder_stage.stage_c(cfg, debug_stores["m2"], tmp_path_factory.mktemp("stage_c") / "enc", debug_policy_m2,
                         objective="both", steps=1, progress=False)
    finally:
        mp.undo()
    got["real"] = real
    return got


def _losses(c, params):
    """(L_action, L_align) of the captured batch, computed outside the step (torch forward + JAX loss)."""
    b, pol = c["batch"], c["policy"]
    enc_batch = {k: v for k, v in b.items() if k not in ("images", "proprio", "actions")}
    z = c["enc_apply"](params, enc_batch)
    la, _ = pol.action_loss_and_grad(z, b["images"], pol.normalize_proprio(b["proprio"]),
                                     pol.normalize_actions(b["actions"]))
    return float(la), float(c["align_fn"](params, z, enc_batch))


def test_stage_c_step_as_run_matches_finite_differences(captured):
    c = captured
    assert c["lam"] == LAMBDA  # the pipeline passes the config's λ for objective "both"
    params = c["params"]
    la, lal = _losses(c, params)
    m = c["metrics"]
    assert m["action_loss"] == pytest.approx(la, rel=1e-5) and m["align_loss"] == pytest.approx(lal, rel=1e-5)
    assert m["loss"] == pytest.approx(la + LAMBDA * lal, rel=1e-5)
    # the gradient of the step (read off an SGD(1) update) against central differences of L_action + λ L_align
    sgd = optax.sgd(1.0)
    step = c["real"](c["enc_apply"], c["align_fn"], sgd, c["policy"], lambda_align=c["lam"])
    new, _, _ = step(params, sgd.init(params), c["batch"])
    grads = jax.tree.map(lambda a, b: np.asarray(a, np.float64) - np.asarray(b, np.float64), params, new)
    rng = np.random.default_rng(0)
    h = 1e-3
    for _ in range(3):
        v = jax.tree.map(lambda a: rng.normal(size=a.shape).astype(np.float32), params)
        norm = np.sqrt(sum(float((x ** 2).sum()) for x in jax.tree.leaves(v)))
        v = jax.tree.map(lambda a: a / norm, v)
        plus = jax.tree.map(lambda a, b: a + h * b, params, v)
        minus = jax.tree.map(lambda a, b: a - h * b, params, v)
        (ap, gp), (am, gm) = _losses(c, plus), _losses(c, minus)
        fd_action, fd_align = (ap - am) / (2 * h), (gp - gm) / (2 * h)
        fd = fd_action + LAMBDA * fd_align
        dd = sum(float((g * vv).sum()) for g, vv in zip(jax.tree.leaves(grads), jax.tree.leaves(v)))
        tol = 5e-4 + 0.02 * abs(fd)
        assert abs(fd - dd) <= tol, (fd, dd, fd_action, fd_align)
        # both terms are visible at this tolerance: dropping either one would fail the check above (|term| > tol
        # is exactly that condition; the alignment term is kept at a 3x margin, the action term - smaller since
        # the tiny/debug recipe's MSE objective - at the condition itself; directions are fixed by the seed)
        assert abs(LAMBDA * fd_align) > 3 * tol and abs(fd_action) > tol, (fd_action, fd_align, tol)


def test_stage_c_step_as_run_lowers_the_loss(captured):
    c = captured
    step = c["real"](c["enc_apply"], c["align_fn"], c["tx"], c["policy"], lambda_align=c["lam"])
    params, opt_state = c["params"], c["opt_state"]
    losses = []
    for _ in range(6):
        params, opt_state, m = step(params, opt_state, c["batch"])
        losses.append(m["loss"])
    assert np.all(np.isfinite(losses))
    assert losses[-1] < losses[0] * 0.99, losses
