"""Grey-box identification: forward sensitivities, reparameterisation, recovery, standard errors."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, load_example

import jaxdrn
from jaxdrn import PDServo, default_robot, deterministic_part, fit_physics, physics_problem

DT = 0.05
TRUTH = deterministic_part(default_robot())  # mT 0.25 kg, R 1.16 Ohm, Fc 0.3 N m
Q = 200  # one record length throughout, so the compiled programs are shared
WHERE = lambda r: (r.arm.mT, r.motors.R, r.uncertainty.Fc)  # noqa: E731


def _record(q=Q, seed=0, robot=TRUTH, noise=0.0, t0=0.0):
    u = jaxdrn.make_signal("aprbs", seed, q, dt=DT, amplitude=9.0, hold_min=5, hold_max=20)
    theta = jaxdrn.simulate(robot, u, dt=DT, servo=PDServo(), t0=t0).theta
    if noise:
        theta = theta + noise * jax.random.normal(jax.random.PRNGKey(100 + seed), theta.shape)
    return u, theta


def _guess(factors=(1.5, (0.7, 1.4), 0.6)):
    values = tuple(
        jnp.asarray(v) * jnp.asarray(f) for v, f in zip(WHERE(TRUTH), factors, strict=True)
    )
    return eqx.tree_at(WHERE, TRUTH, values)


def test_gauss_newton_against_finite_differences():
    u, theta = _record(q=Q, noise=1e-3)
    problem, _ = physics_problem(
        _guess(), WHERE, dt=DT, servo=PDServo(), transform=("log", "softplus", "none")
    )
    data = jaxdrn._physics_data.prepare_records(TRUTH, u, theta, dt=DT, dtype=jnp.float64)
    x = problem.coordinates(WHERE(_guess()))
    f, jtj, jtr = eqx.filter_jit(problem.gauss_newton)(x, data)
    loss = jax.jit(lambda z: problem.loss(z, data))
    assert np.isclose(f, loss(x), rtol=1e-12)
    fd = central_difference(lambda z: loss(jnp.asarray(z)), x, eps=1e-6)
    np.testing.assert_allclose(2 * np.asarray(jtr), fd, rtol=1e-6, atol=1e-9)
    grad = jax.jit(jax.grad(loss))(x)  # reverse mode agrees with the forward sensitivities
    np.testing.assert_allclose(2 * np.asarray(jtr), np.asarray(grad), rtol=1e-9, atol=1e-12)
    # J^T J against the Gram matrix of J from central differences of the residuals
    res = jax.jit(lambda z: problem.residuals(z, data))
    cols = []
    for i in range(x.shape[0]):
        e = jnp.zeros_like(x).at[i].set(1e-6)
        cols.append((res(x + e) - res(x - e)) / 2e-6)
    jac = np.stack([np.asarray(c) for c in cols], axis=1)
    np.testing.assert_allclose(np.asarray(jtj), jac.T @ jac, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.asarray(jtr), jac.T @ np.asarray(res(x)), rtol=1e-5, atol=1e-9)


def test_reparameterisation_round_trip():
    problem, _ = physics_problem(_guess(), WHERE, dt=DT, transform=("log", "softplus", "none"))
    values = WHERE(_guess())
    x = problem.coordinates(values)
    for a, b in zip(problem.params(x), values, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13)
    assert problem.names == ("arm.mT", "motors.R[0]", "motors.R[1]", "uncertainty.Fc")
    robot = problem.robot_at(x)
    assert isinstance(robot, jaxdrn.Robot) and np.allclose(robot.motors.R, values[1])
    # positivity: any coordinate maps to a positive value for log and softplus
    p = problem.params(jnp.full_like(x, -50.0))
    assert float(p[0]) > 0 and bool(jnp.all(p[1] > 0))


def test_recovery_noise_free():
    u, theta = _record()
    res = fit_physics(_guess(), u, theta, dt=DT, where=WHERE, servo=PDServo())
    for p, t in zip(res.params, WHERE(TRUTH), strict=True):
        np.testing.assert_allclose(p, t, rtol=1e-5)
    assert res.history["loss"][-1] < 1e-12 * res.history["loss"][0]
    assert isinstance(res.robot, jaxdrn.Robot)


def test_two_records_two_starts_with_validation():
    # two records, the second starting away from rest and later in time; two starting guesses
    # trained together (vmapped), the better by a validation record from another time window
    u1, th1 = _record(seed=1, noise=1e-3)
    x0 = jnp.array([0.2, -0.1, 0.0, 0.0])
    u2 = jaxdrn.make_signal("random_steps", 2, Q, dt=DT, amplitude=9.0, hold_min=5, hold_max=20)
    th2 = jaxdrn.simulate(TRUTH, u2, dt=DT, servo=PDServo(), x0=x0, t0=15.0).theta
    th2 = th2 + 1e-3 * jax.random.normal(jax.random.PRNGKey(7), th2.shape)
    uv, thv = _record(seed=5, noise=1e-3, t0=30.0)
    starts = [WHERE(_guess()), WHERE(_guess((0.5, (1.5, 0.6), 1.5)))]
    res = fit_physics(
        TRUTH,
        [u1, u2],
        [th1, th2],
        dt=DT,
        where=WHERE,
        servo=PDServo(),
        x0=[None, x0],
        t0=[0.0, 15.0],
        starts=starts,
        validation=(uv, thv, None, 30.0),
    )
    assert len(res.start_losses) == 2 and res.start == int(np.argmin(res.start_losses))
    assert "val_loss" in res.history
    for p, s, t in zip(res.params, res.std, WHERE(TRUTH), strict=True):
        assert np.all(np.abs(p - t) < 4 * s)
        assert np.all(s < 0.05 * np.asarray(t))
    assert 0.8e-3 < res.sigma < 1.2e-3


def test_where_errors():
    u, theta = _record()
    kw = dict(dt=DT, servo=PDServo())
    with pytest.raises(ValueError, match="selects nothing"):
        fit_physics(TRUTH, u, theta, where=lambda r: (), **kw)
    with pytest.raises(TypeError, match="selected a CoulombFriction"):
        fit_physics(TRUTH, u, theta, where=lambda r: r.uncertainty, **kw)
    with pytest.raises(ValueError, match="could not select"):
        fit_physics(TRUTH, u, theta, where=lambda r: r.uncertainty.terms, **kw)
    with pytest.raises(ValueError, match="not a leaf"):
        fit_physics(TRUTH, u, theta, where=lambda r: jnp.ones(2), **kw)
    with pytest.raises(ValueError, match="must be > 0"):
        fit_physics(default_robot(), u, theta, where=lambda r: r.arm.mT, **kw)
    with pytest.raises(ValueError, match="transform"):
        fit_physics(TRUTH, u, theta, where=WHERE, transform="exp", **kw)
    with pytest.raises(ValueError, match="theta"):
        fit_physics(TRUTH, u, theta[:10], where=WHERE, **kw)


def test_not_identifiable_named():
    u, theta = _record()
    # R and K_t enter the quasi-static model only as K_t / R: one combination is undetermined
    with pytest.raises(
        ValueError, match=r"motors\.R\[0\].*motors\.K_t\[0\]|motors\.K_t\[0\].*motors\.R\[0\]"
    ):
        fit_physics(
            TRUTH, u, theta, dt=DT, servo=PDServo(), where=lambda r: (r.motors.R, r.motors.K_t)
        )
    # the inductance has no effect without the inductance model
    with pytest.raises(ValueError, match=r"motors\.L\[0\] has no effect"):
        fit_physics(TRUTH, u, theta, dt=DT, servo=PDServo(), where=lambda r: (r.arm.mT, r.motors.L))


def test_non_finite_simulation_is_inf_not_nan():
    u, theta = _record()
    problem, _ = physics_problem(TRUTH, WHERE, dt=DT, servo=PDServo())
    data = jaxdrn._physics_data.prepare_records(TRUTH, u, theta, dt=DT, dtype=jnp.float64)
    x = problem.coordinates(WHERE(TRUTH)).at[1].set(-60.0)  # R = 1e-26 Ohm: the RK4 blows up
    assert float(problem.loss(x, data)) == np.inf


@pytest.mark.slow
def test_standard_errors_match_spread():
    u, theta0 = _record()
    fits = []
    for seed in range(20):
        noise = 1e-3 * jax.random.normal(jax.random.PRNGKey(seed), theta0.shape)
        fits.append(fit_physics(TRUTH, u, theta0 + noise, dt=DT, where=WHERE, servo=PDServo()))
    values = np.array([np.concatenate([np.ravel(p) for p in f.params]) for f in fits])
    stds = np.array([np.concatenate([np.ravel(s) for s in f.std]) for f in fits])
    ratio = values.std(axis=0, ddof=1) / stds.mean(axis=0)
    print("spread / standard error:", ratio)
    # 20 realisations: the sample std is within about +-35 % of the true one (chi distribution)
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio


def test_records_from_arrays_lists_and_measured_records():
    from types import SimpleNamespace

    from jaxdrn._physics_data import prepare_records

    u, theta = _record()
    kw = dict(dt=DT, dtype=jnp.float64)
    (a,) = prepare_records(TRUTH, u, theta, **kw)
    (b,) = prepare_records(TRUTH, SimpleNamespace(u=u, y=theta, dt=DT), None, **kw)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.theta, b.theta)
    two = prepare_records(TRUTH, [u, u], [theta, theta], x0=[None, jnp.ones(4)], t0=[0, 3], **kw)
    np.testing.assert_array_equal(two[1].x0, jnp.ones((2, 2)))
    assert float(two[1].t0) == 3.0
    with pytest.raises(ValueError, match="dt"):
        prepare_records(TRUTH, SimpleNamespace(u=u, y=theta, dt=0.01), None, **kw)
    with pytest.raises(ValueError, match="x0"):
        prepare_records(TRUTH, [u, u], [theta, theta], x0=[None], **kw)
    with pytest.raises(TypeError, match="both"):
        prepare_records(TRUTH, [u], theta, **kw)
    with pytest.raises(ValueError, match=r"theta\[0, 1\] is NaN"):
        prepare_records(TRUTH, u, theta.at[0, 1].set(jnp.nan), **kw)


def test_unstable_substeps_named():
    u, theta = _record()
    with pytest.raises(ValueError, match="substeps"):
        fit_physics(TRUTH, u, theta, dt=DT, where=WHERE, servo=PDServo(), substeps=2)


def test_predicted_std_against_finite_difference_jacobian():
    # an independent route: J by central differences of `simulate` in the physical values (no
    # reparameterisation), cov = noise^2 (J^T J)^-1
    u = _record()[0]
    servo = PDServo()
    std = jaxdrn.predicted_std(TRUTH, u, dt=DT, where=WHERE, noise=1e-3, servo=servo)
    p0 = np.concatenate([np.ravel(v) for v in WHERE(TRUTH)])
    sim = jax.jit(
        lambda p: jaxdrn.simulate(
            eqx.tree_at(WHERE, TRUTH, (p[0], p[1:3], p[3])), u, dt=DT, servo=servo
        ).theta.ravel()
    )
    cols = []
    for i in range(p0.size):
        h = 1e-6 * p0[i]
        e = np.zeros_like(p0)
        e[i] = h
        cols.append((np.asarray(sim(jnp.asarray(p0 + e))) - np.asarray(sim(jnp.asarray(p0 - e))))
                    / (2 * h))  # fmt: skip
    jac = np.stack(cols, axis=1)
    expected = 1e-3 * np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)))
    got = np.concatenate([np.ravel(s) for s in std])
    np.testing.assert_allclose(got, expected, rtol=1e-4)
    with pytest.raises(ValueError, match="noise"):
        jaxdrn.predicted_std(TRUTH, u, dt=DT, where=WHERE, noise=0.0, servo=servo)


def test_sweep_command():
    u = np.asarray(jaxdrn.sweep_command(1000))
    assert u.shape == (1000, 2) and np.max(np.abs(u)) == 10.0
    np.testing.assert_array_equal(u[:, 0], u[:, 1])  # joints in phase by default
    # overshoot 1.2: a dwell at each end for (1.2 - 1) / 1.2 of a half period (200 samples)
    assert np.sum(u[:400, 0] == 10.0) + np.sum(u[:400, 0] == -10.0) in range(64, 70)
    # between the dwells a constant rate: 2 * 12 V per half period
    ramp = np.diff(u[40:160, 0])
    np.testing.assert_allclose(ramp, -24.0 / 200, rtol=1e-12)
    lagged = np.asarray(jaxdrn.sweep_command(400, lag=0.25, overshoot=1.0, amplitude=5.0))
    np.testing.assert_allclose(lagged[100:, 1], lagged[:300, 0], atol=1e-12)
    with pytest.raises(ValueError, match="overshoot"):
        jaxdrn.sweep_command(100, overshoot=0.5)
    with pytest.raises(ValueError, match="period"):
        jaxdrn.sweep_command(100, period=1)


def _start(run):
    # each fitted scalar 20-60 % above or below the truth, drawn per run
    rng = np.random.default_rng(run)
    f = 1.0 + rng.choice([-1.0, 1.0], 4) * rng.uniform(0.2, 0.6, 4)
    p = np.concatenate([np.ravel(v) for v in WHERE(TRUTH)]) * f
    return eqx.tree_at(WHERE, TRUTH, (jnp.asarray(p[0]), jnp.asarray(p[1:3]), jnp.asarray(p[3])))


@pytest.mark.slow
def test_recovery_target_with_the_sweep_input():
    # the target: 1000 servo samples, 1e-3 rad noise, payload, armature resistance and Coulomb
    # friction within 1 % of the truth and the truth within 4 standard errors, from starts
    # 20-60 % away; 16 seeded noise realisations and starts (wall time: benchmarks/physics_recovery)
    u = jaxdrn.sweep_command(1000)
    clean = jaxdrn.simulate(TRUTH, u, dt=DT, servo=PDServo()).theta
    true = np.concatenate([np.ravel(v) for v in WHERE(TRUTH)])
    # the design: every standard error below 1 % / 2.6 (the previous APRBS input: payload 0.83 %)
    se = jaxdrn.predicted_std(TRUTH, u, dt=DT, where=WHERE, noise=1e-3, servo=PDServo())
    assert np.all(np.concatenate([np.ravel(s) for s in se]) / true < 0.01 / 2.6)
    for run in range(16):
        noise = 1e-3 * jax.random.normal(jax.random.PRNGKey(1000 + run), clean.shape)
        res = fit_physics(_start(run), u, clean + noise, dt=DT, where=WHERE, servo=PDServo())
        value = np.concatenate([np.ravel(p) for p in res.params])
        std = np.concatenate([np.ravel(s) for s in res.std])
        assert np.all(np.abs(value / true - 1) < 0.01), (run, value / true - 1)
        assert np.all(np.abs(value - true) < 4 * std), (run, (value - true) / std)


@pytest.mark.slow
def test_grey_box_example_quick(tmp_path):
    example = load_example("identify_physics")
    result = example.main(["--quick", "--out", str(tmp_path)])
    assert set(result["fit"]) == {"training", "validation", "aprbs", "random_steps",
                                  "multisine", "chirp"}  # fmt: skip
    for row in result["fit"].values():
        assert set(row) == set(example.COLUMNS)
    assert (tmp_path / "physics.md").exists() and (tmp_path / "identify_physics.png").exists()
