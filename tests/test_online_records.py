"""fit_online on measured records (IOData): initial windows, lists of records, errors."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdrn as jd


def _record(model, q, seed, start=0.4):
    """An IOData from a DRN plant that does not start at rest (a log cut out of a longer run)."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    levels = jax.random.uniform(k1, (q // 5 + 2,), minval=-1.0, maxval=1.0)
    u = jnp.repeat(levels, 5)[: q + 7]
    plant = jd.DRN(model.hidden, key=k2)
    y = plant(u, y_init=jnp.full(2, start))
    return jd.IOData(np.asarray(u[7:]), np.asarray(y[7:]), 0.05, name=f"run {seed}")


def test_record_starts_from_its_initial_window():
    model = jd.DRN(3, key=jax.random.PRNGKey(0))
    rec = _record(model, 50, 1)
    h = 2
    # parameters held: the online free run is the free-run prediction from the record's window
    held = jd.fit_online(model, rec, rule=jd.OnlineGradient(0.0))
    want = jd.predict(model, rec, math.inf).y
    assert held.predictions.shape == (50 - h, 1)
    assert np.allclose(held.predictions, want, rtol=1e-12, atol=1e-13)
    assert np.allclose(held.history["error"], rec.y[h:] - want, rtol=1e-12, atol=1e-13)
    # the window is the record's, not zeros: the array form from rest differs
    rest = jd.fit_online(model, rec.u[h:], rec.y[h:], rule=jd.OnlineGradient(0.0))
    assert not np.allclose(rest.predictions, want, atol=1e-3)
    # with updates, the IOData form is the array form given the same window
    rule = jd.OnlineRLS(0.99)
    ui, yi = rec.u[h - 1 : h], rec.y[h - 1 :: -1]  # one input delay, two fed-back outputs
    one = jd.fit_online(model, rec, rule=rule)
    arr = jd.fit_online(model, rec.u[h:], rec.y[h:], rule=rule, u_init=ui, y_init=yi)
    assert np.allclose(one.predictions, arr.predictions, rtol=1e-12, atol=1e-13)


def test_a_list_of_records_carries_the_estimate():
    model = jd.DRN(3, key=jax.random.PRNGKey(2))
    recs = [_record(model, 50, 3), _record(model, 50, 4, start=-0.2)]
    rule = jd.OnlineRLS(0.995)
    both = jd.fit_online(model, recs, rule=rule)
    assert [p.shape for p in both.predictions] == [(48, 1), (48, 1)]
    first = jd.fit_online(model, recs[0], rule=rule)
    second = jd.fit_online(model, recs[1], rule=rule, state=first.state)
    assert np.allclose(both.predictions[0], first.predictions, rtol=1e-12, atol=1e-13)
    assert np.allclose(both.predictions[1], second.predictions, rtol=1e-12, atol=1e-13)
    assert int(both.state.count) == 2 * 48
    # the second record is not started from the first one's last outputs
    fresh = jd.fit_online(first.model, recs[1], rule=jd.OnlineGradient(0.0))
    held = jd.predict(first.model, recs[1], math.inf).y
    assert np.allclose(fresh.predictions, held, rtol=1e-12, atol=1e-13)
    for name, count in both.interventions.items():
        assert count == first.interventions[name] + second.interventions[name]


def test_ensemble_on_a_record_equals_its_members():
    models = jd.init_ensemble(jax.random.split(jax.random.PRNGKey(5), 2), 3)
    rec = _record(jd.DRN(3, key=jax.random.PRNGKey(0)), 50, 6)
    result = jd.fit_online(models, rec, forgetting=0.99)
    assert result.predictions.shape == (2, 48, 1)
    for k in range(2):
        member = jax.tree_util.tree_map(lambda a, k=k: a[k], models)
        one = jd.fit_online(member, rec, forgetting=0.99)
        assert np.allclose(result.predictions[k], one.predictions, rtol=1e-12, atol=1e-14)


def test_bad_records_are_named():
    model = jd.DRN(2, key=jax.random.PRNGKey(0))
    rec = _record(model, 20, 7)
    with pytest.raises(TypeError, match="IOData"):
        jd.fit_online(model, rec, rec.y)
    with pytest.raises(ValueError, match="initial window"):
        jd.fit_online(model, rec, u_init=np.zeros(1))
    two = jd.IOData(np.zeros((20, 2)), np.zeros(20), 0.05)
    with pytest.raises(ValueError, match="inputs"):
        jd.fit_online(model, two)
    with pytest.raises(ValueError, match="samples"):
        jd.fit_online(model, jd.IOData(np.zeros(2), np.zeros(2), 0.05))
    with pytest.raises(TypeError, match="`y` is missing"):
        jd.fit_online(model, np.zeros(10))
