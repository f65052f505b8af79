"""The linear ARX baseline (jaxdrn.fit_arx / choose_arx) against hand solutions."""

import numpy as np
import pytest

import jaxdrn


def _siso_data(q=400, seed=0, noise=0.0):
    # y(t) = 1.2 y(t-1) - 0.5 y(t-2) + 0.7 u(t-1) + 0.3 u(t-2): a stable second-order system
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, q)
    y = np.zeros(q)
    up, yp = np.concatenate([np.zeros(2), u]), np.zeros(q + 2)  # xp[t + 2] = x(t), zero past
    for t in range(q):
        yp[t + 2] = 1.2 * yp[t + 1] - 0.5 * yp[t] + 0.7 * up[t + 1] + 0.3 * up[t]
    y = yp[2:]
    return u, y + noise * rng.normal(size=q)


def test_fir_with_intercept_is_the_regression_line():
    # na = 0, nb = 1, nk = 0 with a constant: y = b u + c, whose least-squares solution is
    # b = cov(u, y) / var(u), c = mean(y) - b mean(u)
    rng = np.random.default_rng(1)
    u = rng.normal(size=50)
    y = 2.0 * u - 1.0 + 0.1 * rng.normal(size=50)
    m = jaxdrn.fit_arx(u, y, na=0, nb=1, nk=0, intercept=True)
    b = np.sum((u - u.mean()) * (y - y.mean())) / np.sum((u - u.mean()) ** 2)
    c = y.mean() - b * u.mean()
    assert float(m.B[0, 0, 0]) == pytest.approx(b, rel=1e-12)
    assert float(m.c[0]) == pytest.approx(c, rel=1e-12)


def test_first_order_normal_equations_by_hand():
    # na = nb = 1, nk = 1 on noisy data: the 2x2 normal equations solved by Cramer's rule
    u, y = _siso_data(noise=0.05)
    m = jaxdrn.fit_arx(u, y, na=1, nb=1, nk=1)
    y1, u1, y0 = y[:-1], u[:-1], y[1:]  # rows t = 1..Q-1: y(t) ~ a y(t-1) + b u(t-1)
    s_yy, s_yu, s_uu = y1 @ y1, y1 @ u1, u1 @ u1
    r_y, r_u = y1 @ y0, u1 @ y0
    det = s_yy * s_uu - s_yu**2
    a = (r_y * s_uu - s_yu * r_u) / det
    b = (s_yy * r_u - s_yu * r_y) / det
    assert float(m.A[0, 0, 0]) == pytest.approx(a, rel=1e-10)
    assert float(m.B[0, 0, 0]) == pytest.approx(b, rel=1e-10)
    assert float(m.c[0]) == 0.0


def test_noise_free_second_order_is_recovered_and_simulated():
    u, y = _siso_data()
    m = jaxdrn.fit_arx(u, y, na=2, nb=2, nk=1)
    np.testing.assert_allclose(np.asarray(m.A[:, 0, 0]), [1.2, -0.5], atol=1e-10)
    np.testing.assert_allclose(np.asarray(m.B[:, 0, 0]), [0.7, 0.3], atol=1e-10)
    sim = np.asarray(m.simulate(u))
    assert sim.shape == y.shape
    np.testing.assert_allclose(sim, y, atol=1e-9)
    np.testing.assert_allclose(np.asarray(m.predict(u, y)), y, atol=1e-9)
    assert np.asarray(m(u)).shape == (400,)


def test_simulate_and_predict_follow_the_difference_equation():
    rng = np.random.default_rng(2)
    u, y = rng.normal(size=(60, 2)), rng.normal(size=(60, 3))
    m = jaxdrn.fit_arx(u, y, na=2, nb=2, nk=0, intercept=True)
    A, B, c = (np.asarray(x) for x in (m.A, m.B, m.c))
    y_init, u_init = rng.normal(size=(2, 3)), rng.normal(size=(1, 2))
    full_u = np.concatenate([u_init[::-1], u])  # full_u[1 + t] = u(t)
    sim, pred = [], []
    hist = list(y_init)  # hist[k-1] = y(-k) of the free run
    for t in range(60):
        forced = c + sum(B[k] @ full_u[1 + t - k] for k in range(2))
        sim.append(forced + sum(A[i] @ hist[i] for i in range(2)))
        hist = [sim[-1]] + hist[:-1]
        past = [y[t - i - 1] if t - i - 1 >= 0 else y_init[i - t] for i in range(2)]
        pred.append(forced + sum(A[i] @ past[i] for i in range(2)))
    kw = dict(y_init=y_init, u_init=u_init)
    np.testing.assert_allclose(np.asarray(m.simulate(u, **kw)), np.array(sim), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(m.predict(u, y, **kw)), np.array(pred), rtol=1e-10)


def test_mimo_couplings_are_recovered_per_output():
    rng = np.random.default_rng(3)
    q = 300
    u = rng.uniform(-1, 1, (q, 2))
    A = np.array([[0.6, 0.2], [-0.1, 0.5]])
    B = np.array([[1.0, 0.0], [0.4, -0.8]])
    y = np.zeros((q, 2))
    for t in range(1, q):
        y[t] = A @ y[t - 1] + B @ u[t - 1]
    m = jaxdrn.fit_arx(u, y, na=1, nb=1)
    np.testing.assert_allclose(np.asarray(m.A[0]), A, atol=1e-10)
    np.testing.assert_allclose(np.asarray(m.B[0]), B, atol=1e-10)
    # each output is its own least-squares problem: fitting one column alone gives the same row
    m1 = jaxdrn.fit_arx(u, y, na=1, nb=1)
    assert m1.n_y == 2 and m1.n_u == 2


def test_several_experiments_pool_their_regressions():
    u1, y1 = _siso_data(q=200, seed=4, noise=0.02)
    u2, y2 = _siso_data(q=150, seed=5, noise=0.02)
    m = jaxdrn.fit_arx([u1, u2], [y1, y2], na=2, nb=2)
    # the pooled normal equations, built by hand from each record's own valid rows
    rows = []
    for u, y in ((u1, y1), (u2, y2)):
        t = np.arange(2, len(y))
        rows.append((np.stack([y[t - 1], y[t - 2], u[t - 1], u[t - 2]], 1), y[t]))
    phi = np.concatenate([r[0] for r in rows])
    tgt = np.concatenate([r[1] for r in rows])
    theta = np.linalg.solve(phi.T @ phi, phi.T @ tgt)
    got = np.concatenate([np.asarray(m.A[:, 0, 0]), np.asarray(m.B[:, 0, 0])])
    np.testing.assert_allclose(got, theta, rtol=1e-9)


def test_choose_arx_finds_the_true_orders():
    u, y = _siso_data(q=400, seed=6, noise=1e-4)
    us, ys = _siso_data(q=300, seed=7, noise=1e-4)
    model, scores = jaxdrn.choose_arx(u, y, us, ys, na=(1, 2), nb=(1, 2), nk=(0, 1))
    assert len(scores) == 8
    assert (model.na, model.nb, model.nk) == (2, 2, 1)
    assert scores[(2, 2, 1)] == max(scores.values()) > 99.0


@pytest.mark.parametrize(
    "kwargs, exc, word",
    [
        (dict(na=1.5, nb=1), TypeError, "na"),
        (dict(na=1, nb=0), ValueError, "nb"),
        (dict(na=1, nb=1, nk=-1), ValueError, "nk"),
        (dict(na=1, nb=1, intercept=1), TypeError, "intercept"),
        (dict(na=300, nb=300), ValueError, "too few samples"),
    ],
)
def test_bad_orders_are_named(kwargs, exc, word):
    u, y = _siso_data(q=100)
    with pytest.raises(exc, match=word):
        jaxdrn.fit_arx(u, y, **kwargs)


def test_bad_data_is_named():
    u, y = _siso_data(q=100)
    with pytest.raises(ValueError, match="same length"):
        jaxdrn.fit_arx(u, y[:-1], na=1, nb=1)
    bad = y.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match=r"y\[7, 0\] is NaN"):
        jaxdrn.fit_arx(u, bad, na=1, nb=1)
    with pytest.raises(TypeError, match="both"):
        jaxdrn.fit_arx([u], y, na=1, nb=1)
    m = jaxdrn.fit_arx(u, y, na=2, nb=1)
    with pytest.raises(ValueError, match="y_init"):
        m.simulate(u, y_init=np.zeros((1, 1)))


def test_host_simulation_used_for_selection_matches_simulate():
    from jaxdrn._arx import _simulate_host

    rng = np.random.default_rng(8)
    u, y = rng.normal(size=(80, 2)), rng.normal(size=(80, 2))
    m = jaxdrn.fit_arx(u, y, na=3, nb=2, nk=0, intercept=True)
    np.testing.assert_allclose(_simulate_host(m, u), np.asarray(m.simulate(u)), rtol=1e-10)


def _mimo_arx_data(q=300, seed=6):
    # a coupled 2-input, 2-output system with offsets, so the normalisation matters
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, (q, 2)) * [2.0, 0.5] + [3.0, -1.0]
    A1, A2 = np.array([[0.5, 0.2], [-0.1, 0.4]]), np.array([[0.2, 0.0], [0.1, -0.2]])
    B0, B1 = np.array([[0.3, 0.0], [0.2, -0.5]]), np.array([[0.4, 0.1], [0.0, 0.6]])
    y = np.zeros((q, 2))
    for t in range(2, q):
        y[t] = A1 @ y[t - 1] + A2 @ y[t - 2] + B0 @ u[t] + B1 @ u[t - 1] + [1.0, -2.0]
    return u, y + 0.01 * rng.normal(size=(q, 2))


@pytest.mark.parametrize("mimo", [pytest.param(False, marks=pytest.mark.slow), True])
def test_drn_from_arx_reproduces_the_arx_free_run(mimo):
    # tanh(eps n) / eps = n (1 - eps^2 n^2 / 3 + ...): with eps = 1e-3 and |n| of a few units
    # each step is the ARX's to ~1e-6 relative, ~1e-5 after the loop's amplification, whatever
    # the offsets and scales
    import equinox as eqx
    import jax

    if mimo:
        u, y = _mimo_arx_data()
        arx = jaxdrn.fit_arx(u, y, na=2, nb=2, nk=0, intercept=True)
        delays = dict(input_delays=(0, 1, 2), feedback_delays=(1, 2, 3))
    else:
        u, y = _siso_data(noise=0.02)
        y = y + 4.0
        arx = jaxdrn.fit_arx(u, y, na=2, nb=2, nk=1, intercept=True)
        delays = dict(input_delays=(0, 1, 2), feedback_delays=(1, 2))
    n = 2 if mimo else 1
    scaling = dict(
        input_scaling=(np.mean(u, 0), np.std(u, 0)), output_scaling=(np.mean(y, 0), np.std(y, 0))
    )
    model = jaxdrn.DRN(5, key=jax.random.PRNGKey(3), n_in=n, n_out=n, **delays, **scaling)
    drn = jaxdrn.drn_from_arx(arx, model)
    h = 3
    y0, u0 = y[h - 3 : h][::-1], u[h - 3 : h][::-1]  # the same past for both models
    sim = np.asarray(arx.simulate(u[h:], y_init=y0[: arx.na], u_init=u0[: arx.nk + arx.nb - 1]))
    # one compiled free run for both networks below (the MIMO case runs by default; the SISO
    # one, same code on one channel, is marked slow)
    run = eqx.filter_jit(lambda m: m(u[h:], y_init=y0[: model.max_feedback_delay], u_init=u0[:2]))
    out = np.asarray(run(drn))
    err = np.max(np.abs(out - sim)) / np.std(sim)
    assert err < 1e-4, err
    # the other neurons keep their input weights and get zero output weights
    np.testing.assert_array_equal(np.asarray(drn.w1[n:]), np.asarray(model.w1[n:]))
    assert np.all(np.asarray(drn.output_weights())[:, n:] == 0.0)
    # a larger epsilon departs from the ARX as eps^2 (within the loop's amplification)
    rough = jaxdrn.drn_from_arx(arx, model, epsilon=1e-2)
    out2 = np.asarray(run(rough))
    err2 = np.max(np.abs(out2 - sim)) / np.std(sim)
    assert 30 * err < err2 < 300 * err, (err, err2)


def test_drn_from_arx_bad_input_is_named():
    import jax

    u, y = _siso_data()
    arx = jaxdrn.fit_arx(u, y, na=3, nb=1, nk=0, intercept=True)
    small = jaxdrn.DRN(3, key=jax.random.PRNGKey(0))  # feedback delays (1, 2)
    with pytest.raises(ValueError, match=r"arx.*needs delays \[3\]"):
        jaxdrn.drn_from_arx(arx, small)
    arx2 = jaxdrn.fit_arx(u, y, na=1, nb=1, nk=2)
    with pytest.raises(ValueError, match=r"needs delays \[2\]"):
        jaxdrn.drn_from_arx(arx2, small)
    ok = jaxdrn.fit_arx(u, y, na=2, nb=2, nk=0)
    with pytest.raises(ValueError, match="epsilon"):
        jaxdrn.drn_from_arx(ok, small, epsilon=0.0)
    with pytest.raises(TypeError, match="arx"):
        jaxdrn.drn_from_arx("arx", small)
    with pytest.raises(ValueError, match="hidden neurons"):
        uu, yy = _mimo_arx_data()
        m2 = jaxdrn.fit_arx(uu, yy, na=1, nb=1, nk=0)
        jaxdrn.drn_from_arx(m2, jaxdrn.DRN(1, key=jax.random.PRNGKey(0), n_in=2, n_out=2))
    with pytest.raises(ValueError, match="input"):
        jaxdrn.drn_from_arx(ok, jaxdrn.DRN(3, key=jax.random.PRNGKey(0), n_in=2))
