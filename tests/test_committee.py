"""A committee of DRNs: the mean of the members' own runs (`committee_predict`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

import jaxdrn as jd


def _members(k=3):
    return jd.init_ensemble(jax.random.split(jax.random.key(0), k), 4, input_scaling=(0.0, 2.0))


def test_committee_is_the_mean_of_each_members_own_run():
    models = _members(3)
    u = jnp.sin(jnp.linspace(0.0, 12.0, 80))
    pick = lambda i: jax.tree_util.tree_map(lambda a: a[i], models)
    runs = [pick(i)(u) for i in range(3)]
    got = jd.committee_predict(models, u)
    assert got.shape == (80,)
    assert tree_allclose(got, sum(runs) / 3)
    # a free run feeds each member its own outputs: not the run of the weight-averaged network
    mean_net = jax.tree_util.tree_map(lambda a: jnp.mean(a, 0), models)
    assert not tree_allclose(got, mean_net(u), rtol=1e-3, atol=1e-6)
    # one member is that network
    one = jax.tree_util.tree_map(lambda a: a[1:2], models)
    assert tree_allclose(jd.committee_predict(one, u), runs[1])


def test_committee_series_parallel_and_saved_stack(tmp_path):
    models = _members(2)
    u = jnp.cos(jnp.linspace(0.0, 6.0, 40))
    y = 0.3 * jnp.tanh(u)
    pick = lambda i: jax.tree_util.tree_map(lambda a: a[i], models)
    sp = [pick(i)(u, y=y, mode="series-parallel") for i in range(2)]
    assert tree_allclose(jd.committee_predict(models, u, y=y, mode="series-parallel"), sum(sp) / 2)
    jd.save_model(tmp_path / "c.eqx", models)
    loaded = jd.load_model(tmp_path / "c.eqx")
    assert np.array_equal(jd.committee_predict(loaded, u), jd.committee_predict(models, u))


def test_committee_bad_input():
    models = _members(2)
    u = jnp.zeros(10)
    with pytest.raises(TypeError, match="models"):
        jd.committee_predict(jax.tree_util.tree_map(lambda a: a[0], models), u)
    with pytest.raises(ValueError, match="mode"):
        jd.committee_predict(models, u, mode="open")
    with pytest.raises(ValueError, match="`y`"):
        jd.committee_predict(models, u, mode="series-parallel")
    with pytest.raises(TypeError, match="u_init"):
        jd.committee_predict(models, u, u_inits=None)
