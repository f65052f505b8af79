"""Residual analysis: correlations against direct sums, verdicts on known residuals, plots."""

import math

import jax
import matplotlib
import numpy as np
import pytest

import jaxdrn
from jaxdrn._resid import Z99, _xcorr_sums

matplotlib.use("Agg")


def _model():
    return jaxdrn.DRN(3, key=jax.random.PRNGKey(0), input_delays=(0, 1), feedback_delays=(1,))


def _record_with(model, extra, q=2000, seed=0):
    """Input, and the model's free run from a non-zero window plus `extra(u, rng)`."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=q)
    y = np.asarray(model(u[1:], u_init=u[:1], y_init=np.array([0.3])))
    y = np.r_[0.3, y] + extra(u, rng)
    return jaxdrn.IOData(u, y, 0.1, input_names="v", output_names="x")


def test_xcorr_sums_match_direct_sums():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=37), rng.normal(size=37)
    got = _xcorr_sums(a, b, 5)
    want = [sum(a[t] * b[t + tau] for t in range(37) if 0 <= t + tau < 37) for tau in range(-5, 6)]
    np.testing.assert_allclose(got, want, atol=1e-10)


def test_white_independent_residuals_pass():
    model = _model()
    r = _record_with(model, lambda u, rng: 0.05 * rng.normal(size=u.shape))
    res = jaxdrn.residual_analysis(model, r, k=math.inf)
    assert res.autocorr.shape == (1, 26) and res.crosscorr.shape == (1, 1, 51)
    assert res.autocorr[0, 0] == pytest.approx(1.0)
    assert res.auto_bound == pytest.approx(Z99 / math.sqrt(r.n_samples - 1))
    # about 1 % of lags fall outside by chance: allow a couple
    assert len(res.auto_outside[0]) <= 2 and len(res.cross_outside[0][0]) <= 2
    np.testing.assert_allclose(res.residuals[:, 0], r.y[1:, 0] - jaxdrn.predict(model, r).y[:, 0])
    assert sum(res.hist_counts[0]) == r.n_samples - 1
    assert "x" in res.verdict() and "v -> x" in res.verdict()


def test_coloured_residuals_fail_whiteness():
    model = _model()

    def ar1(u, rng):
        w = rng.normal(size=u.shape)
        e = np.zeros_like(w)
        for t in range(1, len(w)):
            e[t] = 0.9 * e[t - 1] + w[t]
        return 0.05 * e

    res = jaxdrn.residual_analysis(model, _record_with(model, ar1), k=math.inf)
    assert not res.white and {1, 2, 3} <= set(res.auto_outside[0])
    assert "outside the 99% band" in res.verdict()


def test_unmodelled_input_effect_fails_independence():
    model = _model()
    extra = lambda u, rng: 0.2 * np.r_[np.zeros(3), u[:-3]] + 0.05 * rng.normal(size=u.shape)
    res = jaxdrn.residual_analysis(model, _record_with(model, extra), k=math.inf)
    assert not res.independent and 3 in res.cross_outside[0][0]
    lag3 = res.crosscorr[0, 0, list(res.cross_lags).index(3)]
    assert lag3 > 0.5


def test_several_records_and_one_step(tmp_path):
    model = _model()
    recs = [
        _record_with(model, lambda u, rng: 0.1 * rng.normal(size=u.shape), 300, s) for s in (1, 2)
    ]
    res = jaxdrn.residual_analysis(model, recs, k=1, max_lag=10)
    assert res.residuals.shape == (598, 1) and res.lags[-1] == 10 and res.k == 1
    fig = jaxdrn.plot_residuals(res, tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 0 and len(fig.axes) == 3
    fig, fits = jaxdrn.compare(model, recs, path=tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 0 and len(fits) == 2
    assert "FIT" in fig.axes[0].get_legend().get_texts()[1].get_text()
    assert fits[0][0] == pytest.approx(
        float(jaxdrn.prediction_metrics(model, recs[0])["fit"][0]), rel=1e-6
    )


def test_constant_residual_channel_gives_no_nan():
    model = _model()
    r = _record_with(model, lambda u, rng: 0.0 * u, 200)
    res = jaxdrn.residual_analysis(model, r, k=math.inf, max_lag=5)
    assert np.all(np.isfinite(res.autocorr)) and np.all(np.isfinite(res.crosscorr))


def test_bad_arguments():
    model = _model()
    r = _record_with(model, lambda u, rng: 0.0 * u, 50)
    with pytest.raises(ValueError, match="max_lag"):
        jaxdrn.residual_analysis(model, r, max_lag=0)
    with pytest.raises(ValueError, match="max_lag"):
        jaxdrn.residual_analysis(model, r, max_lag=100)
    with pytest.raises(ValueError, match="bins"):
        jaxdrn.residual_analysis(model, r, bins=0)
    with pytest.raises(TypeError, match="ResidualAnalysis"):
        jaxdrn.plot_residuals(r)
