"""Weight decay and MacKay's re-estimation; the series-parallel (one-step) problem."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference
from jax.flatten_util import ravel_pytree

import jaxdrn
from jaxdrn._predict import initial_window
from jaxdrn._regularise import WeightDecay, mackay_update
from jaxdrn._series import OneStepProblem, one_step_data


def _records(model, n=2, q=40):
    rng = np.random.default_rng(0)
    shape = lambda i, c: (q + i, c)
    return [
        jaxdrn.IOData(
            rng.normal(size=shape(i, model.n_in)), rng.normal(size=shape(i, model.n_out)), 0.1
        )
        for i in range(n)
    ]


def _model(n_in=2, n_out=2):
    return jaxdrn.DRN(
        3, key=jax.random.PRNGKey(2), n_in=n_in, n_out=n_out, feedback_delays=(1, 3),
        input_scaling=(0.1, 2.0), output_scaling=(-0.2, 0.5),
    )  # fmt: skip


def test_one_step_loss_matches_series_parallel_run():
    model = _model()
    recs = _records(model)
    data = one_step_data(model, recs, block=16)
    assert data.z_in.shape[0] % 16 == 0
    x = ravel_pytree(model)[0]
    want = 0.0
    for r in recs:
        u_init, y_init, u, y = initial_window(model, r)
        c = model(u, u_init=u_init, y_init=y_init, y=y, mode="series-parallel")
        want += float(jnp.sum((y - c) ** 2))
    assert float(OneStepProblem(model, block=16).loss(x, data)) == pytest.approx(want, rel=1e-10)


@pytest.mark.parametrize("lam", [0.3])
def test_gauss_newton_against_finite_differences(lam):
    model = _model(1, 1)
    recs = _records(model, n=1, q=20)
    problem = WeightDecay(OneStepProblem(model, block=8))
    data = (one_step_data(model, recs, block=8), jnp.asarray(lam))
    x = ravel_pytree(model)[0]
    f, jtj, jtr = eqx.filter_jit(problem.gauss_newton)(x, data)
    assert float(f) == pytest.approx(float(problem.loss(x, data)), rel=1e-12)
    loss = jax.jit(lambda xx: problem.loss(xx, data))
    g = central_difference(lambda xx: loss(jnp.asarray(xx)), x)
    np.testing.assert_allclose(2.0 * np.asarray(jtr), g, rtol=1e-6, atol=1e-8)
    # J^T J against the Jacobian of all residuals at once (plus lam I)
    inner = OneStepProblem(model, block=8)
    jac = jax.jit(jax.jacobian(lambda xx: inner._residuals(xx, *data[0])))(x)
    np.testing.assert_allclose(jtj, jac.T @ jac + lam * np.eye(x.shape[0]), rtol=1e-10, atol=1e-12)
    f2, grad = problem.loss_and_grad(x, data)
    np.testing.assert_allclose(grad, g, rtol=1e-6, atol=1e-8)


def _log_evidence(phi, y, a, b):
    """ln p(y | alpha, beta) of y = phi w + e, F = b |e|^2 + a |w|^2 (Foresee-Hagan scaling)."""
    n, p = phi.shape
    h = 2 * b * phi.T @ phi + 2 * a * np.eye(p)
    w = np.linalg.solve(h, 2 * b * phi.T @ y)
    f = b * np.sum((y - phi @ w) ** 2) + a * w @ w
    # ln p = P/2 ln(a/pi) + N/2 ln(b/pi) - F(w_MP) - 1/2 ln det(H / (2 pi)), constants dropped
    logdet = np.linalg.slogdet(h / (2 * np.pi))[1]
    return 0.5 * p * np.log(a / np.pi) + 0.5 * n * np.log(b / np.pi) - f - 0.5 * logdet


def test_mackay_fixed_point_maximises_the_evidence():
    # linear model: the re-estimation's fixed point is the evidence maximum (exact case)
    rng = np.random.default_rng(0)
    n, p = 60, 8
    phi = rng.normal(size=(n, p))
    y = phi @ (rng.normal(size=p) * np.r_[1, 1, 1, 0.1, 0.1, 0.01, 0.01, 0.01]) + 0.3 * rng.normal(
        size=n
    )
    a, b = 1.0, 1.0
    for _ in range(200):
        h = 2 * b * phi.T @ phi + 2 * a * np.eye(p)
        w = np.linalg.solve(h, 2 * b * phi.T @ y)
        e_d, e_w = np.sum((y - phi @ w) ** 2), w @ w
        a, b, gamma = (float(v) for v in mackay_update(jnp.asarray(phi.T @ phi), e_d, e_w, n, a, b))
    assert 0 < gamma < p
    best = _log_evidence(phi, y, a, b)
    for da in (0.8, 1.25):
        assert _log_evidence(phi, y, a * da, b) < best
        assert _log_evidence(phi, y, a, b * da) < best
    # gamma = sum of lambda_i / (lambda_i + 2 alpha) over the eigenvalues of 2 beta phi^T phi
    lam = np.linalg.eigvalsh(2 * b * phi.T @ phi)
    assert gamma == pytest.approx(float(np.sum(lam / (lam + 2 * a))), rel=1e-6)


def test_mackay_update_vmaps_over_members():
    rng = np.random.default_rng(1)
    jtj = np.stack([m.T @ m for m in rng.normal(size=(3, 10, 4))])
    out = jax.vmap(mackay_update, in_axes=(0, 0, 0, None, 0, 0))(
        jnp.asarray(jtj), jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5, 1.0, 2.0]), 10,
        jnp.ones(3), jnp.ones(3),
    )  # fmt: skip
    for i in range(3):
        one = mackay_update(
            jnp.asarray(jtj[i]), [1.0, 2.0, 3.0][i], [0.5, 1.0, 2.0][i], 10, 1.0, 1.0
        )
        np.testing.assert_allclose([o[i] for o in out], one, rtol=1e-12)
    assert all(
        math.isfinite(float(v)) for v in mackay_update(jnp.asarray(jtj[0]), 0.0, 0.0, 10, 1.0, 1.0)
    )


class _Linear(jaxdrn.AbstractProblem):
    """r = A x - y: E_D = |r|^2 (a tiny problem whose trainbr epoch is easy to write by hand)."""

    def loss(self, x, data):
        a, y = data
        r = a @ x - y
        return r @ r

    def gauss_newton(self, x, data):
        a, y = data
        r = a @ x - y
        return r @ r, a.T @ a, a.T @ r


def _trainbr_by_hand(a, y, x, alpha, beta, mu, epochs):
    """MATLAB trainbr's epochs written out in NumPy (mu_dec 0.1, mu_inc 10)."""
    n, p = a.shape
    for _ in range(epochs):
        r = a @ x - y
        jj, je = a.T @ a, a.T @ r
        perf = beta * (r @ r) + alpha * (x @ x)
        while True:
            dx = -np.linalg.solve(beta * jj + (mu + alpha) * np.eye(p), beta * je + alpha * x)
            x2 = x + dx
            sse2, ssx2 = np.sum((a @ x2 - y) ** 2), x2 @ x2
            if beta * sse2 + alpha * ssx2 < perf:
                mu = max(mu * 0.1, 1e-20)
                break
            mu *= 10.0
        gamma = p - alpha * np.trace(np.linalg.inv(beta * jj + alpha * np.eye(p)))
        x, alpha, beta = x2, gamma / (2 * ssx2), (n - gamma) / (2 * sse2)
    return x, alpha, beta, gamma, mu


def test_trainbr_epochs_match_a_hand_computed_update():
    from jaxdrn._regularise import train_bayes
    from jaxdrn._stop import stop_reason

    rng = np.random.default_rng(3)
    n, p = 30, 4
    a = rng.normal(size=(n, p))
    y = a @ np.array([1.0, -0.5, 0.02, 0.0]) + 0.2 * rng.normal(size=n)
    xs = rng.normal(size=(2, p))
    alpha, beta = np.array([0.01, 0.5]), np.array([2.0, 1.0])
    data = (jnp.asarray(a), jnp.asarray(y))
    out = train_bayes(
        _Linear(), jnp.asarray(xs), data, data, n, alpha=jnp.asarray(alpha),
        beta=jnp.asarray(beta), optimiser=jaxdrn.LevenbergMarquardt(mu=1.0),
        stopping=jaxdrn.Stopping(epochs=3, max_fail=100, min_grad=0.0),
    )  # fmt: skip
    for i in range(2):
        want = _trainbr_by_hand(a, y, xs[i], alpha[i], beta[i], 1.0, 3)
        hyper = out.opt_state
        got = (out.x[i], hyper.alpha[i], hyper.beta[i], hyper.gamma[i], out.mu[i])
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(np.asarray(g), w, rtol=1e-10)
        assert 0 < float(hyper.gamma[i]) < p
        assert int(out.epoch[i]) == 3 and stop_reason(out.stop[i]) == "epochs"


# An ensemble trainbr fit in a fresh process, under a timeout: the LM step's and MacKay's batched
# Cholesky factorisations, left independent, ran at once on XLA:CPU's intra-op pool and
# deadlocked (jax 0.10.2, 2 cores: 2 of 2 such fits hung before the dependency in bayes_epoch).
TRAINBR_CHILD = """
import jax, numpy as np, jaxdrn
jax.config.update("jax_enable_x64", True)
data = jaxdrn.make_dataset()
keys = jax.random.split(jax.random.key(1), 32)
models = jaxdrn.init_ensemble(keys, 8, n_in=1, n_out=1, input_scaling=(0.0, 10.0),
                              output_scaling=(0.0, 1.57))
rec = lambda u, y: jaxdrn.IOData(u[:, 0], y[:, 0], data.dt)
res = jaxdrn.fit_records(models, rec(data.u_train, data.y_train), [rec(data.u_val, data.y_val)],
                         training="open-closed", regularisation="bayes", epochs=100,
                         warm_start_epochs=100, max_fail=6)
assert np.all(np.isfinite(np.asarray(res.decay)))
print("OK")
"""


@pytest.mark.slow
def test_trainbr_ensemble_does_not_hang():
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", TRAINBR_CHILD], capture_output=True, text=True, timeout=240
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("OK"), proc.stderr[-3000:]
