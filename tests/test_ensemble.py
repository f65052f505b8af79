"""fit_ensemble: equals separate fits, variants, a diverging member does not spoil the others."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import tree_allclose

from jaxdrn import DRN, LevenbergMarquardt, Stopping, fit, fit_ensemble, init_ensemble

TRUE = DRN(3, key=jax.random.PRNGKey(5))
U = jax.random.uniform(jax.random.PRNGKey(2), (100,), minval=-1, maxval=1)
Y = TRUE(U)
UV = jax.random.uniform(jax.random.PRNGKey(3), (50,), minval=-1, maxval=1)
YV = TRUE(UV)
KEYS = jax.random.split(jax.random.PRNGKey(0), 3)


def _pick(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_equals_separate_fits(method):
    opt = LevenbergMarquardt() if method == "lm" else optax.adam(1e-2)
    kw = dict(optimiser=opt, stopping=Stopping(epochs=15), validation=(UV, YV))
    ens = fit_ensemble(init_ensemble(KEYS, 3), U, Y, **kw)
    assert ens.models.w1.shape == (3, 3, 2) and len(ens.stop_reasons) == 3
    # Batched and unbatched kernels round differently; LM's damped normal equations amplify
    # that by their condition number, so LM agrees to ~1e-7 relative, adam to ~1e-12.
    rtol = 1e-6 if method == "lm" else 1e-9
    for i, key in enumerate(KEYS):
        one = fit(DRN(3, key=key), U, Y, **kw)
        mem = ens.member(i)
        assert mem.stop_reason == one.stop_reason and mem.best_epoch == one.best_epoch
        np.testing.assert_allclose(mem.history["loss"], one.history["loss"], rtol=rtol)
        np.testing.assert_allclose(mem.history["val_loss"], one.history["val_loss"], rtol=rtol)
        assert tree_allclose(mem.model, one.model, rtol=rtol, atol=1e-8)
    assert ens.best == int(np.argmin(ens.best_val))
    if method == "adam":  # members run block by block give the same result
        keys = jnp.concatenate([KEYS, KEYS])
        blocked = fit_ensemble(init_ensemble(keys, 3), U, Y, block=2, **kw)
        np.testing.assert_allclose(blocked.history["loss"][3:], ens.history["loss"], rtol=1e-12)
    assert tree_allclose(ens.best_model, _pick(ens.models, ens.best))


def test_diverging_member_is_masked():
    models = init_ensemble(KEYS, 3)
    models = eqx.tree_at(lambda m: m.w2, models, models.w2.at[1].multiply(1e200))
    gd = dict(optimiser=optax.sgd(1e-3), stopping=Stopping(epochs=20))
    ens = fit_ensemble(models, U, Y, **gd)
    assert ens.diverged.tolist() == [False, True, False]
    assert ens.stop_reasons[1] == "non-finite loss" and ens.best != 1
    for i in (0, 2):
        one = fit(DRN(3, key=KEYS[i]), U, Y, **gd)
        np.testing.assert_allclose(ens.member(i).history["loss"], one.history["loss"], rtol=1e-9)
    assert np.isnan(ens.history["loss"][1, 1:]).all()


def test_variants_grid():
    uv2, yv2 = U[:70] * 0.8, TRUE(U[:70] * 0.8) * 1.2
    kw = dict(optimiser=optax.adam(1e-2), stopping=Stopping(epochs=6))
    ens = fit_ensemble(
        init_ensemble(KEYS[:2], 3), [U, uv2], [Y, yv2], variants=True,
        validation=[(UV, YV), (UV, YV * 1.2)], **kw,
    )  # fmt: skip
    assert ens.variant.tolist() == [0, 0, 1, 1] and ens.init.tolist() == [0, 1, 0, 1]
    one = fit(DRN(3, key=KEYS[1]), uv2, yv2, validation=(UV, YV * 1.2), **kw)
    np.testing.assert_allclose(ens.member(3).history["loss"], one.history["loss"], rtol=1e-9)
    assert tree_allclose(_pick(ens.models, 3), one.model, rtol=1e-9, atol=1e-10)


def test_bad_input():
    with pytest.raises(TypeError, match="models"):
        fit_ensemble(DRN(3, key=KEYS[0]), U, Y)
    with pytest.raises(ValueError, match="keys"):
        init_ensemble(jnp.zeros((0, 2), jnp.uint32))
    with pytest.raises(TypeError, match="variants"):
        fit_ensemble(init_ensemble(KEYS, 3), U, Y, variants=True)
    with pytest.raises(ValueError, match="validation"):
        fit_ensemble(init_ensemble(KEYS, 3), [U], [Y], variants=True, validation=(UV, YV))
    with pytest.raises(ValueError, match="epochs"):
        fit_ensemble([DRN(3, key=k) for k in KEYS], U, Y, epochs=-1)
    with pytest.raises(TypeError, match="stopping"):
        fit_ensemble(init_ensemble(KEYS, 3), U, Y, stopping=Stopping(), epochs=3)


def test_default_block_follows_the_kernel():
    # train_ensemble's block when none is given: 64 for LM; all members (up to 4096) in one
    # block for first-order epochs that run the native lane kernel (RTRL or BPTT); else 256
    from jaxdrn import _native
    from jaxdrn._members import _auto_block
    from jaxdrn._plan import make_plan
    from jaxdrn._problem import AbstractProblem
    from jaxdrn._train import DRNProblem

    adam = make_plan(optax.adam(1e-2), Stopping(epochs=2), False, jnp.float64)[0]
    lm = make_plan(LevenbergMarquardt(), Stopping(epochs=2), False, jnp.float64)[0]
    drn = DRNProblem(DRN(3, key=KEYS[0]), "rtrl")
    native = _native.usable(jnp.float64)
    assert drn.native_lanes(jnp.float64) == native
    assert _auto_block(drn, adam, 1000, jnp.float64, None) == (1000 if native else 256)
    assert _auto_block(drn, adam, 10000, jnp.float64, None) == (4096 if native else 256)
    assert _auto_block(drn, adam, 10, jnp.float64, None) == 256
    assert _auto_block(drn, lm, 1000, jnp.float64, None) == 64
    # BPTT runs in the kernel's lanes too (its reverse mode); the other RTRL variants do not
    bptt = DRNProblem(DRN(3, key=KEYS[0]), "bptt")
    assert _auto_block(bptt, adam, 1000, jnp.float64, None) == (1000 if native else 256)
    vjp = DRNProblem(DRN(3, key=KEYS[0]), "vjp")
    assert _auto_block(vjp, adam, 1000, jnp.float64, None) == 256
    assert not AbstractProblem.native_lanes(drn, jnp.float64)  # the default for other problems


def test_default_block_gives_the_blocked_results():
    # 300 members: one block by default where the kernel runs, two of 150 with block=256; the
    # members are independent lanes either way, so the results agree bit for bit
    keys = jax.random.split(jax.random.key(5), 300)
    kw = dict(method="adam", epochs=3, learning_rate=1e-2)
    a = fit_ensemble(init_ensemble(keys, 3), U, Y, **kw)
    b = fit_ensemble(init_ensemble(keys, 3), U, Y, block=256, **kw)
    np.testing.assert_array_equal(a.history["loss"], b.history["loss"])
    leaves = jax.tree_util.tree_leaves
    assert all(
        bool(jnp.array_equal(x, z)) for x, z in zip(leaves(a.models), leaves(b.models), strict=True)
    )
