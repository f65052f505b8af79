"""The lane-layout ensemble RTRL gradient (jaxdrn._rtrl_lanes) against per-member loss_and_grad,
and the streamed RTRL of loss_and_grad keeping its compiled temporaries flat in Q."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

from jaxdrn import DRN, ensemble_loss_and_grad, loss_and_grad

CONFIGS = [
    dict(),
    dict(input_scaling=(0.2, 1.5), output_scaling=(0.1, 3.0)),
    dict(n_in=2, input_delays=(0, 2), feedback_delays=(1, 3, 4)),
]


def _members(cfg, k, q=25, seed=0, dtype=jnp.float64):
    """k random members of one configuration (weights drawn on the host: no per-member tracing)."""
    rng = np.random.default_rng(seed)
    template = DRN(4, key=jax.random.PRNGKey(seed), dtype=dtype, **cfg)
    draw = lambda a: jnp.asarray(rng.uniform(-0.8, 0.8, (k,) + a.shape), dtype)
    models = jax.tree_util.tree_map(draw, template)
    u = jnp.asarray(rng.normal(size=(q, template.n_in)), dtype)
    y = jnp.asarray(rng.normal(size=(q,)), dtype)
    return models, u, y


def _per_member(models, u, y):
    # vmap(loss_and_grad) is the one-network RTRL per member (one compile for all of them)
    return jax.vmap(lambda mm: loss_and_grad(mm, u, y))(models)


@pytest.mark.parametrize("cfg", CONFIGS)
def test_lanes_equal_per_member(cfg):
    # K = 7 with chunks of 3: the last chunk is padded (and cut off again)
    models, u, y = _members(cfg, 7)
    if not cfg:  # two experiments of different lengths, F summed over them
        u, y = [u, u[:11] * 0.5], [y, y[:11]]
    f_ref, g_ref = _per_member(models, u, y)
    f, g = ensemble_loss_and_grad(models, u, y, chunk=3, unroll=2)
    np.testing.assert_allclose(f, f_ref, rtol=1e-10)
    assert tree_allclose(g, g_ref, rtol=1e-10, atol=1e-12)


def test_lanes_float32():
    models, u, y = _members({}, 4, seed=3, dtype=jnp.float32)
    f, g = ensemble_loss_and_grad(models, u, y, chunk=3)
    f_v, g_v = _per_member(models, u, y)
    assert f.dtype == jnp.float32 and g.w1.dtype == jnp.float32
    np.testing.assert_allclose(f, f_v, rtol=1e-4)
    assert tree_allclose(g, g_v, rtol=1e-3, atol=1e-4)


def test_rtrl_temp_memory_flat_in_q():
    model = DRN(5, key=jax.random.PRNGKey(0), input_scaling=(0.1, 2.0), output_scaling=(0.2, 3.0))

    def temp(q, method):
        u, y = jnp.zeros(q), jnp.zeros(q)
        f = jax.jit(lambda mm, u, y: loss_and_grad(mm, u, y, gradient=method))
        return f.lower(model, u, y).compile().memory_analysis().temp_size_in_bytes

    # the data are arguments; RTRL builds nothing of length Q from them (BPTT must store the
    # rollout: benchmarks/rtrl_vs_bptt.py measures both)
    assert temp(100_000, "rtrl") <= 2 * temp(1000, "rtrl")
