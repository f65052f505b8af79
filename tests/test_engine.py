"""The training engine: option objects equal jaxdrn 0.1's keyword forms, StopReason keeps its
text, progress callables, and a problem that is not a DRN trains on the same engine."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import flat

import jaxdrn
from jaxdrn import (
    DRN,
    AbstractProblem,
    Checkpoint,
    LevenbergMarquardt,
    Stopping,
    StopReason,
    fit,
    fit_ensemble,
    init_ensemble,
)

TRUE = DRN(3, key=jax.random.PRNGKey(5))
U = jax.random.uniform(jax.random.PRNGKey(2), (80,), minval=-1, maxval=1)
Y = TRUE(U) + 0.05 * jax.random.normal(jax.random.PRNGKey(9), (80,))
UV = jax.random.uniform(jax.random.PRNGKey(3), (40,), minval=-1, maxval=1)
YV = TRUE(UV)
M0 = DRN(3, key=jax.random.PRNGKey(1))


def _identical(a, b):
    assert a.stop_reason == b.stop_reason and a.epochs == b.epochs
    assert a.best_epoch == b.best_epoch
    for key in ("loss", "val_loss", "mu"):
        assert a.history.get(key) == b.history.get(key)  # bit-identical
    for x, y in ((a.model, b.model), (a.final_model, b.final_model)):
        assert all(np.array_equal(p, q) for p, q in zip(flat(x), flat(y), strict=True))


@pytest.mark.parametrize(
    "old, new",
    [
        (dict(mu=1e-2, mu_inc=5.0, max_fail=3),
         dict(optimiser=LevenbergMarquardt(mu=1e-2, mu_inc=5.0),
              stopping=Stopping(12, max_fail=3))),
        (dict(method="adam", learning_rate=1e-2),
         dict(optimiser=optax.adam(1e-2), stopping=Stopping(epochs=12))),
        (dict(method="gd", learning_rate=2e-3, goal=1e-9),
         dict(optimiser=optax.sgd(2e-3), stopping=Stopping(epochs=12, goal=1e-9))),
    ],
    ids=["lm", "adam", "gd"],
)  # fmt: skip
def test_old_and_new_forms_identical(old, new):
    a = fit(M0, U, Y, validation=(UV, YV), **({"epochs": 12} | old))
    b = fit(M0, U, Y, validation=(UV, YV), **new)
    _identical(a, b)


def test_old_and_new_checkpoint_forms_identical(tmp_path):
    p_old, p_new = tmp_path / "old.ckpt", tmp_path / "new.ckpt"
    kw = dict(validation=(UV, YV), method="adam", learning_rate=1e-2)
    a = fit(M0, U, Y, epochs=9, checkpoint=p_old, checkpoint_every=3, **kw)
    new = dict(optimiser=jaxdrn._options.FirstOrderShorthand("adam", 1e-2), validation=(UV, YV))
    # resume=True with no file yet starts afresh
    b = fit(M0, U, Y, stopping=Stopping(9), checkpoint=Checkpoint(p_new, 3, resume=True), **new)
    _identical(a, b)
    assert p_old.read_bytes().split(b"\n", 2)[1] != b""  # both written
    c = fit(M0, U, Y, epochs=9, resume=p_new, **kw)  # old form resumes a new-form checkpoint
    d = fit(M0, U, Y, stopping=Stopping(9), checkpoint=Checkpoint(None, resume=p_old), **new)
    _identical(a, c)
    _identical(a, d)
    with pytest.raises(ValueError, match="options differ"):
        fit(M0, U, Y, stopping=Stopping(9, max_fail=2), checkpoint=Checkpoint(p_new, resume=True),
            **new)  # fmt: skip


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_old_and_new_ensemble_forms_identical(method):
    models = init_ensemble(jax.random.split(jax.random.PRNGKey(0), 2), 3)
    opt = LevenbergMarquardt() if method == "lm" else optax.adam(1e-2)
    a = fit_ensemble(models, U, Y, method=method, epochs=6, learning_rate=1e-2)
    b = fit_ensemble(models, U, Y, optimiser=opt, stopping=Stopping(epochs=6))
    assert a.stop_reasons == b.stop_reasons and a.best == b.best
    assert set(a.history) == set(b.history)
    for key in set(a.history) - {"time"}:
        np.testing.assert_array_equal(a.history[key], b.history[key])
    assert all(np.array_equal(p, q) for p, q in zip(flat(a.models), flat(b.models), strict=True))


def test_stop_reason_is_an_enumeration_with_the_old_text():
    res = fit(M0, U, Y, epochs=3)
    r = res.stop_reason
    assert str(r) == "epochs" and r == "epochs" and r != "goal" and f"{r}" == "epochs"
    assert r in ("epochs", "min_grad") and json.dumps([r]) == '["epochs"]'
    assert isinstance(r, StopReason) and r == StopReason.epochs and StopReason.epochs == r
    assert r != StopReason.goal and StopReason.goal != r
    assert r.message == StopReason[StopReason.epochs] and "epochs" in r.message
    assert jaxdrn._stop.stop_reason(int(StopReason.non_finite._value)) == "non-finite loss"
    ens = fit_ensemble([M0, M0], U, Y, method="gd", epochs=50, learning_rate=50.0)
    assert ens.stop_reasons == ["non-finite loss"] * 2
    assert all(s == StopReason.non_finite for s in ens.stop_reasons)
    # the entry itself works under jit, as equinox enumerations do
    pick = jax.jit(lambda c: StopReason.where(c, StopReason.goal, StopReason.epochs))
    assert jaxdrn._stop.stop_reason(pick(True)) == "goal"


def test_progress_callable_and_bad_options():
    seen = []
    res = fit(M0, U, Y, stopping=Stopping(epochs=7), chunk=3, progress=seen.append)
    assert [s["epoch"] for s in seen] == [2, 5, 7] and seen[-1]["epoch"] == res.epochs
    assert seen[-1]["loss"] == res.history["loss"][-1] and "mu" in seen[-1]
    assert seen[-1]["text"].startswith("epoch 7/7")
    with pytest.raises(TypeError, match="`mu`"):
        fit(M0, U, Y, optimiser=LevenbergMarquardt(), mu=1.0)
    with pytest.raises(TypeError, match="`epochs`"):
        fit(M0, U, Y, stopping=Stopping(), epochs=5)
    with pytest.raises(TypeError, match="`optimiser`"):
        fit(M0, U, Y, optimiser="adam")
    with pytest.raises(TypeError, match="`stopping`"):
        fit(M0, U, Y, stopping=10)
    with pytest.raises(TypeError, match="`progress`"):
        fit(M0, U, Y, progress="yes")
    with pytest.raises(ValueError, match="`mu_max`"):
        LevenbergMarquardt(mu_max=-1.0)
    with pytest.raises(TypeError, match="`epochs`"):
        Stopping(epochs=2.5)
    with pytest.raises(TypeError, match="`checkpoint`"):
        Checkpoint(3)


class _Linear(AbstractProblem):
    """F(x) = |A x - b|^2: not a DRN, yet trained by the same engine."""

    a: jax.Array

    def loss(self, x, data):
        r = self.a @ x - data
        return jnp.sum(r * r)

    def gauss_newton(self, x, data):
        r = self.a @ x - data
        return jnp.sum(r * r), self.a.T @ self.a, self.a.T @ r


def test_a_problem_that_is_not_a_drn():
    a = jax.random.normal(jax.random.PRNGKey(0), (20, 3))
    b = jax.random.normal(jax.random.PRNGKey(1), (20,))
    want = np.linalg.lstsq(np.asarray(a), np.asarray(b), rcond=None)[0]
    out = jaxdrn.train(
        _Linear(a), jnp.zeros(3), b, optimiser=LevenbergMarquardt(), stopping=Stopping(30)
    )
    np.testing.assert_allclose(out.x_best, want, rtol=1e-8)
    assert out.stop_reason in ("min_grad", "mu_max", "epochs")
    # gradient from the default loss_and_grad (2 J^T r)
    out = jaxdrn.train(
        _Linear(a), jnp.zeros(3), b, optimiser=optax.adam(0.1), stopping=Stopping(300)
    )
    np.testing.assert_allclose(out.x_best, want, atol=1e-3)
    # ensemble of two starting points on two data variants (4 members), second one diverging
    x0s = jnp.stack([jnp.zeros(3), jnp.full(3, jnp.nan)])
    ens = jaxdrn.train_ensemble(
        _Linear(a), x0s, jnp.stack([b, 2 * b]), variants=True,
        optimiser=LevenbergMarquardt(), stopping=Stopping(30),
    )  # fmt: skip
    assert list(ens.diverged) == [False, True, False, True] and ens.best in (0, 2)
    np.testing.assert_allclose(ens.x_best[2], 2 * want, rtol=1e-8)
    assert ens.member(2).stop_reason == ens.stop_reasons[2]


def test_no_retrace_on_second_fit():
    fit(M0, U, Y, epochs=3)  # compiled
    before = eqx.debug.get_num_traces(jaxdrn._engine.traced_chunk)
    fit(M0, U, Y, epochs=3, mu=1e-2, goal=1e-12, max_fail=2)  # other numbers, same program
    fit(M0, U, Y, optimiser=LevenbergMarquardt(mu_inc=3.0), stopping=Stopping(epochs=4))
    assert eqx.debug.get_num_traces(jaxdrn._engine.traced_chunk) == before
