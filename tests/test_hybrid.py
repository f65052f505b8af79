"""The hybrid physics + DRN model: physics at initialisation, sensitivities, training, save/load."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, tree_allclose

import jaxdrn
from jaxdrn import HybridModel, PDServo, default_robot, deterministic_part
from jaxdrn._hybrid import HybridProblem, hybrid_x
from jaxdrn._physics_data import prepare_records

DT = 0.05
TRUTH = deterministic_part(default_robot())
BARE = eqx.tree_at(lambda r: r.uncertainty, TRUTH, None, is_leaf=lambda x: x is None)
Q = 150
JOINT = lambda r: (r.arm.mT, r.uncertainty.Fc)  # noqa: E731


def _data(robot=TRUTH, seed=0):
    u = jaxdrn.make_signal("aprbs", seed, Q, dt=DT, amplitude=9.0, hold_min=5, hold_max=20)
    return u, jaxdrn.simulate(robot, u, dt=DT, servo=PDServo()).theta


def _hybrid(robot=BARE, seed=0, hidden=3):
    return HybridModel(robot, key=jax.random.PRNGKey(seed), hidden=hidden, servo=PDServo(), dt=DT)


def test_untrained_hybrid_is_the_physics():
    u, theta = _data()
    out = _hybrid(TRUTH)(u)
    assert out.shape == (Q, 2)
    np.testing.assert_allclose(out, theta, rtol=0, atol=1e-13)


def test_gauss_newton_against_finite_differences():
    # the joint problem: x holds two physics coordinates, then every network weight (the
    # network-only problem is the same rollout with no physics part)
    from jaxdrn._physics import physics_problem

    u, theta = _data()
    wrong = eqx.tree_at(JOINT, TRUTH, (jnp.asarray(0.35), jnp.asarray(0.25)))
    model = eqx.tree_at(lambda m: m.robot, _trained_like(), wrong)
    physics, _ = physics_problem(wrong, JOINT, dt=DT, servo=PDServo())
    problem = HybridProblem(model, physics)
    data = prepare_records(TRUTH, u, theta, dt=DT, dtype=jnp.float64)
    x = hybrid_x(model, physics)
    assert x.shape == (physics.n_params + jaxdrn._hybrid.n_weights(model),)
    np.testing.assert_allclose(x[:2], jnp.log(jnp.array([0.35, 0.25])), rtol=1e-14)
    np.testing.assert_array_equal(x[2:], hybrid_x(model))
    f, jtj, jtr = eqx.filter_jit(problem.gauss_newton)(x, data)
    loss = jax.jit(lambda z: problem.loss(z, data))
    assert np.isclose(f, loss(x), rtol=1e-12)
    fd = central_difference(lambda z: loss(jnp.asarray(z)), x, eps=1e-6)
    np.testing.assert_allclose(2 * np.asarray(jtr), fd, rtol=1e-5, atol=1e-9)
    grad = jax.jit(jax.grad(loss))(x)  # reverse mode agrees with the forward sensitivities
    np.testing.assert_allclose(2 * np.asarray(jtr), np.asarray(grad), rtol=1e-9, atol=1e-12)


def test_hybrid_learns_missing_friction_torque():
    # the physics lacks the Coulomb friction; the DRN torque must make up for it
    u, theta = _data()
    model = _hybrid()
    before = float(jnp.sum((model(u) - theta) ** 2))
    res = jaxdrn.fit_hybrid(model, u, theta)
    after = float(jnp.sum((res.model(u) - theta) ** 2))
    assert after < 0.05 * before
    assert isinstance(res.model, HybridModel)
    fit = jaxdrn.metrics(theta, res.model(u))["fit"]
    assert np.all(fit > 90)


def test_hybrid_bad_input():
    with pytest.raises(TypeError, match="robot"):
        HybridModel("robot", key=jax.random.PRNGKey(0), dt=DT)
    with pytest.raises(ValueError, match="dt"):
        HybridModel(BARE, key=jax.random.PRNGKey(0), dt=0.0)
    with pytest.raises(ValueError, match="u"):
        _hybrid()(jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="free run"):
        _hybrid()(jnp.ones((5, 2)), mode="series-parallel")
    with pytest.raises(TypeError, match="HybridModel"):
        jaxdrn.fit_hybrid(
            jaxdrn.DRN(2, key=jax.random.PRNGKey(0)), jnp.ones((5, 2)), jnp.ones((5, 2))
        )


def test_save_load_round_trip(tmp_path):
    import io
    import json

    from jaxdrn._hybrid_io import hybrid_config, hybrid_template

    model = _hybrid(TRUTH)  # shapes shared with the other tests: one compilation
    model = eqx.tree_at(lambda m: m.drn.w2, model, 0.1 * jnp.ones_like(model.drn.w2))
    cfg = json.loads(json.dumps(hybrid_config(model)))
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, model)
    buf.seek(0)
    loaded = eqx.tree_deserialise_leaves(buf, hybrid_template(cfg))
    assert tree_allclose(loaded, model, rtol=0, atol=0)
    u = _data()[0]
    np.testing.assert_array_equal(loaded(u), model(u))
    user = eqx.tree_at(
        lambda r: r.uncertainty,
        BARE,
        jaxdrn.UserTerm(lambda *a: jnp.zeros(2)),
        is_leaf=lambda x: x is None,
    )
    with pytest.raises(TypeError, match="UserTerm"):
        hybrid_config(_hybrid(user))


def test_save_model_load_model(tmp_path):
    model = _hybrid(TRUTH)
    model = eqx.tree_at(lambda m: m.drn.w2, model, 0.1 * jnp.ones_like(model.drn.w2))
    path = tmp_path / "hybrid.jaxdrn"
    jaxdrn.save_model(path, model)
    loaded = jaxdrn.load_model(path)
    assert isinstance(loaded, HybridModel)
    assert tree_allclose(loaded, model, rtol=0, atol=0)
    u = _data()[0]
    np.testing.assert_array_equal(loaded(u), model(u))


def test_evaluate_accepts_the_hybrid():
    u, theta = _data()
    model = _hybrid(TRUTH)
    scores = jaxdrn.evaluate(model, u, theta)
    np.testing.assert_allclose(scores["fit"], 100.0, atol=1e-8)
    with pytest.raises(ValueError, match="free run"):
        jaxdrn.evaluate(model, u, theta, mode="one-step")


def _trained_like():
    # non-zero output weights, so the torque and its fed-back history matter
    model = _hybrid(TRUTH)
    return eqx.tree_at(
        lambda m: (m.drn.w2, m.drn.b2),
        model,
        (0.3 * jnp.ones_like(model.drn.w2), jnp.array([0.05, -0.02])),
    )


def test_predict_k_steps_against_a_plain_loop():
    from jaxdrn import _hybrid as H

    u, theta = _data()
    record = jaxdrn.IOData(u, theta, DT)
    model = _trained_like()
    # free run: the state from the window (angles y[1], velocity (y[1] - y[0]) / dt), t0 = 2 dt
    x0 = jnp.concatenate([theta[1], (theta[1] - theta[0]) / DT])
    free = model.simulate(u[2:], x0=x0, t0=2 * DT)[0]
    np.testing.assert_allclose(jaxdrn.predict(model, record).y, free, rtol=0, atol=1e-12)
    np.testing.assert_allclose(jaxdrn.predict(model, record, 10_000).y, free, atol=1e-12)
    free_c = H._rollout_states(model, u[2:], jnp.reshape(x0, (2, 2)), 2 * DT)[1]
    k = 3
    pred = jaxdrn.predict(model, record, k).y
    sample = eqx.filter_jit(H._sample)
    assert pred.shape == (Q - 2, 2)
    for n in (0, 1, 2, 7, Q - 3):
        if n < k - 1:  # fewer than k samples after the window: predicted from the window
            ref = free[n]
        else:  # re-started k samples earlier from the measured state, past torques of the free run
            j = n - k + 1
            x = jnp.stack([theta[1 + j], (theta[1 + j] - theta[j]) / DT])
            past = jnp.stack([free_c[j - 1] if j >= 1 else jnp.zeros(2)])
            for i in range(k):
                x, past, _ = sample(model, x, past, u[2 + j + i], (2 + j + i) * DT)
            ref = x[0]
        np.testing.assert_allclose(pred[n], ref, rtol=0, atol=1e-12)
    two = jaxdrn.predict(model, [record, record], k)
    assert len(two) == 2
    np.testing.assert_array_equal(two[1].y, pred)
    assert math.isclose(float(jaxdrn.evaluate(model, record)["initial_window"]), 2)


def test_residual_analysis_and_compare_accept_the_hybrid():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u, theta = _data()
    theta = theta + 1e-3 * jax.random.normal(jax.random.PRNGKey(3), theta.shape)
    record = jaxdrn.IOData(u, theta, DT)
    model = _hybrid(TRUTH)  # the true physics: free-run residuals are the sensor noise
    scores = jaxdrn.evaluate(model, record)
    assert np.all(scores["free_run"]["fit"] > 99) and np.all(scores["k_step"]["fit"] > 95)
    res = jaxdrn.residual_analysis(model, record, k=math.inf, max_lag=10)
    assert res.residuals.shape == (Q - 2, 2)
    assert np.all(np.abs(res.residuals).max(axis=0) < 5e-3)
    fig, fits = jaxdrn.compare(model, record)
    assert np.all(fits[0] > 99)
    plt.close(fig)
    with pytest.raises(ValueError, match="initial window"):
        jaxdrn.predict(model, jaxdrn.IOData(u[:2], theta[:2], DT))
    with pytest.raises(ValueError, match="dt"):
        jaxdrn.predict(model, jaxdrn.IOData(u, theta, 0.01))
    with pytest.raises(TypeError, match="DRN"):
        jaxdrn.predict("model", record)


@pytest.mark.slow
def test_joint_fit_recovers_the_payload():
    u, theta = _data()
    wrong = eqx.tree_at(JOINT, TRUTH, (jnp.asarray(0.35), jnp.asarray(0.25)))
    res = jaxdrn.fit_hybrid(_hybrid(wrong), u, theta, where=JOINT)
    assert res.names == ("arm.mT", "uncertainty.Fc")
    assert abs(float(res.model.robot.arm.mT) - 0.25) < 0.02
    assert float(jnp.sum((res.model(u) - theta) ** 2)) < 1e-6
