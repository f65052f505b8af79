"""The DRN of eqs. (9)-(11): paper tables, a NumPy reference loop, modes, shapes and bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxdrn
from jaxdrn import DRN, paper_drn


def numpy_drn(model, u, y_init=None, u_init=None, teacher=None):
    """Plain loop over eqs. (9)-(11) with explicit dictionaries of past values."""
    w1, w3, b1 = (np.asarray(a) for a in (model.w1, model.w3, model.b1))
    w2 = np.asarray(model.w2).reshape(model.n_out, model.hidden)
    b2 = np.asarray(model.b2).reshape(model.n_out)
    u = np.asarray(u, dtype=np.float64).reshape(len(u), model.n_in)
    past_p = {-k: np.zeros(model.n_in) for k in range(1, model.max_input_delay + 1)}
    past_c = {-k: np.zeros(model.n_out) for k in range(1, model.max_feedback_delay + 1)}
    if u_init is not None:
        for k in range(1, model.max_input_delay + 1):
            past_p[-k] = np.asarray(u_init).reshape(-1, model.n_in)[k - 1]
    if y_init is not None:
        for k in range(1, model.max_feedback_delay + 1):
            past_c[-k] = np.asarray(y_init).reshape(-1, model.n_out)[k - 1]
    out = []
    for t in range(len(u)):
        p = {**past_p, **{s: u[s] for s in range(t + 1)}}
        fed = past_c if teacher is None else {**past_c, **{s: teacher[s] for s in range(t)}}
        cs = {**fed, **{s: out[s] for s in range(t)}} if teacher is None else fed
        n = b1.copy()
        for k, d in enumerate(model.input_delays):
            for i in range(model.n_in):
                n += w1[:, k * model.n_in + i] * p[t - d][i]
        for k, d in enumerate(model.feedback_delays):
            for o in range(model.n_out):
                n += w3[:, k * model.n_out + o] * cs[t - d][o]
        y = (np.exp(n) - np.exp(-n)) / (np.exp(n) + np.exp(-n))  # eq. (10)
        out.append(w2 @ y + b2)  # eq. (9)
    out = np.asarray(out)
    return out[:, 0] if model.n_out == 1 else out


def test_paper_tables_as_printed():
    m1, m2 = paper_drn(1), paper_drn(2)
    assert m1.w1.shape == (10, 2) and m1.w3.shape == (10, 2) and m1.b2.shape == ()
    assert float(m1.b2) == 0.2658 and float(m2.b2) == 0.4903
    assert np.allclose(m1.w1[0], [0.6756, -0.6968]) and np.allclose(m1.w3[0], [1.2764, -1.3655])
    assert float(m1.b1[0]) == 8.3455 and float(m1.w2[9]) == -2.9235
    assert float(m2.w2[7]) == 0.06206 and float(m2.w3[9, 0]) == 2.2001
    assert m1.input_scaling is None and m1.output_scaling is None
    with pytest.raises(ValueError, match="which"):
        paper_drn(3)


CONFIGS = [
    dict(),
    dict(n_in=2, n_out=2),
    dict(n_in=2, n_out=1, input_delays=(0, 2, 3), feedback_delays=(1, 3)),
    dict(input_scaling=(0.3, 2.0), output_scaling=(-0.5, 4.0)),
]


@pytest.mark.parametrize("cfg", CONFIGS)
def test_closed_loop_matches_numpy_loop(cfg):
    model = DRN(6, key=jax.random.PRNGKey(3), **cfg)
    u = np.asarray(jax.random.normal(jax.random.PRNGKey(4), (25, model.n_in)))
    ref_model = model
    if model.input_scaling is not None:  # reference works in normalised units
        off, sc = model.input_scaling
        u_n = (u - np.asarray(off)) / np.asarray(sc)
        oo, os_ = model.output_scaling
        ref = numpy_drn(model, u_n)
        ref = np.asarray(oo)[0] + np.asarray(os_)[0] * ref
    else:
        ref = numpy_drn(ref_model, u)
    got = model(u if model.n_in > 1 else u[:, 0])
    assert got.shape == ((25,) if model.n_out == 1 else (25, model.n_out))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_paper_network_and_initial_conditions():
    model = paper_drn(2)
    u = np.sin(np.arange(40) * 0.2)
    np.testing.assert_allclose(model(u), numpy_drn(model, u), rtol=1e-12)
    np.testing.assert_allclose(model(u[:, None]), model(u))
    yi, ui = np.array([0.3, -0.2]), np.array([0.5])
    np.testing.assert_allclose(
        model(u, y_init=yi, u_init=ui), numpy_drn(model, u, y_init=yi, u_init=ui), rtol=1e-12
    )


def test_series_parallel_is_one_step_ahead():
    model = DRN(5, key=jax.random.PRNGKey(0), n_in=2, n_out=2, feedback_delays=(1, 2, 4))
    u = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (20, 2)))
    y = np.asarray(jax.random.normal(jax.random.PRNGKey(2), (20, 2)))
    got = model(u, y=y, mode="series-parallel")
    np.testing.assert_allclose(got, numpy_drn(model, u, teacher=y), rtol=1e-12)
    # teacher-forcing with the model's own outputs reproduces the closed loop
    free = model(u)
    np.testing.assert_allclose(model(u, y=free, mode="series-parallel"), free, rtol=1e-12)


def test_jit_vmap_float32_and_no_retrace():
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    models = eqx.filter_vmap(lambda k: DRN(4, key=k))(keys)
    u = jnp.linspace(-1, 1, 30)
    out = eqx.filter_jit(eqx.filter_vmap(lambda m: m(u)))(models)
    assert out.shape == (4, 30)
    one = DRN(4, key=keys[2])
    np.testing.assert_allclose(out[2], one(u), rtol=1e-12)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(m, x):
        return m(x)

    run(one, u)
    run(one, u + 1.0)
    m32 = DRN(4, key=keys[0], dtype=jnp.float32)
    assert m32(u.astype(jnp.float32)).dtype == jnp.float32
    assert jaxdrn.paper_drn(1, dtype=jnp.float32)(u).dtype == jnp.float32


def test_bad_input():
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="hidden"):
        DRN(0, key=key)
    with pytest.raises(TypeError, match="hidden"):
        DRN(2.5, key=key)
    with pytest.raises(ValueError, match="feedback_delays"):
        DRN(3, key=key, feedback_delays=(0, 1))
    with pytest.raises(ValueError, match="input_delays"):
        DRN(3, key=key, input_delays=())
    with pytest.raises(ValueError, match="output_scaling"):
        DRN(3, key=key, output_scaling=(0.0, -1.0))
    model = DRN(3, key=key)
    u = np.zeros(10)
    u[7] = np.nan
    with pytest.raises(ValueError, match=r"u\[7, 0\] is NaN"):
        model(u)
    with pytest.raises(ValueError, match="shape"):
        model(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="empty"):
        model(np.zeros(0))
    with pytest.raises(ValueError, match="mode"):
        model(np.zeros(5), mode="open")
    with pytest.raises(ValueError, match="y_init"):
        model(np.zeros(5), y_init=np.zeros(3))
    with pytest.raises(ValueError, match="`y`"):
        model(np.zeros(5), mode="series-parallel")


@settings(max_examples=4, deadline=None)
@given(
    hidden=st.integers(1, 6),
    n_in=st.integers(1, 3),
    n_out=st.integers(1, 3),
    in_delays=st.sets(st.integers(0, 3), min_size=1, max_size=3),
    fb_delays=st.sets(st.integers(1, 4), min_size=1, max_size=3),
    seed=st.integers(0, 2**16),
)
def test_shapes_and_reference_property(hidden, n_in, n_out, in_delays, fb_delays, seed):
    model = DRN(
        hidden, key=jax.random.PRNGKey(seed), n_in=n_in, n_out=n_out,
        input_delays=tuple(in_delays), feedback_delays=tuple(fb_delays),
    )  # fmt: skip
    u = np.asarray(jax.random.normal(jax.random.PRNGKey(seed + 1), (9, n_in)))
    out = model(u)
    assert out.shape == ((9,) if n_out == 1 else (9, n_out))
    assert (
        model.n_params
        == hidden * (n_in * len(in_delays) + n_out * len(fb_delays) + 1 + n_out) + n_out
    )
    np.testing.assert_allclose(out, numpy_drn(model, u), rtol=1e-11, atol=1e-12)


def test_long_free_run_stays_finite():
    # tanh bounds every output by sum|w2| + |b2|, so a finite network cannot blow up
    u = np.asarray(jax.random.uniform(jax.random.PRNGKey(0), (100_000,), minval=-10, maxval=10))
    for which in (1, 2):
        model = paper_drn(which)
        c = np.asarray(model(u))
        bound = float(np.sum(np.abs(model.w2)) + abs(float(model.b2)))
        assert np.isfinite(c).all() and np.abs(c).max() <= bound + 1e-9
