"""RTRL (eqs. 13-14) vs BPTT vs central finite differences; the dynamic Jacobian vs jax.jacrev."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, flat, tree_allclose
from jax.flatten_util import ravel_pytree

from jaxdrn import DRN, jacobian, loss_and_grad

CONFIGS = [
    dict(),
    dict(n_in=2, n_out=2),
    dict(n_in=2, n_out=3, input_delays=(0, 2), feedback_delays=(1, 3, 4)),
    dict(input_scaling=(0.2, 1.5), output_scaling=(0.1, 3.0)),
]


def _problem(cfg, seed, q=30):
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    model = DRN(5, key=keys[0], **cfg)
    u = jax.random.normal(keys[1], (q, model.n_in))
    y = jax.random.normal(keys[2], (q, model.n_out))
    return model, u, y


@pytest.mark.parametrize("cfg", CONFIGS)
@pytest.mark.parametrize("seed", [0, 1])
def test_rtrl_bptt_finite_differences(cfg, seed):
    model, u, y = _problem(cfg, seed)
    # the autodiff-based RTRL variants compile slowly: check them on two configurations
    methods = ("rtrl", "vjp", "jvp", "bptt") if cfg in CONFIGS[1:3] else ("rtrl", "bptt")
    results = {m: loss_and_grad(model, u, y, gradient=m) for m in methods}
    f_ref, g_ref = results["bptt"]
    for f, g in results.values():
        assert abs(float(f) - float(f_ref)) < 1e-10
        assert tree_allclose(g, g_ref, rtol=1e-10, atol=1e-10)
    assert isinstance(g_ref, DRN) and g_ref.w1.shape == model.w1.shape
    x, unravel = ravel_pytree(model)
    sse = jax.jit(lambda xx: jnp.sum((unravel(xx)(u).reshape(y.shape) - y) ** 2))
    assert np.isclose(sse(x), f_ref, rtol=1e-12)  # F is eq. (12) on the closed-loop output
    fd = central_difference(lambda xx: sse(jnp.asarray(xx)), x)
    np.testing.assert_allclose(flat(results["rtrl"][1]), fd, rtol=1e-6, atol=1e-6)


def test_several_experiments_sum():
    model, u, y = _problem({}, 3)
    u2, y2 = u[:17] * 0.5, y[:17]
    f, g = loss_and_grad(model, [u, u2], [y, y2], gradient="rtrl")
    fa, ga = loss_and_grad(model, u, y)
    fb, gb = loss_and_grad(model, u2, y2)
    assert np.isclose(f, fa + fb, rtol=1e-12)
    assert tree_allclose(g, jax.tree_util.tree_map(jnp.add, ga, gb))
    fbp, gbp = loss_and_grad(model, [u, u2], [y, y2], gradient="bptt")
    assert tree_allclose(g, gbp, rtol=1e-10)


@pytest.mark.parametrize("cfg", CONFIGS[:3])
def test_jacobian_vs_jacrev(cfg):
    model, u, _ = _problem(cfg, 5, q=20)
    x, unravel = ravel_pytree(model)
    ref = jax.jit(jax.jacrev(lambda xx: unravel(xx)(u)))(x)
    for g in ("rtrl", "vjp", "jvp"):
        jac = jacobian(model, u, gradient=g)
        assert jac.shape == ref.shape
        np.testing.assert_allclose(jac, ref, rtol=1e-10, atol=1e-12)
    # the older keyword, with its own name for the hand-derived derivatives
    np.testing.assert_array_equal(jacobian(model, u, sensitivity="structured"), jacobian(model, u))


def test_vmap_grad_equals_per_member_and_jit():
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    models = eqx.filter_vmap(lambda k: DRN(4, key=k))(keys)
    u = jnp.sin(jnp.arange(25) * 0.3)
    y = jnp.cos(jnp.arange(25) * 0.2)
    for method in ("rtrl", "bptt"):
        per_member = lambda m, method=method: loss_and_grad(m, u, y, gradient=method)
        fs, gs = eqx.filter_jit(eqx.filter_vmap(per_member))(models)
        for i, k in enumerate(keys):
            f, g = loss_and_grad(DRN(4, key=k), u, y, gradient=method)
            assert np.isclose(fs[i], f, rtol=1e-12)
            assert tree_allclose(jax.tree_util.tree_map(lambda a, i=i: a[i], gs), g)


def test_no_retrace_and_float32():
    from jaxdrn import _grad

    model, u, y = _problem({}, 0)
    loss_and_grad(model, u, y)
    before = _grad._loss_and_grad._cached._cache_size()
    loss_and_grad(model, u + 1.0, y)
    loss_and_grad(eqx.tree_at(lambda m: m.b2, model, model.b2 + 1), u, y)
    assert _grad._loss_and_grad._cached._cache_size() == before
    m32 = DRN(5, key=jax.random.PRNGKey(0), dtype=jnp.float32)
    f32, g32 = loss_and_grad(m32, u.astype(jnp.float32), y.astype(jnp.float32))
    assert f32.dtype == jnp.float32 and g32.w1.dtype == jnp.float32
    f64, g64 = loss_and_grad(jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), m32), u, y)
    np.testing.assert_allclose(flat(g32), flat(g64), rtol=1e-3, atol=1e-3)


def test_bad_input():
    model, u, y = _problem({}, 0)
    with pytest.raises(ValueError, match="gradient"):
        loss_and_grad(model, u, y, gradient="newton")
    with pytest.raises(ValueError, match="method"):  # the older name is checked as itself
        loss_and_grad(model, u, y, method="newton")
    with pytest.raises(TypeError, match="gradient"):
        loss_and_grad(model, u, y, gradient="rtrl", method="bptt")
    f_old, g_old = loss_and_grad(model, u, y, method="bptt")
    f_new, g_new = loss_and_grad(model, u, y, gradient="bptt")
    assert f_old == f_new and tree_allclose(g_old, g_new, rtol=0, atol=0)
    with pytest.raises(ValueError, match="same length"):
        loss_and_grad(model, u, y[:-1])
    yb = np.array(y)
    yb[3, 0] = np.inf
    with pytest.raises(ValueError, match=r"y\[3, 0\] is \+inf"):
        loss_and_grad(model, u, yb)
    with pytest.raises(TypeError, match="lists"):
        loss_and_grad(model, [u], y)
    with pytest.raises(ValueError, match="experiments"):
        loss_and_grad(model, [u, u], [y])
    with pytest.raises(ValueError, match="sensitivity"):
        jacobian(model, u, sensitivity="fd")
    with pytest.raises(ValueError, match="gradient"):
        jacobian(model, u, gradient="bptt")


def test_ensemble_loss_and_grad_blocked_equals_vmap():
    from jaxdrn import ensemble_loss_and_grad, init_ensemble

    models = init_ensemble(jax.random.split(jax.random.PRNGKey(3), 6), 4)
    u = jnp.sin(jnp.arange(25) * 0.3)
    y = jnp.cos(jnp.arange(25) * 0.2)
    f_ref, g_ref = eqx.filter_vmap(lambda m: loss_and_grad(m, u, y))(models)
    for block in (2, 256):
        f, g = ensemble_loss_and_grad(models, u, y, block=block)
        np.testing.assert_allclose(f, f_ref, rtol=1e-12)
        assert tree_allclose(g, g_ref, rtol=1e-10, atol=1e-12)
    with pytest.raises(TypeError, match="leading member axis"):
        ensemble_loss_and_grad(DRN(4, key=jax.random.PRNGKey(0)), u, y)
    with pytest.raises(ValueError, match="block"):
        ensemble_loss_and_grad(models, u, y, block=0)


def test_rtrl_gradient_is_differentiable():
    # loss_and_grad stays an ordinary JAX function: jax.jvp of the RTRL gradient (a Hessian-
    # vector product) matches central differences of the gradient itself (float64)
    model = DRN(3, key=jax.random.key(4))
    u = jnp.sin(0.1 * jnp.arange(60.0))
    y = jnp.cos(0.1 * jnp.arange(60.0))
    x, unravel = ravel_pytree(model)
    grad = lambda v: ravel_pytree(loss_and_grad(unravel(v), u, y, gradient="rtrl")[1])[0]
    direction = jax.random.normal(jax.random.key(5), x.shape)
    hvp = jax.jvp(grad, (x,), (direction,))[1]
    h = 1e-5
    fd = (grad(x + h * direction) - grad(x - h * direction)) / (2 * h)
    np.testing.assert_allclose(hvp, fd, rtol=1e-6, atol=1e-6 * float(jnp.max(jnp.abs(hvp))))
