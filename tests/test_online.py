"""Online identification: RLS / gradient updates on RTRL sensitivities, sample by sample."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, load_example, tree_allclose
from jax.flatten_util import ravel_pytree

import jaxdrn as jd

OFF = jd.Safeguards(max_sensitivity=None, max_step=None, max_cov=None)


def _record(q, seed=0, n=1):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    shape = (q,) if n == 1 else (q, n)
    # held random levels: an excitation with both slow and fast content, as APRBS
    levels = jax.random.uniform(k1, (q // 5 + 1,) + shape[1:], minval=-1.0, maxval=1.0)
    return jnp.repeat(levels, 5, axis=0)[:q], k2


def _rls(forgetting):
    def gain(cov, psi):
        k = cov @ psi / (forgetting + psi @ cov @ psi)
        return k, (cov - np.outer(k, psi @ cov)) / forgetting

    return gain


def _cell(x, m, z_in, z_fb):
    w1 = x[: 2 * m].reshape(m, 2)
    w3 = x[2 * m : 4 * m].reshape(m, 2)
    b1, w2, b2 = x[4 * m : 5 * m], x[5 * m : 6 * m], x[6 * m]
    hid = np.tanh(w1 @ z_in + w3 @ z_fb + b1)
    return w2 @ hid + b2, hid, w2, w3


def _reference(model, u, y, gain, init_cov=1.0, posteriori=False):
    """Online updates on RTRL sensitivities written out in NumPy from eqs. (9)-(11) and (14), SISO
    only, without safeguards; `gain(cov, psi) -> (K, new cov)` gives x += K e."""
    x = np.asarray(ravel_pytree(model)[0], np.float64)
    m = model.hidden
    off, sc = model.output_scaling or ((0.0,), (1.0,))
    off, sc = off[0], sc[0]
    cov = init_cov * np.eye(x.size)
    c_hist, s_hist, p_prev = [0.0, 0.0], [np.zeros(x.size), np.zeros(x.size)], 0.0
    preds, states = [], []
    for u_t, y_t in zip(np.asarray(u), np.asarray(y), strict=True):
        z_in, z_fb = np.array([u_t, p_prev]), np.array(c_hist)
        c, hid, w2, w3 = _cell(x, m, z_in, z_fb)
        delta = w2 * (1 - hid**2)
        explicit = np.concatenate(
            [np.outer(delta, z_in).ravel(), np.outer(delta, z_fb).ravel(), delta, hid, [1.0]]
        )
        dfb = delta @ w3  # dc(t) / dc(t-1), dc(t) / dc(t-2)
        s = explicit + dfb[0] * s_hist[0] + dfb[1] * s_hist[1]
        psi, e = sc * s, y_t - (off + sc * c)
        k, cov = gain(cov, psi)
        x = x + k * e
        preds.append(off + sc * c)
        states.append((x.copy(), cov.copy()))
        c_fb = _cell(x, m, z_in, z_fb)[0] if posteriori else c
        c_hist, s_hist, p_prev = [c_fb, c_hist[0]], [s, s_hist[0]], u_t
    return np.asarray(preds), states


@pytest.mark.parametrize("feedback", ["a priori", "a posteriori"])
def test_one_step_is_a_hand_computed_rls_update(feedback):
    model = jd.DRN(2, key=jax.random.PRNGKey(3), output_scaling=(0.1, 2.0))
    u, key = _record(6)
    y = 0.3 * jnp.sin(jnp.arange(6.0))
    rule = jd.OnlineRLS(0.9, init_cov=0.5, safeguards=OFF, feedback=feedback)
    preds, states = _reference(model, u, y, _rls(0.9), 0.5, feedback == "a posteriori")
    state = rule.init(model)
    update = eqx.filter_jit(rule.update)
    for t in range(6):  # the first step by hand; the next ones add the fed-back sensitivities
        state, c = update(state, u[t], y[t])
        assert np.allclose(c, preds[t], rtol=1e-12, atol=1e-12)
        assert np.allclose(ravel_pytree(state.model)[0], states[t][0], rtol=1e-10, atol=1e-12)
        assert np.allclose(state.cov, states[t][1], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2])
def test_online_sensitivity_against_finite_differences(n):
    scaling = (0.2, 1.5) if n == 1 else ((0.2, -0.1), (1.5, 0.7))
    model = jd.DRN(3, key=jax.random.PRNGKey(1), n_in=n, n_out=n, output_scaling=scaling)
    u, _ = _record(25, n=n)
    rule = jd.OnlineGradient(0.0)  # parameters held: the carried dc(t)/dx is exact
    state = rule.init(model)
    update = eqx.filter_jit(rule.update)
    for t in range(25):
        state, _ = update(state, u[t], jnp.zeros(()) if n == 1 else jnp.zeros(n))
    x, unravel = ravel_pytree(model)
    out = jax.jit(lambda xx: jnp.reshape(unravel(xx)(u), (25, n))[-1])
    sc = np.asarray(scaling[1]).reshape(-1)
    for o in range(n):
        fd = central_difference(lambda xx, o=o: out(xx)[o], x)
        assert np.allclose(sc[o] * state.s_hist[0][o], fd, rtol=1e-6, atol=1e-8)


def test_stepwise_form_equals_scan_form():
    model = jd.DRN(4, key=jax.random.PRNGKey(0), input_scaling=(0.0, 2.0))
    u, key = _record(60)
    y = jd.DRN(4, key=key)(u)
    gradient = jd.OnlineGradient(0.05, normalised=True, feedback="a posteriori")
    for rule in (jd.OnlineRLS(0.98), gradient):
        # the record in two scans, the second continuing from the first's state
        first = jd.fit_online(model, u[:30], y[:30], rule=rule)
        second = jd.fit_online(model, u[30:], y[30:], rule=rule, state=first.state)
        state = rule.init(model)
        update = eqx.filter_jit(rule.update)
        preds = []
        for t in range(60):
            state, c = update(state, u[t], y[t])
            preds.append(c)
            if t == 29:
                assert tree_allclose(state, first.state, rtol=1e-12, atol=1e-14)
        scan = np.concatenate([first.predictions, second.predictions])
        assert np.allclose(np.stack(preds), scan, rtol=1e-12, atol=1e-14)
        assert tree_allclose(state.model, second.model, rtol=1e-12, atol=1e-14)
        assert tree_allclose(state, second.state, rtol=1e-12, atol=1e-14)


def test_forgetting_one_converges_towards_the_batch_solution():
    teacher = jd.DRN(3, key=jax.random.PRNGKey(5))
    u, key = _record(3000, seed=2)
    y = teacher(u)
    x_teacher, unravel = ravel_pytree(teacher)
    start = unravel(x_teacher + 0.1 * jax.random.normal(key, x_teacher.shape))
    batch = jd.fit(start, u, y, method="lm", epochs=30)
    c_batch = batch.model(u)
    assert float(jnp.sqrt(jnp.mean((c_batch - y) ** 2))) < 1e-4  # the plant is a DRN
    # distance in output space: the DRN's parameters have nearly flat directions
    gap = lambda m: float(jnp.sqrt(jnp.mean((m(u) - c_batch) ** 2)))
    rule = jd.OnlineRLS(1.0)
    first = jd.fit_online(start, u[:1500], y[:1500], rule=rule)
    rest = jd.fit_online(start, u[1500:], y[1500:], rule=rule, state=first.state)
    assert gap(rest.model) < 0.8 * gap(first.model) < 0.05 * gap(start)
    assert rest.interventions["reset"] == 0
    err = np.abs(np.concatenate([first.history["error"], rest.history["error"]]))
    assert err[-500:].mean() < 0.2 * err[:100].mean()


def test_safeguards_act_on_an_exploding_case_instead_of_nan():
    model = jd.DRN(3, key=jax.random.PRNGKey(0))
    u, key = _record(400)
    y = 5.0 * jd.DRN(3, key=key)(u)
    rule = jd.OnlineGradient(1e3)  # far beyond stability: the raw recursion overflows
    with np.errstate(all="ignore"):
        _, states = _reference(model, u, y, lambda cov, psi: (1e3 * psi, cov))
    assert not np.all(np.isfinite(states[-1][0]))
    guarded = jd.fit_online(model, u, y, rule=rule)
    assert np.all(np.isfinite(guarded.predictions))
    assert np.all(np.isfinite(ravel_pytree(guarded.model)[0]))
    assert guarded.interventions["step_clipped"] > 0
    assert guarded.history["step_clipped"].shape == (400,)
    # with the bounds off the always-on guard still refuses the non-finite updates
    bare = jd.fit_online(model, u, y, rule=jd.OnlineGradient(1e3, safeguards=OFF))
    assert bare.interventions["reset"] > 0
    assert np.all(np.isfinite(bare.predictions))
    assert np.all(np.isfinite(ravel_pytree(bare.model)[0]))


def test_covariance_bound_stops_wind_up():
    model = jd.DRN(3, key=jax.random.PRNGKey(0))
    u = jnp.zeros(1200)  # no excitation: P grows as forgetting^-t in most directions
    y = jnp.full(1200, 0.1)
    limited = jd.fit_online(model, u, y, rule=jd.OnlineRLS(0.5))
    assert limited.interventions["cov_limited"] > 0
    n = ravel_pytree(model)[0].size
    assert np.all(limited.history["cov_trace"] <= 1e2 * n * (1 + 1e-12))
    unbounded = jd.fit_online(model, u, y, rule=jd.OnlineRLS(0.5, safeguards=OFF))
    assert unbounded.interventions["reset"] > 0  # overflowed, caught, reset
    assert np.all(np.isfinite(unbounded.state.cov))


def test_ensemble_equals_its_members():
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    models = jd.init_ensemble(keys, 3)
    u, key = _record(50)
    y = jd.DRN(3, key=key)(u)
    result = jd.fit_online(models, u, y, forgetting=0.99)
    assert result.predictions.shape == (2, 50)
    assert result.history["step_clipped"].shape == (2, 50)
    for k in range(2):
        member = jax.tree_util.tree_map(lambda a, k=k: a[k], models)
        one = jd.fit_online(member, u, y, forgetting=0.99)
        assert np.allclose(result.predictions[k], one.predictions, rtol=1e-12, atol=1e-14)
        mk = jax.tree_util.tree_map(lambda a, k=k: a[k], result.model)
        assert tree_allclose(mk, one.model, rtol=1e-12, atol=1e-14)


def test_memory_does_not_grow_with_the_record():
    from jaxdrn._online_fit import _run

    model = jd.DRN(10, key=jax.random.PRNGKey(0))
    rule = jd.OnlineRLS()
    state = rule.init(model)
    run = jax.jit(lambda st, u: _run(rule, st.model, st, u, u))

    def temp(q):
        u = jnp.zeros(q)
        return run.lower(state, u).compile().memory_analysis().temp_size_in_bytes

    assert temp(1000) == temp(20000)


def test_payload_schedule():
    sched = jd.PayloadSchedule((10.0, 20.0, 20.0), (0.0, 1.0, 2.0))
    masses = [float(sched.extra_mass(t)) for t in (0.0, 10.0, 15.0, 19.9, 20.0, 30.0)]
    assert np.allclose(masses, [0.0, 0.0, 0.5, 0.99, 2.0, 2.0])
    arm = jd.ArmParams()
    th, dth, ddth = jnp.array([0.3, -0.2]), jnp.array([0.5, 1.0]), jnp.array([-1.0, 2.0])
    # a constant extra mass is the same torque as PayloadVariation at its peak
    tau = jd.PayloadSchedule((0.0,), (0.7,))(arm, th, dth, ddth, 3.0)
    peak = jd.PayloadVariation(0.7, period=4.0)(arm, th, dth, ddth, 2.0)
    assert np.allclose(tau, peak, rtol=1e-12)
    with pytest.raises(ValueError, match="non-decreasing"):
        jd.PayloadSchedule((2.0, 1.0), (0.0, 1.0))
    with pytest.raises(ValueError, match="one shape"):
        jd.PayloadSchedule((0.0, 1.0), (0.0,))
    with pytest.raises(ValueError, match="masses"):
        jd.PayloadSchedule((0.0,), (-1.0,))


def test_bad_input_is_named():
    model = jd.DRN(2, key=jax.random.PRNGKey(0))
    u = jnp.zeros(10)
    with pytest.raises(ValueError, match="forgetting"):
        jd.OnlineRLS(1.5)
    with pytest.raises(ValueError, match="forgetting"):
        jd.OnlineRLS(0.0)
    with pytest.raises(TypeError, match="forgetting"):
        jd.OnlineRLS("0.9")
    with pytest.raises(ValueError, match="init_cov"):
        jd.OnlineRLS(0.9, init_cov=-1.0)
    with pytest.raises(ValueError, match="learning_rate"):
        jd.OnlineGradient(-1.0)
    with pytest.raises(ValueError, match="max_step"):
        jd.Safeguards(max_step=0.0)
    with pytest.raises(ValueError, match="feedback"):
        jd.OnlineRLS(0.9, feedback="posterior")
    with pytest.raises(TypeError, match="safeguards"):
        jd.OnlineRLS(0.9, safeguards={"max_step": 1.0})
    with pytest.raises(TypeError, match="rule"):
        jd.fit_online(model, u, u, rule="rls")
    with pytest.raises(ValueError, match="not both"):
        jd.fit_online(model, u, u, forgetting=0.9, rule=jd.OnlineRLS())
    with pytest.raises(TypeError, match="model"):
        jd.fit_online("drn", u, u)
    with pytest.raises(TypeError, match="one record"):
        jd.fit_online(model, [u], [u])
    with pytest.raises(ValueError, match="samples"):
        jd.fit_online(model, u, u[:5])
    with pytest.raises(ValueError, match=r"y\[3, 0\] is NaN"):
        jd.fit_online(model, u, u.at[3].set(jnp.nan))
    state = jd.OnlineRLS().init(model)
    with pytest.raises(ValueError, match="u_t"):
        jd.OnlineRLS().update(state, jnp.zeros(3), 0.0)
    with pytest.raises(TypeError, match="state"):
        jd.OnlineRLS().update(model, 0.0, 0.0)
    with pytest.raises(ValueError, match="state"):
        jd.fit_online(model, u, u, state=state, y_init=jnp.zeros(2))
    models = jd.init_ensemble(jax.random.split(jax.random.PRNGKey(0), 2), 2)
    with pytest.raises(TypeError, match="filter_vmap"):
        jd.OnlineRLS().init(models)


@pytest.mark.slow
def test_payload_example_runs(tmp_path):
    import json

    module = load_example("online_payload")
    result = module.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "online_payload.png").stat().st_size > 0
    assert json.loads((tmp_path / "online_payload.json").read_text()) == json.loads(
        json.dumps(result)
    )
    for joints in result["records"].values():
        for entry in joints.values():
            assert all(np.isfinite(entry["online"]["rmse"]))
    drift = result["records"]["drift"]["joint 1"]
    assert drift["online"]["rmse"][3] < drift["frozen"]["rmse"][3]  # it tracks
    # the floor (the plant's deterministic part, schedule known) is what the command allows
    assert 0.0 < drift["floor"]["rmse"][3] < drift["online"]["rmse"][3]
