"""`fit`, `fit_ensemble` (also with variants), `loss_and_grad`, `ensemble_loss_and_grad`, `jacobian`
and `evaluate` on `IOData` records (initial windows)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import jaxdrn
from jaxdrn._predict import initial_window, window_length

DT = 0.05


def _model(seed=1, n_in=2, n_out=2):
    return jaxdrn.DRN(
        3, key=jax.random.PRNGKey(seed), n_in=n_in, n_out=n_out, input_delays=(0, 1, 2),
        feedback_delays=(1, 2), input_scaling=(0.5, 2.0), output_scaling=(-0.3, 1.5),
    )  # fmt: skip


def _record(q=25, seed=0, dt=DT, n_in=2, n_out=2):
    rng = np.random.default_rng(seed)
    # outputs far from zero: a zero initial window would be a visibly wrong start
    y = 2.0 + rng.normal(size=(q, n_out))
    return jaxdrn.IOData(rng.normal(size=(q, n_in)), y, dt)


def _free_run_sse(model, records):
    """F of eq. (12) from `predict`'s free run (an independent route through the windows)."""
    h = window_length(model)
    return sum(
        float(np.sum((r.y[h:] - jaxdrn.predict(model, r).y) ** 2)) for r in records
    )  # fmt: skip


def test_loss_and_grad_uses_each_records_window():
    model, recs = _model(), [_record(seed=0), _record(seed=1)]
    f, g = jaxdrn.loss_and_grad(model, recs)
    assert np.isclose(float(f), _free_run_sse(model, recs), rtol=1e-10)
    # one record equals the array call with the window passed explicitly
    ui, yi, u, y = initial_window(model, recs[0])
    f0, g0 = jaxdrn.loss_and_grad(model, recs[0])
    fa, ga = jaxdrn.loss_and_grad(model, u, y, u_init=ui, y_init=yi)
    assert float(f0) == float(fa)
    assert np.array_equal(ravel_pytree(g0)[0], ravel_pytree(ga)[0])
    # and differs from the zero-initial-condition array call on the same samples
    assert not np.isclose(float(f0), float(jaxdrn.loss_and_grad(model, u, y)[0]))
    # gradient against central finite differences along a random direction (float64)
    x, unravel = ravel_pytree(model)
    v = jax.random.normal(jax.random.PRNGKey(3), x.shape, x.dtype)
    eps = 1e-6
    fd = (
        jaxdrn.loss_and_grad(unravel(x + eps * v), recs)[0]
        - jaxdrn.loss_and_grad(unravel(x - eps * v), recs)[0]
    ) / (2 * eps)
    assert np.isclose(float(ravel_pytree(g)[0] @ v), float(fd), rtol=1e-6)


def test_fit_on_records_and_validation_forms():
    model = _model()
    train, held = [_record(seed=0), _record(seed=1)], _record(seed=2)
    res = jaxdrn.fit(model, train, validation=held, epochs=1)
    assert np.isclose(res.history["loss"][0], _free_run_sse(model, train), rtol=1e-10)
    assert np.isclose(res.history["val_loss"][0], _free_run_sse(model, [held]), rtol=1e-10)
    again = jaxdrn.fit(model, train, validation=[held], epochs=1)
    assert again.history["val_loss"] == res.history["val_loss"]
    # records for training, arrays (zero initial conditions) for validation
    arr = jaxdrn.fit(model, train, validation=(held.u, held.y), epochs=1)
    zero = float(jaxdrn.loss_and_grad(model, held.u, held.y)[0])
    assert np.isclose(arr.history["val_loss"][0], zero, rtol=1e-10)


def test_fit_ensemble_on_records():
    models = jaxdrn.init_ensemble(
        jax.random.split(jax.random.PRNGKey(0), 2), 3, n_in=2, n_out=2,
        input_delays=(0, 1, 2), feedback_delays=(1, 2),
    )  # fmt: skip
    train, held = _record(seed=0), [_record(seed=2), _record(seed=3)]
    res = jaxdrn.fit_ensemble(models, train, validation=held, epochs=1)
    for i in range(2):
        member = jax.tree_util.tree_map(lambda a, i=i: a[i], models)
        assert np.isclose(res.history["loss"][i, 0], _free_run_sse(member, [train]), rtol=1e-10)
        assert np.isclose(res.history["val_loss"][i, 0], _free_run_sse(member, held), rtol=1e-10)


def _members(n_out=2, k=2):
    return jaxdrn.init_ensemble(
        jax.random.split(jax.random.PRNGKey(0), k), 3, n_in=2, n_out=n_out,
        input_delays=(0, 1, 2), feedback_delays=(1, 2), output_scaling=(0.5, 2.0),
    )  # fmt: skip


def test_fit_ensemble_record_variants():
    models, k = _members(), 2
    variants = [_record(seed=0), [_record(seed=1), _record(q=30, seed=4)]]
    held = [_record(seed=2), [_record(seed=3)]]
    res = jaxdrn.fit_ensemble(models, variants, variants=True, validation=held, epochs=1)
    assert list(res.variant) == [0, 0, 1, 1] and list(res.init) == [0, 1, 0, 1]
    for v, (train, val) in enumerate(zip(variants, held, strict=True)):
        train, val = (a if isinstance(a, list) else [a] for a in (train, val))
        for i in range(k):
            member = jax.tree_util.tree_map(lambda a, i=i: a[i], models)
            m = v * k + i
            assert np.isclose(res.history["loss"][m, 0], _free_run_sse(member, train), rtol=1e-10)
            assert np.isclose(res.history["val_loss"][m, 0], _free_run_sse(member, val), rtol=1e-10)


@pytest.mark.parametrize("n_out, lanes", [(1, True), (2, False)])
def test_ensemble_loss_and_grad_on_records(n_out, lanes):
    models = _members(n_out=n_out)
    recs = [_record(seed=0, n_out=n_out), _record(q=31, seed=1, n_out=n_out)]
    f, g = jaxdrn.ensemble_loss_and_grad(models, recs, lanes=lanes)
    one_f, one_g = jaxdrn.ensemble_loss_and_grad(models, recs[0], lanes=lanes)
    for i in range(2):
        member = jax.tree_util.tree_map(lambda a, i=i: a[i], models)
        want_f, want_g = jaxdrn.loss_and_grad(member, recs)
        assert np.isclose(float(f[i]), _free_run_sse(member, recs), rtol=1e-10)
        np.testing.assert_allclose(
            ravel_pytree(jax.tree_util.tree_map(lambda a, i=i: a[i], g))[0],
            ravel_pytree(want_g)[0], rtol=1e-9, atol=1e-12,
        )  # fmt: skip
        assert np.isclose(float(one_f[i]), float(jaxdrn.loss_and_grad(member, recs[0])[0]))


def test_jacobian_on_records_against_finite_differences():
    model, recs = _model(), [_record(seed=0), _record(q=28, seed=1)]
    jacs = jaxdrn.jacobian(model, recs)
    assert isinstance(jacs, list) and [j.shape[0] for j in jacs] == [
        r.n_samples - window_length(model) for r in recs
    ]
    ui, yi, u, _ = initial_window(model, recs[1])
    np.testing.assert_array_equal(jacs[1], jaxdrn.jacobian(model, u, u_init=ui, y_init=yi))
    one = jaxdrn.jacobian(model, recs[0])
    np.testing.assert_array_equal(one, jacs[0])
    # the free run from the record's window, differenced along a random direction (float64)
    x, unravel = ravel_pytree(model)
    v = jax.random.normal(jax.random.PRNGKey(5), x.shape, x.dtype)
    eps = 1e-6
    run = lambda xx: np.asarray(jaxdrn.predict(unravel(xx), recs[0]).y)
    fd = (run(x + eps * v) - run(x - eps * v)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(one) @ np.asarray(v), fd, rtol=1e-6, atol=1e-8)


def test_evaluate_records_reports_free_run_and_k_step():
    model, recs = _model(), [_record(seed=0), _record(seed=1)]
    out = jaxdrn.evaluate(model, recs)
    assert out["k"] == 1 and out["initial_window"] == window_length(model)
    for key, k in (("free_run", math.inf), ("k_step", 1)):
        want = jaxdrn.prediction_metrics(model, recs, k)
        assert set(out[key]) == set(want)
        for m in want:
            np.testing.assert_array_equal(out[key][m], want[m])
    three = jaxdrn.evaluate(model, recs[0], k=3)
    assert three["k"] == 3
    np.testing.assert_array_equal(
        three["k_step"]["rmse"], jaxdrn.prediction_metrics(model, recs[0], 3)["rmse"]
    )
    # arrays: the flat metrics dict, as before
    flat = jaxdrn.evaluate(model, recs[0].u, recs[0].y)
    assert set(flat) == {"sse", "mse", "rmse", "nrmse", "fit", "r2"}


@pytest.mark.parametrize(
    "call, exc, text",
    [
        (lambda m, r: jaxdrn.fit(m, r, r.y), TypeError, "`y`"),
        (lambda m, r: jaxdrn.loss_and_grad(m, r, r.y), TypeError, "`y`"),
        (lambda m, r: jaxdrn.evaluate(m, [r], r.y), TypeError, "`y`"),
        (lambda m, r: jaxdrn.fit(m, r.u, epochs=1), TypeError, "`y`"),
        (lambda m, r: jaxdrn.evaluate(m, r.u), TypeError, "`y`"),
        (lambda m, r: jaxdrn.fit(m, _record(n_in=1), epochs=1), ValueError, "inputs"),
        (lambda m, r: jaxdrn.evaluate(m, [r, _record(n_out=1)]), ValueError, "outputs"),
        (lambda m, r: jaxdrn.loss_and_grad(m, _record(n_out=1)), ValueError, "model"),
        (lambda m, r: jaxdrn.fit(m, [r, _record(dt=0.1)], epochs=1), ValueError, "`u`[1]"),
        (lambda m, r: jaxdrn.fit(m, r, validation=_record(dt=0.1)), ValueError, "`validation`"),
        (lambda m, r: jaxdrn.fit(m, r, validation=[r, 3]), TypeError, "`validation`"),
        (lambda m, r: jaxdrn.fit(m, [r, r.u], epochs=1), TypeError, "`u`"),
        (lambda m, r: jaxdrn.fit(m, _record(q=2), epochs=1), ValueError, "samples"),
        (lambda m, r: jaxdrn.loss_and_grad(m, r, u_init=r.u[:2]), TypeError, "`u_init`"),
        (lambda m, r: jaxdrn.evaluate(m, r, mode="one-step"), TypeError, "`mode`"),
        (lambda m, r: jaxdrn.evaluate(m, r.u, r.y, k=2), TypeError, "`k`"),
        (lambda m, r: jaxdrn.evaluate(m, r, k=0), ValueError, "`k`"),
        (
            lambda m, r: jaxdrn.fit_ensemble(
                jaxdrn.init_ensemble(
                    jax.random.split(jax.random.PRNGKey(0), 2), 3, n_in=2, n_out=2
                ),
                r,
                variants=True,
                epochs=1,
            ),
            TypeError,
            "`variants=True`",
        ),
        (
            lambda m, r: jaxdrn.fit_ensemble(
                jaxdrn.init_ensemble(
                    jax.random.split(jax.random.PRNGKey(0), 2), 3, n_in=2, n_out=2
                ),
                [r, (r.u, r.y)],
                variants=True,
                epochs=1,
            ),
            TypeError,
            "not both",
        ),
        (lambda m, r: jaxdrn.jacobian(m, r, y_init=r.y[:2]), TypeError, "`u_init`"),
        (
            lambda m, r: jaxdrn.ensemble_loss_and_grad(
                jaxdrn.init_ensemble(
                    jax.random.split(jax.random.PRNGKey(0), 2), 3, n_in=2, n_out=2
                ),
                r.u,
            ),
            TypeError,
            "`y`",
        ),
    ],
)
def test_clear_errors(call, exc, text):
    with pytest.raises(exc, match=_escape(text)):
        call(_model(), _record())


def _escape(text):
    import re

    return re.escape(text)


def test_float32_model_on_float64_records():
    model = jaxdrn.DRN(3, key=jax.random.PRNGKey(0), n_in=2, n_out=2, dtype=jnp.float32)
    f, g = jaxdrn.loss_and_grad(model, _record())
    assert f.dtype == jnp.float32 and np.isfinite(float(f))
    assert ravel_pytree(g)[0].dtype == jnp.float32
