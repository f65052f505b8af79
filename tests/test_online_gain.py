"""The RLS gain for several outputs: the unrolled small-system path and the LAPACK path."""

import jax
import numpy as np
import pytest

import jaxdrn as jd


@pytest.mark.parametrize("n_out", [1, 2, 3, 5])
def test_rls_gain_is_the_textbook_update(n_out):
    rng = np.random.default_rng(n_out)
    n = 7
    a = rng.normal(size=(n, n))
    cov = a @ a.T / n + 0.1 * np.eye(n)
    psi, e, lam = rng.normal(size=(n_out, n)), rng.normal(size=n_out), 0.97
    rule = jd.OnlineRLS(lam)
    dx, new, trace = jax.jit(lambda c, p, r: rule.gain(c, p, r))(cov, psi, e)
    k = cov @ psi.T @ np.linalg.inv(lam * np.eye(n_out) + psi @ cov @ psi.T)
    want = (cov - k @ psi @ cov) / lam
    assert np.allclose(dx, k @ e, rtol=1e-10, atol=1e-12)
    assert np.allclose(new, want, rtol=1e-10, atol=1e-12)
    assert np.array_equal(np.asarray(new), np.asarray(new).T)  # exactly symmetric
    assert np.isclose(trace, np.trace(want), rtol=1e-10)
