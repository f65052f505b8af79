"""OnlineRLS with a per-parameter initial covariance: a zero holds that parameter fixed."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import jaxdrn as jd


def _output_layer_only(model, value):
    ones = jax.tree_util.tree_map(jnp.ones_like, model)
    mask = eqx.tree_at(lambda m: (m.w1, m.w3, m.b1), ones, replace_fn=jnp.zeros_like)
    return value * np.asarray(ravel_pytree(mask)[0])


def test_a_zero_initial_covariance_holds_a_parameter():
    model = jd.DRN(3, key=jax.random.PRNGKey(0), output_scaling=(0.1, 2.0))
    u = jnp.repeat(jax.random.uniform(jax.random.PRNGKey(1), (8,), minval=-1, maxval=1), 5)
    y = jd.DRN(3, key=jax.random.PRNGKey(2))(u)
    p0 = _output_layer_only(model, 0.5)
    off = jd.Safeguards(max_sensitivity=None, max_step=None, max_cov=None)
    rule = jd.OnlineRLS(0.99, init_cov=p0, safeguards=off)
    result = jd.fit_online(model, u, y, rule=rule)
    x0, x1 = ravel_pytree(model)[0], ravel_pytree(result.model)[0]
    held = p0 == 0
    assert np.array_equal(x1[held], x0[held])
    assert np.all(x1[~held] != x0[~held])
    cov = np.asarray(result.state.cov)
    assert np.all(cov[held] == 0) and np.all(cov[:, held] == 0)
    # the first update by hand: P0 = diag(p0), no history, psi = dc(0)/dx in physical units
    x, unravel = ravel_pytree(model)
    psi = np.asarray(jax.jacfwd(lambda v: unravel(v)(u[:1])[0])(x))
    e = float(y[0] - model(u[:1])[0])
    gain = p0 * psi / (0.99 + psi @ (p0 * psi))
    first = jd.fit_online(model, u[:1], y[:1], rule=rule)
    assert np.allclose(ravel_pytree(first.model)[0], x + gain * e, rtol=1e-12, atol=1e-14)
    assert np.isclose(
        result.history["cov_trace"][0], np.sum(np.asarray(first.state.cov).diagonal())
    )


def test_bad_per_parameter_covariance_is_named():
    model = jd.DRN(2, key=jax.random.PRNGKey(0))
    u = jnp.zeros(5)
    with pytest.raises(ValueError, match="init_cov"):
        jd.fit_online(model, u, u, rule=jd.OnlineRLS(0.9, init_cov=np.ones(3)))
    with pytest.raises(ValueError, match="init_cov"):
        jd.OnlineRLS(0.9, init_cov=-np.ones(model.n_params))
    with pytest.raises(ValueError, match="init_cov"):
        jd.OnlineRLS(0.9, init_cov=np.zeros(model.n_params))
    with pytest.raises(ValueError, match="init_cov"):
        jd.OnlineRLS(0.9, init_cov=np.ones((2, 2)))
