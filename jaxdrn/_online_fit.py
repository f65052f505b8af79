"""`fit_online`: an online rule run over a whole record inside one compiled `lax.scan`."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._data import IOData
from ._drn import DRN
from ._loss import check_data, raw_sequences
from ._online import AbstractOnlineRule, OnlineState, online_step
from ._online_guard import FLAGS
from ._online_rules import OnlineRLS
from ._predict import initial_window
from ._records_in import model_records
from ._rtrl import _stream


@dataclasses.dataclass
class OnlineResult:
    """Outcome of `fit_online`.

    **Attributes:**

    - `model`: the network after the last sample (stacked for an ensemble).
    - `predictions`: c(t) as produced on line, before the update at t, shaped like `y` (with a
        leading member axis for an ensemble).
    - `history`: dict of per-sample NumPy arrays (leading member axis for an ensemble):
        "error" y(t) - c(t) shaped like `predictions`; one bool array per safeguard flag,
        "sensitivity_clipped", "step_clipped", "cov_limited" and "reset" (see `Safeguards`);
        "cov_trace", trace(P) after each update (RLS; zeros for the gradient rule).
    - `interventions`: dict flag -> number of samples at which that safeguard acted (summed over
        members).

    For a list of `IOData` records, `predictions` and `history` are lists with one entry per
    record (each covering samples h.. of its record, after the initial window).
    - `state`: the final `OnlineState` (stacked for an ensemble); continue with `rule.update`.
    """

    model: DRN
    predictions: np.ndarray
    history: dict
    interventions: dict
    state: OnlineState


def _run(rule, model, state, u, y):
    """The scan over one record from `state` (inside `jit`; `vmap` for ensembles)."""
    x, unravel = ravel_pytree(model)
    raw = raw_sequences(model, u, y)[0]
    read = _stream(model, raw)[2]
    split = lambda a: tuple(a[k] for k in range(a.shape[0]))
    carry = (x, state.cov, split(state.c_hist), split(state.s_hist), split(state.p_hist))
    step = lambda carry, xs: online_step(rule, unravel, read, carry, xs)
    (x, cov, chist, shist, phist), (c, info) = jax.lax.scan(step, carry, (raw.u, raw.y))
    final = OnlineState(
        model=unravel(x),
        cov=cov,
        c_hist=jnp.stack(chist),
        s_hist=jnp.stack(shist),
        p_hist=jnp.stack(phist) if phist else state.p_hist,
        count=state.count + raw.u.shape[0],
    )
    return final, c, info


@eqx.filter_jit
def _run_single(rule, state, u, y):
    return _run(rule, state.model, state, u, y)


@eqx.filter_jit
def _run_ensemble(rule, states, u, y):
    return eqx.filter_vmap(lambda s: _run(rule, s.model, s, u, y))(states)


def fit_online(
    model: DRN,
    u,
    y=None,
    *,
    forgetting: float | None = None,
    rule: AbstractOnlineRule | None = None,
    u_init=None,
    y_init=None,
    state: OnlineState | None = None,
) -> OnlineResult:
    """Identify on line over a record: one free-run prediction and one update per sample.

    At each sample the network produces c(t) from its own past outputs (closed loop, parameters
    as updated up to t-1); then y(t) - c(t) and the RTRL sensitivity dc(t)/dx of eq. (14)
    update the parameters. The whole record runs in one compiled `lax.scan` whose memory does not
    grow with its length.

    **Arguments:**

    - `model`: the starting DRN, or an ensemble stacked on a leading axis (`init_ensemble`, or
        trained networks stacked with `jax.tree.map(jnp.stack, ...)`): every member then runs on
        the same record, vmapped.
    - `u`, `y`: one record, inputs (Q,)/(Q, n_in) and measured outputs (Q,)/(Q, n_out); or, as
        `u` alone, a measured record (`IOData`) or a list of them. A record starts from its own
        first h = max(max input delay, max feedback delay) samples (its initial window, as in
        `fit` and `evaluate`), which are not predicted; the records of a list run one after the
        other, the parameters and the covariance carried from one to the next.
    - `forgetting`: the forgetting factor lambda of the default rule, `OnlineRLS(forgetting)`
        (default 0.999, a memory of about 1000 samples); give it inside `rule` otherwise.
    - `rule`: an `OnlineRLS` (recursive Gauss-Newton, the default) or `OnlineGradient`.
    - `u_init`, `y_init`: inputs and outputs before t = 0 of an array record (default zeros, the
        record starts at rest); an ensemble's members share them.
    - `state`: continue from an earlier `OnlineResult.state` instead of starting from `model`
        (then `model` is taken from it, and with arrays `u_init` and `y_init` too; a record
        still starts from its own initial window).

    **Returns:** an `OnlineResult`. For one `IOData` its arrays cover samples h.. of the record;
    for a list, `predictions` and `history` are lists with one entry per record, and
    `interventions` counts over all of them.
    """
    rule = _check_rule(rule, forgetting)
    if state is not None:
        if not isinstance(state, OnlineState):
            raise TypeError(f"`state` must be an OnlineState; got {type(state).__name__}.")
        if u_init is not None or y_init is not None:
            raise ValueError("`u_init`/`y_init` come from `state` when it is given; pass neither.")
        model = state.model
    if not isinstance(model, DRN):
        raise TypeError(f"`model` must be a jaxdrn.DRN; got {type(model).__name__}.")
    ensemble = model.w1.ndim == 3
    template = jax.tree_util.tree_map(lambda a: a[0], model) if ensemble else model
    records = model_records(template, u, y)
    if records is None:
        if y is None:
            raise TypeError("`y` is missing: give `u` and `y` arrays, or an IOData as `u`.")
        if isinstance(u, (list, tuple)) or isinstance(y, (list, tuple)):
            raise TypeError(
                "`u` and `y` must be arrays: fit_online runs over one record (or give IOData)."
            )
        check_data(u, y)
        raw_sequences(template, u, y)  # named errors for bad shapes, before tracing
        if state is None:
            state = _init(rule, model, ensemble, u_init, y_init)
        return _result(*_scan(rule, state, u, y, ensemble), np.asarray(y))
    if u_init is not None or y_init is not None:
        raise ValueError(
            "`u_init`/`y_init` are for arrays; a record starts from its own initial window."
        )
    runs = []
    for record in records:
        ui, yi, ur, yr = initial_window(template, record)
        fresh = _init(rule, model if state is None else state.model, ensemble, ui, yi)
        if state is not None:  # the estimate carries over; the histories are the record's own
            fresh = eqx.tree_at(lambda s: (s.cov, s.count), fresh, (state.cov, state.count))
        runs.append(_result(*_scan(rule, fresh, ur, yr, ensemble), yr))
        state = runs[-1].state
    if isinstance(u, IOData):
        return runs[0]
    interventions = {name: sum(r.interventions[name] for r in runs) for name in FLAGS}
    return OnlineResult(
        state.model,
        [r.predictions for r in runs],
        [r.history for r in runs],
        interventions,
        state,
    )


def _check_rule(rule, forgetting):
    if rule is None:
        return OnlineRLS(0.999 if forgetting is None else forgetting)
    if forgetting is not None:
        raise ValueError("give either `forgetting` or `rule` (with its own forgetting), not both.")
    if not isinstance(rule, AbstractOnlineRule):
        raise TypeError(
            f"`rule` must be an OnlineRLS or OnlineGradient; got {type(rule).__name__}."
        )
    return rule


def _init(rule, model, ensemble, u_init, y_init):
    """The rule's starting state; every member of an ensemble shares the initial window."""
    if not ensemble:
        return rule.init(model, u_init=u_init, y_init=y_init)
    return eqx.filter_vmap(lambda m: rule.init(m, u_init=u_init, y_init=y_init))(model)


def _scan(rule, state, u, y, ensemble):
    run = _run_ensemble if ensemble else _run_single
    return run(rule, state, u, y)


def _result(final, c, info, y) -> OnlineResult:
    """An `OnlineResult` from one scan; `y` the measured outputs (NumPy) the scan ran on."""
    lead = c.shape[:-2]  # the member axis, if any
    predictions = np.asarray(c).reshape(lead + y.shape)
    flags = np.asarray(info.flags)
    history = {"error": y - predictions, "cov_trace": np.asarray(info.cov_trace)}
    history.update({name: flags[..., i] for i, name in enumerate(FLAGS)})
    interventions = {name: int(history[name].sum()) for name in FLAGS}
    return OnlineResult(final.model, predictions, history, interventions, final)
