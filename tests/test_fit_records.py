"""fit_records: initial windows in training, open-loop warm start, weight decay, trainbr."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import jaxdrn

pytest.importorskip("jaxdrn._members")  # the training engine
from helpers import central_difference, first_order_plant  # noqa: E402

from jaxdrn._fit_records import (  # noqa: E402
    Guarded,
    Penalised,
    fit_records,
    guarded_data,
    window_data,
)
from jaxdrn._predict import initial_window  # noqa: E402


def _plant(q, seed, y0):
    return first_order_plant(q, seed, y0)


def _models(k=2, hidden=3):
    return jaxdrn.init_ensemble(
        jax.random.split(jax.random.PRNGKey(0), k), hidden, input_delays=(0, 1),
        feedback_delays=(1, 2), input_scaling=(0.0, 1.2), output_scaling=(0.0, 1.5),
    )  # fmt: skip


def test_window_data_rolls_out_from_the_record():
    model = jax.tree_util.tree_map(lambda a: a[0], _models(1))
    r = _plant(30, 0, 1.0)
    data = window_data(model, [r])
    x = ravel_pytree(model)[0]
    f = jaxdrn.DRNProblem(model).loss(x, data)
    u_init, y_init, u, y = initial_window(model, r)
    want = np.sum((np.asarray(model(u, u_init=u_init, y_init=y_init)) - y[:, 0]) ** 2)
    assert float(f) == pytest.approx(float(want), rel=1e-10)


def test_penalised_derivatives_and_fixed_decay():
    model = jax.tree_util.tree_map(lambda a: a[0], _models(1))
    data = (window_data(model, [_plant(30, 0, 1.0)]), jnp.asarray(1.0))
    problem = Penalised(jaxdrn.DRNProblem(model))
    x = jnp.concatenate([ravel_pytree(model)[0], jnp.array([0.7])])
    f, jtj, jtr = problem.gauss_newton(x, data)
    loss = jax.jit(lambda xx: problem.loss(xx, data))
    g = central_difference(lambda xx: loss(jnp.asarray(xx)), x)
    g[-1] = 0.0  # lam is held fixed: its derivative is not part of the optimisation
    np.testing.assert_allclose(2.0 * np.asarray(jtr), g, rtol=1e-6, atol=1e-8)
    assert float(f) == pytest.approx(float(loss(x)))
    assert np.all(np.asarray(jtj)[-1] == 0) and float(jtr[-1]) == 0.0
    # validation data (weight 0): the plain data error
    val = (data[0], jnp.asarray(0.0))
    assert float(problem.loss(x, val)) == pytest.approx(
        float(jaxdrn.DRNProblem(model).loss(x[:-1], data[0]))
    )


def test_guarded_validation_loss():
    # max(F_hold, ratio F_train), ratio = SS_hold / SS_train about each part's mean, in the
    # network's normalised output units (output_scaling (0, 1.5)); training data passes through
    model = jax.tree_util.tree_map(lambda a: a[0], _models(1))
    a, b = _plant(40, 0, 1.0), _plant(25, 1, -1.0)
    seq, val = window_data(model, [a]), window_data(model, [b])
    base, problem = jaxdrn.DRNProblem(model), Guarded(jaxdrn.DRNProblem(model))
    x = ravel_pytree(model)[0]
    ss = lambda r: float(np.sum((initial_window(model, r)[3] / 1.5 - r.y[2:].mean() / 1.5) ** 2))
    for (s1, r1), (s2, r2) in [((seq, a), (val, b)), ((val, b), (seq, a))]:
        tr, va = guarded_data(s1, s2)
        want = max(float(base.loss(x, s2)), ss(r2) / ss(r1) * float(base.loss(x, s1)))
        assert float(problem.loss(x, va)) == pytest.approx(want, rel=1e-10)
        assert float(problem.loss(x, tr)) == pytest.approx(float(base.loss(x, s1)), rel=1e-12)
    tr, _ = guarded_data(seq, val)
    for got, ref in zip(problem.gauss_newton(x, tr), base.gauss_newton(x, seq), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-12)


CASES = [
    pytest.param("closed", None, "holdout", marks=pytest.mark.slow),
    ("open-closed", None, "guarded"),
    pytest.param("open-closed", 0.01, "guarded", marks=pytest.mark.slow),
    ("open-closed", "bayes", "holdout"),
]


@pytest.mark.parametrize("training, reg, criterion", CASES)
def test_fit_records_trains_from_initial_windows(training, reg, criterion):
    train, hold = _plant(300, 0, -2.0), _plant(100, 1, 2.5)
    res = fit_records(_models(), train, hold, training=training, regularisation=reg, epochs=20,
                      warm_start_epochs=10, criterion=criterion)  # fmt: skip
    pick = lambda i: jax.tree_util.tree_map(lambda a: a[i], res.models)
    fits = [jaxdrn.prediction_metrics(pick(i), hold, math.inf)["fit"][0] for i in range(2)]
    assert max(fits) > 80.0, fits
    assert res.initial_window == 2 and len(res.stop_reasons) == 2
    if training == "open-closed":
        assert np.all(res.warm_start_epochs > 0)
    if reg == "bayes":
        p = pick(0).n_params
        assert res.gamma.shape == (2,) and np.all((res.gamma > 0) & (res.gamma <= p))
        assert np.all(res.decay > 0)
    elif reg == 0.01:
        np.testing.assert_allclose(res.decay, 0.01)


def test_fit_records_bad_options():
    r = _plant(100, 0, 0.0)
    with pytest.raises(ValueError, match="training"):
        fit_records(_models(), r, r, training="open")
    with pytest.raises(ValueError, match="regularisation"):
        fit_records(_models(), r, r, regularisation="ridge")
    with pytest.raises(ValueError, match="decay"):
        fit_records(_models(), r, r, regularisation=-1.0)
    with pytest.raises(ValueError, match="criterion"):
        fit_records(_models(), r, r, criterion="train")
    with pytest.warns(DeprecationWarning, match="bayes_every"):
        with pytest.raises(ValueError, match="decay"):
            fit_records(_models(), r, r, regularisation=-1.0, bayes_every=5)


def _member(models, i):
    return jax.tree_util.tree_map(lambda a: a[i], models)


def _linear_ensemble(train):
    arx = jaxdrn.fit_arx(train.u, train.y, na=2, nb=2, nk=0, intercept=True)
    models = _models()
    start = [jaxdrn.drn_from_arx(arx, _member(models, i)) for i in (0, 1)]
    return start, jax.tree_util.tree_map(lambda *a: jnp.stack(a), *start)


def test_linear_start_is_never_lost():
    # members initialised from the best ARX (drn_from_arx) skip the warm start and keep their
    # best iterate by the guarded criterion, which epoch 0 (the ARX itself) enters: what comes
    # back is never worse than the ARX on that criterion, and on this nonlinear plant better.
    # The shapes and settings of the guarded case above, so the compiled programs are shared.
    import jaxdrn._fit_records as F
    from jaxdrn._identify import _guarded_score

    train, hold = _plant(300, 0, -2.0), _plant(100, 1, 2.5)
    start, stacked = _linear_ensemble(train)
    lanes, engine = [], F.train_ensemble

    def counted(problem, xs, *a, **kw):  # records how many members each phase trains
        lanes.append((type(problem).__name__, xs.shape[0]))
        return engine(problem, xs, *a, **kw)

    F.train_ensemble = counted
    try:
        res = fit_records(stacked, train, hold, epochs=20, warm_start_epochs=10,
                          criterion="guarded", skip_warm_start=np.array([True, False]))  # fmt: skip
    finally:
        F.train_ensemble = engine
    # the skipped member never enters the warm start: it runs on the other member alone
    assert lanes == [("OneStepProblem", 1), ("Guarded", 2)], lanes
    assert res.warm_start_epochs[0] == 0 and res.warm_start_epochs[1] > 0
    before = _guarded_score(start[0], [train], [hold])
    after = _guarded_score(jax.tree_util.tree_map(lambda a: a[0], res.models), [train], [hold])
    assert after <= before * (1 + 1e-9), (before, after)
    assert after < 0.8 * before, (before, after)
    with pytest.raises(ValueError, match="skip_warm_start"):
        fit_records(stacked, train, hold, skip_warm_start=np.array([1, 0]))


@pytest.mark.slow  # ~10 s: its own compiled programs
def test_training_never_returns_worse_than_its_linear_start():
    # trained and validated on the training record itself, from the ARX: the training error of
    # what comes back never exceeds the start's
    train = _plant(300, 0, -2.0)
    start, stacked = _linear_ensemble(train)
    res = fit_records(stacked, train, train, training="closed", epochs=5)
    err = lambda m: jaxdrn.prediction_metrics(m, train, math.inf)["nrmse"][0]
    for i in range(2):
        assert err(_member(res.models, i)) <= err(start[i]) * (1 + 1e-9)
