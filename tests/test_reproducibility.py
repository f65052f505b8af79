"""The same seeds give bit-identical results, run twice in one process (issue 6)."""

import jax
import numpy as np
import optax
import pytest
from helpers import flat

import jaxdrn


def _identical(a, b):
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def data():
    return jaxdrn.make_dataset(n_train=120, n_val=80, key=3)


def test_make_dataset(data):
    again = jaxdrn.make_dataset(n_train=120, n_val=80, key=3)
    _identical(data, again)
    assert data.report == again.report
    other = jaxdrn.make_dataset(n_train=120, n_val=80, key=4)
    assert not np.array_equal(np.asarray(other.y_train), np.asarray(data.y_train))


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_fit(data, method):
    u, y = data.u_train[:, 0], data.y_train[:, 0]
    val = (data.u_val[:, 0], data.y_val[:, 0])
    opt = jaxdrn.LevenbergMarquardt() if method == "lm" else optax.adam(1e-2)
    kw = dict(optimiser=opt, stopping=jaxdrn.Stopping(epochs=8), validation=val)
    runs = [
        jaxdrn.fit(jaxdrn.DRN(4, key=jax.random.PRNGKey(1), input_scaling=(0.0, 10.0)), u, y, **kw)
        for _ in range(2)
    ]
    a, b = runs
    assert a.history["loss"] == b.history["loss"] and a.history["val_loss"] == b.history["val_loss"]
    assert a.stop_reason == b.stop_reason and a.best_epoch == b.best_epoch
    assert all(np.array_equal(x, z) for x, z in zip(flat(a.model), flat(b.model), strict=True))
    _identical(a.final_model, b.final_model)


def test_fit_ensemble(data):
    # two dataset variants: the two joints' records
    u, y = [data.u_train[:, j] for j in range(2)], [data.y_train[:, j] for j in range(2)]
    val = [(data.u_val[:, j], data.y_val[:, j]) for j in range(2)]

    def run():
        models = jaxdrn.init_ensemble(jax.random.split(jax.random.PRNGKey(2), 3), 3)
        return jaxdrn.fit_ensemble(models, u, y, variants=True, validation=val,
                                   stopping=jaxdrn.Stopping(epochs=6))  # fmt: skip

    a, b = run(), run()
    _identical(a.models, b.models)
    _identical(a.final_models, b.final_models)
    for key in ("loss", "val_loss", "mu"):
        np.testing.assert_array_equal(a.history[key], b.history[key])
    assert a.stop_reasons == b.stop_reasons and a.best == b.best
    np.testing.assert_array_equal(a.best_val, b.best_val)
