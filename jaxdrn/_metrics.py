"""Identification metrics per output channel, and free-run / one-step-ahead evaluation of a DRN."""

import math

import jax.numpy as jnp

from ._convert import as_array
from ._drn import DRN, as_signal
from ._loss import check_data, check_drn
from ._validate import check_choice

METRICS = ("sse", "mse", "rmse", "nrmse", "fit", "r2")


def metrics(y, y_hat) -> dict:
    """SSE, MSE, RMSE, NRMSE = RMSE / std(y), FIT% = 100 (1 - NRMSE) and R^2, per output channel.

    **Arguments:**

    - `y`: measured outputs, (Q,) or (Q, n_out).
    - `y_hat`: model outputs of the same shape.

    **Returns:**

    A dict of arrays of shape (n_out,) keyed by "sse", "mse", "rmse", "nrmse",
    "fit", "r2". A constant `y` gives infinite NRMSE and -inf R^2 (unless the fit is exact).
    """
    y, y_hat = as_array("y", y), as_array("y_hat", y_hat)
    if y.shape != y_hat.shape:
        raise ValueError(f"`y` has shape {y.shape} but `y_hat` has shape {y_hat.shape}.")
    n = 1 if y.ndim == 1 else y.shape[-1]
    y, y_hat = as_signal("y", y, n), as_signal("y_hat", y_hat, n)
    e = y - y_hat
    sse = jnp.sum(e * e, axis=0)
    mse = sse / y.shape[0]
    rmse = jnp.sqrt(mse)
    dev = y - jnp.mean(y, axis=0)
    sst = jnp.sum(dev * dev, axis=0)
    nrmse = rmse / jnp.sqrt(sst / y.shape[0])
    return {
        "sse": sse,
        "mse": mse,
        "rmse": rmse,
        "nrmse": nrmse,
        "fit": 100.0 * (1.0 - nrmse),
        "r2": 1.0 - sse / sst,
    }


def evaluate(model: DRN, u, y=None, *, mode: str | None = None, k=None) -> dict:
    """Run a DRN on data and score it with `metrics`.

    **Arguments:**

    - `model`: the DRN.
    - `u`, `y`: inputs and measured outputs; arrays or lists of experiments (their samples are
        pooled per channel). Or `u` is an `IOData` or a list of them and `y` is left out: each
        record starts from its initial window (its first h samples, as in `predict`) and the
        rest is scored, both in free run and k steps ahead (`prediction_metrics`).
    - `mode`: arrays only: `"free-run"` (the default: closed-loop simulation from zero initial
        conditions) or `"one-step"` (series-parallel, one-step-ahead prediction from the
        measured past outputs).
    - `k`: `IOData` only: the prediction horizon of the k-step-ahead metrics (default 1, the
        one-step-ahead prediction; any positive integer or `math.inf`).

    **Returns:**

    For arrays, the metrics dict, arrays of shape (n_out,). For `IOData`, a dict with
    `"free_run"` and `"k_step"` (metrics dicts as `prediction_metrics` gives), `"k"` and
    `"initial_window"` (the samples of each record not scored).
    """
    # these build on this module (and the hybrid on the whole engine): imported when called
    from ._hybrid import HybridModel
    from ._predict import check_k, prediction_metrics, window_length
    from ._records_in import model_records

    if not isinstance(model, HybridModel):  # a hybrid runs like a DRN, in free run only
        check_drn(model)
    records = model_records(model, u, y)
    if records is not None:
        if mode is not None:
            raise TypeError(
                "`mode` applies to arrays; with IOData both free-run and k-step metrics are "
                "reported (choose the horizon with `k`)."
            )
        k = 1 if k is None else check_k(k)
        return {
            "free_run": prediction_metrics(model, records, math.inf),
            "k_step": prediction_metrics(model, records, k),
            "k": k,
            "initial_window": window_length(model),
        }
    if k is not None:
        raise TypeError("`k` applies to IOData; with arrays choose `mode` instead.")
    if y is None:
        raise TypeError("`y` is missing: give `u` and `y` arrays, or an IOData as `u`.")
    mode = "free-run" if mode is None else mode
    check_choice("mode", mode, ("free-run", "one-step"))
    check_data(u, y)
    us, ys = (u, y) if isinstance(u, (list, tuple)) else ([u], [y])
    if not isinstance(ys, (list, tuple)) or len(us) != len(ys):
        raise ValueError("`u` and `y` must hold the same number of experiments.")
    preds, meas = [], []
    for a, b in zip(us, ys, strict=True):
        a, b = as_array("u", a), as_signal("y", b, model.n_out)
        if jnp.shape(a)[0] != b.shape[0]:
            raise ValueError(f"`u` has {jnp.shape(a)[0]} samples but `y` has {b.shape[0]}.")
        kw = {"y": b, "mode": "series-parallel"} if mode == "one-step" else {}
        c = model(a, **kw)
        preds.append(jnp.reshape(c, b.shape))
        meas.append(b)
    return metrics(jnp.concatenate(meas), jnp.concatenate(preds))
