"""`fit_online`: an online rule run over a whole record inside one compiled `lax.scan`."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._drn import DRN
from ._loss import check_data, raw_sequences
from ._online import AbstractOnlineRule, OnlineState, online_step
from ._online_guard import FLAGS
from ._online_rules import OnlineRLS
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
    y,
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
    - `u`, `y`: one record, inputs (Q,)/(Q, n_in) and measured outputs (Q,)/(Q, n_out).
    - `forgetting`: the forgetting factor lambda of the default rule, `OnlineRLS(forgetting)`
        (default 0.999, a memory of about 1000 samples); give it inside `rule` otherwise.
    - `rule`: an `OnlineRLS` (recursive Gauss-Newton, the default) or `OnlineGradient`.
    - `u_init`, `y_init`: inputs and outputs before t = 0 (default zeros, the record starts at
        rest); single network only.
    - `state`: continue from an earlier `OnlineResult.state` instead of starting from `model`
        (then `model`, `u_init` and `y_init` are taken from it).

    **Returns:** an `OnlineResult`.
    """
    if rule is None:
        rule = OnlineRLS(0.999 if forgetting is None else forgetting)
    elif forgetting is not None:
        raise ValueError("give either `forgetting` or `rule` (with its own forgetting), not both.")
    if not isinstance(rule, AbstractOnlineRule):
        raise TypeError(
            f"`rule` must be an OnlineRLS or OnlineGradient; got {type(rule).__name__}."
        )
    if state is not None:
        if not isinstance(state, OnlineState):
            raise TypeError(f"`state` must be an OnlineState; got {type(state).__name__}.")
        if u_init is not None or y_init is not None:
            raise ValueError("`u_init`/`y_init` come from `state` when it is given; pass neither.")
        model = state.model
    if not isinstance(model, DRN):
        raise TypeError(f"`model` must be a jaxdrn.DRN; got {type(model).__name__}.")
    if isinstance(u, (list, tuple)) or isinstance(y, (list, tuple)):
        raise TypeError("`u` and `y` must be arrays: fit_online runs over one record.")
    check_data(u, y)
    ensemble = model.w1.ndim == 3
    if ensemble:
        if u_init is not None or y_init is not None:
            raise ValueError("`u_init`/`y_init` are supported for a single network only.")
        template = jax.tree_util.tree_map(lambda a: a[0], model)
        raw_sequences(template, u, y)  # named errors for bad shapes, before tracing
        states = state if state is not None else eqx.filter_vmap(rule.init)(model)
        final, c, info = _run_ensemble(rule, states, u, y)
    else:
        raw_sequences(model, u, y)
        if state is None:
            state = rule.init(model, u_init=u_init, y_init=y_init)
        final, c, info = _run_single(rule, state, u, y)
    y_arr = np.asarray(y)
    lead = c.shape[:-2]  # the member axis, if any
    predictions = np.asarray(c).reshape(lead + y_arr.shape)
    flags = np.asarray(info.flags)
    history = {"error": y_arr - predictions, "cov_trace": np.asarray(info.cov_trace)}
    history.update({name: flags[..., i] for i, name in enumerate(FLAGS)})
    interventions = {name: int(history[name].sum()) for name in FLAGS}
    return OnlineResult(final.model, predictions, history, interventions, final)
