"""Residual analysis (as MATLAB's `resid`) and the measured-vs-model `compare` plot.

A good model leaves residuals e(t) = y(t) - y_hat(t) that are white (no autocorrelation at lags
tau != 0) and independent of past inputs (no input-residual cross-correlation). Both tests use 99 %
bands: under the hypothesis the normalised autocorrelation at each lag is approximately N(0, 1/N)
and the cross-correlation N(0, P/N) with P = sum_k rho_ee(k) rho_uu(k) (Ljung, System
Identification, 2nd ed., Sec. 16.6), which widens the band for coloured inputs. By chance about 1 %
of the lags fall outside even for a perfect model.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._data import as_records
from ._predict import check_k, check_model, measured_tail, predict

Z99 = 2.5758293035489  # two-sided 99 % quantile of N(0, 1)


def _xcorr_sums(a: np.ndarray, b: np.ndarray, max_lag: int) -> np.ndarray:
    """sum_t a(t) b(t + tau) for tau = -max_lag..max_lag, via FFT (a, b: (N,))."""
    n = a.shape[0]
    size = 1 << int(2 * n - 1).bit_length()
    spec = np.conj(np.fft.rfft(a, size)) * np.fft.rfft(b, size)
    full = np.fft.irfft(spec, size)
    lags = np.arange(-max_lag, max_lag + 1)
    out = np.zeros(lags.shape)
    ok = np.abs(lags) < n
    out[ok] = full[lags[ok] % size]
    return out


@dataclasses.dataclass
class ResidualAnalysis:
    """Outcome of `residual_analysis`.

    **Attributes:**

    - `k`: the prediction horizon of the residuals (1: one-step-ahead, inf: free run).
    - `residuals`: the pooled residuals of all records, (N, n_out).
    - `lags`: 0..max_lag; `cross_lags`: -max_lag..max_lag.
    - `autocorr`: normalised residual autocorrelation, (n_out, max_lag + 1) (lag 0 is 1).
    - `crosscorr`: normalised input-residual correlation rho_ue(tau) = E u(t) e(t + tau),
      (n_in, n_out, 2 max_lag + 1); tau > 0 is the input's effect on later residuals.
    - `auto_bound`: the 99 % band of `autocorr`, a float.
    - `cross_bound`: the 99 % bands of `crosscorr`, (n_in, n_out).
    - `auto_outside`: per output, the lags tau != 0 outside the band.
    - `cross_outside`: per (input, output) pair, the lags outside the band.
    - `hist_counts`, `hist_edges`: the error histogram per output (lists of arrays).
    - `input_names`, `output_names`: channel names.
    """

    k: float
    residuals: np.ndarray
    lags: np.ndarray
    cross_lags: np.ndarray
    autocorr: np.ndarray
    crosscorr: np.ndarray
    auto_bound: float
    cross_bound: np.ndarray
    auto_outside: list
    cross_outside: list
    hist_counts: list
    hist_edges: list
    input_names: tuple
    output_names: tuple

    @property
    def white(self) -> bool:
        """True when no autocorrelation lag tau != 0 falls outside its band."""
        return not any(len(v) for v in self.auto_outside)

    @property
    def independent(self) -> bool:
        """True when no input-residual cross-correlation lag falls outside its band."""
        return not any(len(v) for row in self.cross_outside for v in row)

    def verdict(self) -> str:
        """A few lines saying which lags fall outside the 99 % bands."""
        m = len(self.lags) - 1
        lines = []
        for o, name in enumerate(self.output_names):
            out = self.auto_outside[o]
            lines.append(
                f"residual autocorrelation of {name}: "
                + (f"lags {list(out)} outside the 99% band ({len(out)} of {m})" if len(out)
                   else f"all {m} lags inside the 99% band (white)")
            )  # fmt: skip
            for i, iname in enumerate(self.input_names):
                out = self.cross_outside[i][o]
                lines.append(
                    f"cross-correlation {iname} -> {name}: "
                    + (f"lags {list(out)} outside the 99% band ({len(out)} of {2 * m + 1})"
                       if len(out) else "all lags inside the 99% band (independent)")
                )  # fmt: skip
        return "\n".join(lines)


def residual_analysis(model, data, *, k=1, max_lag: int = 25, bins: int = 30) -> ResidualAnalysis:
    """Residual whiteness and input-residual independence tests with 99 % bands.

    **Arguments:**

    - `model`: a trained DRN or `HybridModel`.
    - `data`: test records, an `IOData` or a list of them (not the training data, for an honest
      test). Each record's initial window is measured, not predicted.
    - `k`: horizon of the residuals: 1 (one-step-ahead prediction errors, as MATLAB's `resid`)
      or `math.inf` (free-run simulation errors).
    - `max_lag`: largest lag tested.
    - `bins`: bins of the error histogram.

    **Returns:** a `ResidualAnalysis`.
    """
    check_model(model)
    k = check_k(k)
    if isinstance(max_lag, bool) or not isinstance(max_lag, (int, np.integer)) or max_lag < 1:
        raise ValueError(f"`max_lag` must be an integer >= 1; got {max_lag!r}.")
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or bins < 1:
        raise ValueError(f"`bins` must be an integer >= 1; got {bins!r}.")
    records = as_records(data)
    pred = predict(model, records, k)
    meas = measured_tail(model, records)
    es = [r.y - p.y for r, p in zip(meas, pred, strict=True)]
    us = [r.u for r in meas]
    e_all, u_all = np.concatenate(es), np.concatenate(us)
    n = e_all.shape[0]
    if n <= max_lag:
        raise ValueError(f"`max_lag`={max_lag} needs more than {max_lag} residuals; got {n}.")
    e_mean, u_mean = e_all.mean(axis=0), u_all.mean(axis=0)
    n_in, n_out, width = u_all.shape[1], e_all.shape[1], 2 * max_lag + 1

    # Correlation sums per record (no products across record boundaries), pooled.
    ree = np.zeros((n_out, width))
    ruu = np.zeros((n_in, width))
    rue = np.zeros((n_in, n_out, width))
    for e, u in zip(es, us, strict=True):
        e, u = e - e_mean, u - u_mean
        for o in range(n_out):
            ree[o] += _xcorr_sums(e[:, o], e[:, o], max_lag)
            for i in range(n_in):
                rue[i, o] += _xcorr_sums(u[:, i], e[:, o], max_lag)
        for i in range(n_in):
            ruu[i] += _xcorr_sums(u[:, i], u[:, i], max_lag)
    e0 = ree[:, max_lag].copy()
    u0 = ruu[:, max_lag].copy()
    # A constant channel (zero variance) has no correlation to test: report zeros, not NaN.
    e0[e0 <= 0], u0[u0 <= 0] = np.inf, np.inf
    rho_ee = ree / e0[:, None]
    rho_uu = ruu / u0[:, None]
    rho_ue = rue / np.sqrt(u0[:, None, None] * e0[None, :, None])
    auto = rho_ee[:, max_lag:]
    auto[np.isinf(e0), 0] = 1.0
    auto_bound = Z99 / math.sqrt(n)
    p = np.einsum("ot,it->io", rho_ee, rho_uu)
    cross_bound = Z99 * np.sqrt(np.maximum(p, 1.0 / n) / n)
    lags = np.arange(max_lag + 1)
    cross_lags = np.arange(-max_lag, max_lag + 1)
    auto_out = [lags[1:][np.abs(auto[o, 1:]) > auto_bound].tolist() for o in range(n_out)]
    cross_out = [
        [cross_lags[np.abs(rho_ue[i, o]) > cross_bound[i, o]].tolist() for o in range(n_out)]
        for i in range(n_in)
    ]
    hists = [np.histogram(e_all[:, o], bins=bins) for o in range(n_out)]
    return ResidualAnalysis(
        k=float(k), residuals=e_all, lags=lags, cross_lags=cross_lags, autocorr=auto,
        crosscorr=rho_ue, auto_bound=auto_bound, cross_bound=cross_bound, auto_outside=auto_out,
        cross_outside=cross_out, hist_counts=[h[0] for h in hists],
        hist_edges=[h[1] for h in hists], input_names=records[0].input_names,
        output_names=records[0].output_names,
    )  # fmt: skip


def plot_residuals(analysis: ResidualAnalysis, path=None):
    """Plot a `ResidualAnalysis` as MATLAB's `resid` does, plus the error histograms.

    One row per output: the autocorrelation, the cross-correlation with each input (bands
    shaded) and the histogram.

    **Arguments:**

    - `analysis`: the result of `residual_analysis`.
    - `path`: optional file to save the figure to (e.g. "residuals.png").

    **Returns:** the matplotlib Figure.
    """
    import matplotlib.pyplot as plt

    if not isinstance(analysis, ResidualAnalysis):
        raise TypeError(f"`analysis` must be a ResidualAnalysis; got {type(analysis).__name__}.")
    n_in, n_out = len(analysis.input_names), len(analysis.output_names)
    cols = n_in + 2
    fig, axes = plt.subplots(n_out, cols, figsize=(3.6 * cols, 2.8 * n_out), squeeze=False)
    horizon = "one-step" if analysis.k == 1 else ("free-run" if math.isinf(analysis.k) else
                                                  f"{int(analysis.k)}-step")  # fmt: skip
    for o, name in enumerate(analysis.output_names):
        ax = axes[o, 0]
        b = analysis.auto_bound
        ax.axhspan(-b, b, color="C0", alpha=0.15, label="99% band")
        ax.stem(analysis.lags, analysis.autocorr[o], basefmt=" ")
        ax.set_title(f"autocorrelation of e ({name}, {horizon})", fontsize=9)
        ax.set_xlabel("lag")
        ax.legend(fontsize=7, loc="upper right")
        for i, iname in enumerate(analysis.input_names):
            ax = axes[o, 1 + i]
            b = analysis.cross_bound[i, o]
            ax.axhspan(-b, b, color="C0", alpha=0.15)
            ax.stem(analysis.cross_lags, analysis.crosscorr[i, o], basefmt=" ")
            ax.set_title(f"cross-correlation {iname} -> e ({name})", fontsize=9)
            ax.set_xlabel("lag")
        ax = axes[o, -1]
        edges = analysis.hist_edges[o]
        ax.bar(edges[:-1], analysis.hist_counts[o], width=np.diff(edges), align="edge")
        ax.set_title(f"error histogram ({name})", fontsize=9)
        ax.set_xlabel("e")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def compare(model, data, *, k=math.inf, path=None):
    """Plot measured against model outputs, FIT % in the legend (as MATLAB's `compare`).

    **Arguments:**

    - `model`: a trained DRN or `HybridModel`.
    - `data`: an `IOData` or a list of them (one column of plots each).
    - `k`: prediction horizon (default the free-run simulation).
    - `path`: optional file to save the figure to.

    **Returns:** `(figure, fits)` with `fits` a list (per record) of per-output FIT % arrays.
    """
    import matplotlib.pyplot as plt

    from ._metrics import metrics

    check_model(model)
    records = as_records(data)
    pred = predict(model, records, k)
    meas = measured_tail(model, records)
    n_out = records[0].n_out
    fig, axes = plt.subplots(
        n_out, len(records), figsize=(6.5 * len(records), 2.6 * n_out), squeeze=False
    )
    fits = []
    label = "simulated" if check_k(k) == math.inf else f"{k}-step predicted"
    for j, (r, p) in enumerate(zip(meas, pred, strict=True)):
        fit = np.asarray(metrics(r.y, p.y)["fit"])
        fits.append(fit)
        h = records[j].n_samples - r.n_samples
        t = (h + np.arange(r.n_samples)) * r.dt
        for o, name in enumerate(r.output_names):
            ax = axes[o, j]
            ax.plot(t, r.y[:, o], "k", lw=0.9, label="measured")
            ax.plot(t, p.y[:, o], "C1", lw=0.9, label=f"{label} (FIT {fit[o]:.1f}%)")
            ax.set_ylabel(name)
            ax.legend(fontsize=7, loc="upper right")
        axes[0, j].set_title(records[j].name or f"record {j}", fontsize=9)
        axes[-1, j].set_xlabel("t [s]")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig, fits
