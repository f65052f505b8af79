"""k-step-ahead prediction of a DRN on measured records, started from each record's own past.

A record seldom starts at rest, so its first `h = max(max input delay, max feedback delay)`
samples are not predicted: they are the initial window (`u_init`, `y_init` of `DRN.__call__`),
and prediction starts at sample h. The k-step-ahead prediction of y(t) feeds back the measured
outputs up to t - k and the model's own outputs after that: k = 1 is the series-parallel
(one-step-ahead) prediction, k = inf (or any k past the record's end) the free-run simulation.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._data import IOData, as_records
from ._drn import DRN
from ._loss import check_drn
from ._metrics import metrics


def window_length(model: DRN) -> int:
    """Samples at the start of each record used as the initial window, not predicted."""
    return max(model.max_input_delay, model.max_feedback_delay)


def initial_window(model: DRN, record: IOData):
    """Split a record into the initial window and the part to predict.

    **Arguments:**

    - `model`: the DRN (its delays give the window length h).
    - `record`: the record.

    **Returns:** `(u_init, y_init, u, y)`: histories in `DRN.__call__`'s layout (row k-1 = sample
    h - k) and the samples from h on.
    """
    h = window_length(model)
    if record.n_samples <= h:
        raise ValueError(
            f"record {record.name!r} has {record.n_samples} samples; the model's delays need "
            f"{h} for the initial window and at least one more to predict."
        )
    hi, hf = model.max_input_delay, model.max_feedback_delay
    u_init = record.u[h - hi : h][::-1]
    y_init = record.y[h - hf : h][::-1]
    return u_init, y_init, record.u[h:], record.y[h:]


def check_k(k) -> int | float:
    """`k` as a positive int, or `math.inf` for the free run."""
    if isinstance(k, float) and math.isinf(k) and k > 0:
        return math.inf
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"`k` must be a positive integer or math.inf; got {k!r}.")
    if k < 1:
        raise ValueError(f"`k` must be a positive integer or math.inf; got {k!r}.")
    return int(k)


@eqx.filter_jit
def _k_step(model: DRN, u, y, u_init, y_init, k: int):
    """Normalised k-step-ahead predictions, (Q, n_out), for 1 <= k < Q."""
    z_in = model._prepare(u, u_init)
    c0 = model._c_init(y_init, z_in.dtype)
    yn = model._unscale_out(y.astype(z_in.dtype))
    q, hf = yn.shape[0], model.max_feedback_delay
    # Every start s = 0..Q-1 runs k closed-loop steps from the measured past at s: after step j
    # the batch holds the predictions of y(s + j) from data up to s - 1.
    padded = jnp.concatenate([c0[::-1], yn], axis=0)
    hist = tuple(padded[hf - d : hf - d + q] for d in range(1, hf + 1))
    a = z_in @ model.w1.T + model.b1
    a = jnp.concatenate([a, jnp.zeros((k, a.shape[1]), a.dtype)])
    w3, w2, b2, delays = model.w3, model._w2(), model._b2(), model.feedback_delays

    def step(chist, j):
        a_j = jax.lax.dynamic_slice_in_dim(a, j, q, 0)
        z_fb = jnp.concatenate([chist[d - 1] for d in delays], axis=1)
        # eqs. (9)-(11), every start at once; saturated as the free run is (`output_bounds`)
        c = model.saturate(jnp.tanh(a_j + z_fb @ w3.T) @ w2.T + b2)
        return (c,) + chist[:-1], c[0]

    chist, first = jax.lax.scan(step, hist, jnp.arange(k))
    # y(t) for t >= k-1 comes from the start t-k+1 after k steps; earlier samples only have the
    # start 0 (the initial window), i.e. they are predicted j+1 <= k steps ahead.
    return jnp.concatenate([first[: k - 1], chist[0][: q - k + 1]], axis=0)


# Compiled once per configuration and record length: an eager `DRN.__call__` would trace and
# compile its scan again on every call (the step function is a fresh closure each time).
_free_run = eqx.filter_jit(lambda m, u, ui, yi: m(u, u_init=ui, y_init=yi))
_one_step = eqx.filter_jit(
    lambda m, u, y, ui, yi: m(u, u_init=ui, y_init=yi, y=y, mode="series-parallel")
)


def check_model(model) -> None:
    """Raise TypeError unless `model` is a single DRN or a `HybridModel`."""
    from ._hybrid import HybridModel  # imported when called: the hybrid builds on this module

    if not isinstance(model, HybridModel):
        check_drn(model)


def predict_arrays(model: DRN, record: IOData, k) -> np.ndarray:
    """k-step-ahead predictions of one record from sample h on, (Q - h, n_out), physical units."""
    if not isinstance(model, DRN):  # a HybridModel (see `check_model`)
        from ._hybrid_predict import predict_record

        return predict_record(model, record, k)
    u_init, y_init, u, y = initial_window(model, record)
    if k == math.inf or k >= u.shape[0]:
        c = _free_run(model, u, u_init, y_init)
    elif k == 1:
        c = _one_step(model, u, y, u_init, y_init)
    else:
        c = model._scale_out(_k_step(model, u, y, u_init, y_init, int(k)))
    return np.asarray(c, np.float64).reshape(u.shape[0], model.n_out)


def predict(model: DRN, data, k=math.inf):
    """k-step-ahead prediction of measured records.

    The first h samples of each record (h = the largest input or feedback delay) are the initial
    window: the network starts from them instead of from zeros, and they are not predicted.

    **Arguments:**

    - `model`: a trained DRN, or a `HybridModel` (its window is 2 samples, from which the state
      is estimated; see the grey-box docs for what k means for it).
    - `data`: an `IOData` or a list of them.
    - `k`: prediction horizon: 1 (one-step-ahead, series-parallel), any integer, or `math.inf`
      (free-run simulation: only the initial window is measured).

    **Returns:** the predicted records, `IOData` (samples h.. of each record, `y` predicted, `u`
    as measured) or a list of them, matching `data`.
    """
    check_model(model)
    k = check_k(k)
    records = as_records(data)
    for r in records:
        if (r.n_in, r.n_out) != (model.n_in, model.n_out):
            raise ValueError(
                f"`data` has {r.n_in} inputs and {r.n_out} outputs but the model takes "
                f"{model.n_in} and gives {model.n_out}."
            )
    h = window_length(model)
    out = [r._like(r.u[h:], predict_arrays(model, r, k), name=f"{r.name} k={k}") for r in records]
    return out if isinstance(data, (list, tuple)) else out[0]


def measured_tail(model: DRN, data) -> list[IOData]:
    """The measured samples that `predict` predicts (from sample h on), one record each."""
    h = window_length(model)
    return [r.segment(h) for r in as_records(data)]


def prediction_metrics(model: DRN, data, k=math.inf) -> dict:
    """`metrics` of the k-step-ahead prediction, pooled over the records, after each window.

    **Arguments:**

    - `model`: the DRN.
    - `data`: an `IOData` or a list of them.
    - `k`: horizon as for `predict`.

    **Returns:** a dict of NumPy arrays (n_out,) keyed "sse", "mse", "rmse", "nrmse", "fit", "r2".
    """
    pred = predict(model, list(as_records(data)), k)
    meas = measured_tail(model, data)
    y = np.concatenate([r.y for r in meas])
    y_hat = np.concatenate([p.y for p in pred])
    return {key: np.asarray(v) for key, v in metrics(y, y_hat).items()}
