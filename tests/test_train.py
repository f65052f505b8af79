"""fit: Levenberg-Marquardt (trainlm semantics), gd and adam, validation stopping, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import flat, tree_allclose

from jaxdrn import (
    DRN,
    LevenbergMarquardt,
    Stopping,
    _engine,
    evaluate,
    fit,
    loss_and_grad,
    metrics,
)
from jaxdrn._lm import lm_step

TRUE = DRN(3, key=jax.random.PRNGKey(5))
U = jax.random.uniform(jax.random.PRNGKey(2), (120,), minval=-1, maxval=1)
Y = TRUE(U)
UV = jax.random.uniform(jax.random.PRNGKey(3), (60,), minval=-1, maxval=1)
YV = TRUE(UV)
M0 = DRN(3, key=jax.random.PRNGKey(1))


def test_lm_monotone_and_reaches_small_loss():
    res = fit(M0, U, Y, stopping=Stopping(epochs=80))
    loss = np.asarray(res.history["loss"])
    assert len(loss) == res.epochs + 1 and len(res.history["mu"]) == len(loss)
    assert np.all(np.diff(loss) <= 0.0)  # F never rises: only improving steps are accepted
    assert loss[-1] < 1e-4 * loss[0] and loss[-1] < 1e-3
    assert res.stop_reason in ("epochs", "min_grad", "mu_max")
    f, _ = loss_and_grad(res.model, U, Y)
    assert np.isclose(f, loss[-1], rtol=1e-10)
    assert np.all(np.diff(res.history["time"]) >= 0)
    m = evaluate(res.model, UV, YV)
    assert m["fit"].shape == (1,) and m["fit"][0] > 95.0


def test_lm_rejects_non_finite_trial_steps():
    x0 = jnp.array([3.0])
    # the full Gauss-Newton step lands where the loss is NaN; only a damped step is finite
    loss_fn = lambda x: jnp.where(jnp.abs(x - x0)[0] > 0.5, jnp.nan, jnp.sum(x * x))
    x, f, mu, ok = lm_step(
        loss_fn, x0, 9.0, jnp.eye(1), x0, jnp.asarray(1e-3), mu_dec=0.1, mu_inc=10.0, mu_max=1e10
    )
    assert bool(ok) and np.isfinite(x).all() and float(f) < 9.0
    assert np.isclose(float(mu), 1.0)  # raised 1e-3 -> 10 (accepted), then lowered by mu_dec
    # once training has stopped (skip), no trial is taken: x, F and mu come back unchanged
    args = (loss_fn, x0, 9.0, jnp.eye(1), x0, jnp.asarray(1e-3))
    x, f, mu, _ = lm_step(*args, mu_dec=0.1, mu_inc=10.0, mu_max=1e10, skip=jnp.asarray(True))
    assert float(x[0]) == 3.0 and float(f) == 9.0 and float(mu) == 1e-3


def test_validation_stopping_returns_best(capsys):
    noisy = Y + 0.05 * jax.random.normal(jax.random.PRNGKey(9), Y.shape)
    res = fit(M0, U, noisy, stopping=Stopping(200), validation=(UV, YV), progress=True, chunk=5)
    lines = capsys.readouterr().err.strip().splitlines()
    assert (
        len(lines) >= 2 and lines[-1].startswith(f"epoch {res.epochs}/200") and "val" in lines[-1]
    )
    val = np.asarray(res.history["val_loss"])
    assert res.stop_reason == "validation"
    assert res.best_epoch == int(np.argmin(val)) and res.epochs - res.best_epoch == 6
    f_best, _ = loss_and_grad(res.model, UV, YV)
    assert np.isclose(f_best, val.min(), rtol=1e-10)


@pytest.mark.parametrize("opt", [optax.sgd(2e-3), optax.adam(2e-3)], ids=["gd", "adam"])
def test_gradient_methods_rtrl_equals_bptt(opt):
    a = fit(M0, U, Y, optimiser=opt, stopping=Stopping(epochs=40))
    b = fit(M0, U, Y, optimiser=opt, gradient="bptt", stopping=Stopping(epochs=40))
    assert a.history["loss"][-1] < a.history["loss"][0]
    np.testing.assert_allclose(a.history["loss"], b.history["loss"], rtol=1e-9)
    assert tree_allclose(a.model, b.model, rtol=1e-8, atol=1e-10)


def test_non_finite_loss_stops_and_keeps_best():
    res = fit(M0, U, Y, optimiser=optax.sgd(50.0), stopping=Stopping(epochs=200))
    assert res.stop_reason == "non-finite loss"
    assert np.all(np.isfinite(flat(res.model)))
    loss = np.asarray(res.history["loss"])
    assert not np.isfinite(loss[-1])
    f, _ = loss_and_grad(res.model, U, Y)
    assert np.isclose(f, np.nanmin(np.where(np.isfinite(loss), loss, np.nan)), rtol=1e-10)


def test_several_experiments_and_stops():
    u2, y2 = UV[:40], YV[:40]
    res = fit(M0, [U, u2], [Y, y2], stopping=Stopping(epochs=5, goal=1e3))
    assert res.stop_reason == "goal" and res.epochs == 0
    res = fit(M0, [U, u2], [Y, y2], stopping=Stopping(epochs=5, min_grad=1e9))
    assert res.stop_reason == "min_grad"
    lm = LevenbergMarquardt(mu=1.0, mu_max=0.5)
    res = fit(M0, [U, u2], [Y, y2], optimiser=lm, stopping=Stopping(epochs=5))
    assert res.stop_reason == "mu_max"
    res = fit(M0, [U, u2], [Y, y2], stopping=Stopping(epochs=5))
    fa, _ = loss_and_grad(res.model, U, Y)
    fb, _ = loss_and_grad(res.model, u2, y2)
    assert np.isclose(res.history["loss"][-1], fa + fb, rtol=1e-10)


def test_reproducible_no_retrace_float32():
    a = fit(M0, U, Y, stopping=Stopping(epochs=10))
    traces = eqx.debug.get_num_traces(_engine.traced_chunk)
    b = fit(M0, U, Y, stopping=Stopping(epochs=10))
    assert eqx.debug.get_num_traces(_engine.traced_chunk) == traces
    assert a.history["loss"] == b.history["loss"]
    assert all(np.array_equal(x, y) for x, y in zip(flat(a.model), flat(b.model), strict=True))
    m32 = DRN(3, key=jax.random.PRNGKey(1), dtype=jnp.float32)
    r32 = fit(m32, U.astype(jnp.float32), Y.astype(jnp.float32), stopping=Stopping(epochs=10))
    assert r32.model.w1.dtype == jnp.float32
    assert r32.history["loss"][-1] < 0.1 * r32.history["loss"][0]


def test_metrics_values():
    y = jnp.array([[1.0, 0.0], [2.0, 1.0], [3.0, 2.0], [4.0, 5.0]])
    yh = y.at[0, 0].add(1.0)
    m = metrics(y, yh)
    assert np.allclose(m["sse"], [1.0, 0.0]) and np.allclose(m["mse"], [0.25, 0.0])
    assert np.allclose(m["nrmse"][0], 0.5 / np.std([1, 2, 3, 4]))
    assert np.allclose(m["fit"], 100 * (1 - m["nrmse"]))
    assert np.allclose(m["r2"][0], 1 - 1.0 / 5.0) and np.allclose(m["r2"][1], 1.0)
    one = evaluate(TRUE, U, Y, mode="one-step")
    assert np.allclose(one["sse"], 0.0, atol=1e-20)
    with pytest.raises(ValueError, match="mode"):
        evaluate(TRUE, U, Y, mode="open")
    with pytest.raises(ValueError, match="y_hat"):
        metrics(Y, Y[:-1])


def test_bad_input():
    # the option objects check their values; the 0.1 shorthands name the same arguments
    with pytest.raises(ValueError, match="epochs"):
        Stopping(epochs=0)
    with pytest.raises(ValueError, match="mu_dec"):
        LevenbergMarquardt(mu_dec=0.0)
    with pytest.raises(ValueError, match="method"):
        fit(M0, U, Y, method="sgd")
    with pytest.raises(ValueError, match="gradient"):
        fit(M0, U, Y, gradient="fd")
    with pytest.raises(ValueError, match="epochs"):
        fit(M0, U, Y, epochs=0)
    with pytest.raises(TypeError, match="epochs"):
        fit(M0, U, Y, epochs=2.5)
    with pytest.raises(ValueError, match="learning_rate"):
        fit(M0, U, Y, method="gd", learning_rate=-1.0)
    with pytest.raises(ValueError, match="max_fail"):
        fit(M0, U, Y, max_fail=0)
    with pytest.raises(ValueError, match="chunk"):
        fit(M0, U, Y, chunk=0)
    with pytest.raises(TypeError, match="model"):
        fit("net", U, Y)
    with pytest.raises(ValueError, match="same length"):
        fit(M0, U, Y[:-3])
    with pytest.raises(ValueError, match="empty"):
        fit(M0, U[:0], Y[:0])
    with pytest.raises(ValueError, match="shape"):
        fit(M0, jnp.zeros((10, 3)), jnp.zeros(10))
    bad = np.array(UV)
    bad[17] = np.nan
    with pytest.raises(ValueError, match=r"validation u\[17, 0\] is NaN"):
        fit(M0, U, Y, validation=(bad, YV))
    with pytest.raises(TypeError, match="validation"):
        fit(M0, U, Y, validation=UV)
    with pytest.raises(ValueError, match=r"y\[1\]\[3"):
        yb = np.array(YV)
        yb[3] = np.inf
        fit(M0, [U, UV], [Y, yb])


def test_mimo_with_scaling_lm():
    true = DRN(3, key=jax.random.PRNGKey(5), n_in=2, n_out=2)
    u = jax.random.uniform(jax.random.PRNGKey(2), (80, 2), minval=-1, maxval=1)
    y = true(u)
    model = DRN(
        3, key=jax.random.PRNGKey(1), n_in=2, n_out=2,
        input_scaling=(0.0, 1.5), output_scaling=([0.1, -0.2], [2.0, 3.0]),
    )  # fmt: skip
    res = fit(model, u, y, stopping=Stopping(epochs=30))
    assert res.history["loss"][-1] < 0.05 * res.history["loss"][0]
    f, _ = loss_and_grad(res.model, u, y)  # F in physical units, as eq. (12)
    assert np.isclose(f, res.history["loss"][-1], rtol=1e-10)
    assert res.model.output_scaling == model.output_scaling
    assert evaluate(res.model, u, y)["fit"].shape == (2,)


def test_lm_reuses_the_accepted_rollout_same_iterates():
    # fit's LM hands the accepted trial point's closed-loop outputs to the next Gauss-Newton
    # pass instead of rolling the network out again; every number must stay the same
    from jaxdrn._loop import grow_history
    from jaxdrn._plan import make_plan
    from jaxdrn._rtrl import gauss_newton_blocks
    from jaxdrn._train import DRNProblem, _ravel, prepare_data

    data, _ = prepare_data(M0, [U, UV], [Y, YV], None)
    x, problem = _ravel(M0), DRNProblem(M0)
    call = eqx.filter_jit(lambda name, *args: getattr(problem, name)(*args))
    f, c = call("loss_and_outputs", x, data)
    assert c.shape == (2, U.shape[0], 1) and f == call("loss", x, data)
    plain = call("gauss_newton", x, data)
    at = lambda *args: call("gauss_newton_at", *args)
    assert all(np.array_equal(a, b) for a, b in zip(at(x, data, c), plain, strict=True))
    # the outputs are really used: wrong ones give another F
    assert at(x, data, c + 0.5)[0] != plain[0]
    # blocks with a tail: each block takes its slice of the given outputs
    one = jax.tree_util.tree_map(lambda a: a[0], data)
    blocks = jax.jit(gauss_newton_blocks, static_argnames="block")
    ref = blocks(M0, one, block=50)
    got = blocks(M0, one, block=50, outputs=c[0])
    assert all(np.array_equal(a, b) for a, b in zip(got, ref, strict=True))
    plan, hp, mu = make_plan(LevenbergMarquardt(), Stopping(12), False, x.dtype)
    state = grow_history(_engine._init_state(x, plan, mu), 13)
    n = jnp.asarray(12, jnp.int32)
    new, old = (
        _engine._run_chunk(state, problem, data, None, plan, hp, n, reuse=r) for r in (1, 0)
    )
    assert int(new.epoch) == 12 and np.all(np.diff(np.asarray(new.loss)[:12]) <= 0)
    same = lambda a, b: np.array_equal(a, b, equal_nan=True)  # NaN: epochs not run
    assert same(new.loss, old.loss) and same(new.mu_hist, old.mu_hist)
    assert np.array_equal(new.x, old.x)
