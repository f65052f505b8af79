"""Online identification: one parameter update per sample from the RTRL sensitivities of eq. (14).

At sample t the network first produces its free-run output c(t) from its own past outputs with
the parameters updated up to t-1 (the closed loop of eq. (10)); then the a priori error
e(t) = y(t) - c(t) and the sensitivity dc(t)/dx update the parameters. The sensitivity is carried
forward through the fed-back outputs exactly as in eq. (14), but each step's explicit derivatives
are taken at the current parameters while the carried dc(t-k)/dx were computed at earlier ones:
the standard real-time recurrent learning approximation, exact in the limit of slowly changing
parameters. Memory is that of one step: the state holds x, the P x P covariance (RLS) and the h
fed-back outputs, sensitivities and inputs, whatever the record length.

The rules follow Optax's shape: a rule is a value with `init(model) -> state` and
`update(state, u_t, y_t) -> (state, c_t)`, pure JAX, so it can be jitted, scanned and vmapped.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float, Int

from ._drn import DRN, _as_init
from ._loss import RawSeq
from ._online_guard import Safeguards, _limit, _norm, _trace
from ._rtrl import _stream, _structured_step


class OnlineState(eqx.Module):
    """Everything an online rule carries from one sample to the next (all in the network's units).

    **Attributes:**

    - `model`: the network with the parameters updated so far.
    - `cov`: the RLS covariance P, (n_params, n_params); shape (0,) for the gradient rule.
    - `c_hist`: the fed-back outputs, `c_hist[k-1]` = c(t-k) normalised, (h, n_out).
    - `s_hist`: their sensitivities dc(t-k)/dx of eq. (14), (h, n_out, n_params).
    - `p_hist`: the normalised inputs p(t-k), (max input delay, n_in).
    - `count`: the number of samples processed.
    """

    model: DRN
    cov: Float[Array, "P P"] | Float[Array, " 0"]
    c_hist: Float[Array, "h n_out"]
    s_hist: Float[Array, "h n_out P"]
    p_hist: Float[Array, "hi n_in"]
    count: Int[Array, ""]


class OnlineInfo(eqx.Module):
    """What one update did besides predicting.

    **Attributes:**

    - `flags`: bools in the order of `jaxdrn._online_guard.FLAGS` ("sensitivity_clipped",
        "step_clipped", "cov_limited", "reset").
    - `cov_trace`: trace(P) after the update (0 for the gradient rule).
    """

    flags: Array
    cov_trace: Array


class AbstractOnlineRule(eqx.Module):
    """An online update rule over the flat parameters x of `ravel_pytree(model)`.

    Subclasses give the initial covariance and `gain`; `init` and `update` are shared.
    `feedback` says which c(t) is fed back to later samples: `"a priori"` (the prediction made
    before the update, a plain free run of the network as it was) or `"a posteriori"` (c(t)
    recomputed with the parameters just updated, as in output-error adaptive schemes: the fed-back
    history then matches the current parameters better; one more cell evaluation per sample).
    """

    safeguards: Safeguards
    feedback: str = eqx.field(static=True)

    def initial_cov(self, n_params: int, dtype) -> Array:
        """The covariance at the start (and after a reset)."""
        raise NotImplementedError

    def initial_trace(self, n_params: int, dtype) -> Array:
        """trace of `initial_cov`, without building it."""
        return _trace(self.initial_cov(n_params, dtype))

    def gain(self, cov, psi, e):
        """The parameter change and the new covariance from one sample.

        **Arguments:**

        - `cov`: the covariance before the sample.
        - `psi`: the weighted sensitivity d c(t) / dx, (n_out, n_params), physical units.
        - `e`: the weighted a priori error y(t) - c(t), (n_out,), physical units.

        **Returns:** (dx (n_params,), new covariance, its trace).
        """
        raise NotImplementedError

    def init(self, model: DRN, *, u_init=None, y_init=None) -> OnlineState:
        """The state before the first sample.

        **Arguments:**

        - `model`: the network to start from (one DRN; `eqx.filter_vmap` this method for a
            stacked ensemble).
        - `u_init`, `y_init`: inputs and outputs before t = 0 as in `DRN.__call__` (default
            zeros: the record starts at rest).

        **Returns:** an `OnlineState`.
        """
        _check_single(model, "model", "init")
        x = ravel_pytree(model)[0]
        dtype, n = x.dtype, x.shape[0]
        hist = model.max_input_delay
        if u_init is None:
            p0 = jnp.zeros((hist, model.n_in), dtype)
        else:
            p0 = model._scale_in(_as_init("u_init", u_init, hist, model.n_in).astype(dtype))
        h = model.max_feedback_delay
        return OnlineState(
            model=model,
            cov=self.initial_cov(n, dtype),
            c_hist=model._c_init(y_init, dtype),
            s_hist=jnp.zeros((h, model.n_out, n), dtype),
            p_hist=p0,
            count=jnp.asarray(0, jnp.int32),
        )

    def update(self, state: OnlineState, u_t, y_t):
        """Predict c(t) in free run, then update the parameters from y(t).

        **Arguments:**

        - `state`: the state after sample t-1.
        - `u_t`: the input at t, a scalar or shape (n_in,).
        - `y_t`: the measured output at t, a scalar or shape (n_out,).

        **Returns:** (new state, c(t) in physical units, shaped like `y_t`), where c(t) was
        produced before the update.
        """
        state, c, _ = self.update_with_info(state, u_t, y_t)
        return state, jnp.reshape(c, jnp.shape(y_t))

    def update_with_info(self, state: OnlineState, u_t, y_t):
        """`update`, also returning what the safeguards did.

        **Returns:** (new state, c(t) physical, shape (n_out,), `OnlineInfo`).
        """
        if not isinstance(state, OnlineState):
            raise TypeError(f"`state` must be an OnlineState; got {type(state).__name__}.")
        model = state.model
        _check_single(model, "state.model", "update")
        x, unravel = ravel_pytree(model)
        u_t = _sample("u_t", u_t, model.n_in, x.dtype)
        y_t = _sample("y_t", y_t, model.n_out, x.dtype)
        raw = RawSeq(u_t[None], y_t[None], state.p_hist, state.c_hist)
        split = lambda a: tuple(a[k] for k in range(a.shape[0]))
        carry = (x, state.cov, split(state.c_hist), split(state.s_hist), split(state.p_hist))
        carry, (c, info) = online_step(self, unravel, _stream(model, raw)[2], carry, (u_t, y_t))
        x, cov, chist, shist, phist = carry
        stack = lambda hist, like: jnp.stack(hist) if hist else like
        new = OnlineState(
            model=unravel(x),
            cov=cov,
            c_hist=jnp.stack(chist),
            s_hist=jnp.stack(shist),
            p_hist=stack(phist, state.p_hist),
            count=state.count + 1,
        )
        return new, c, info


FEEDBACK = ("a priori", "a posteriori")


def _check_single(model, name: str, method: str) -> None:
    if not isinstance(model, DRN):
        raise TypeError(f"`{name}` must be a jaxdrn.DRN; got {type(model).__name__}.")
    if model.w1.ndim != 2:
        raise TypeError(
            f"`{name}` is a stacked ensemble; vmap the rule: eqx.filter_vmap(rule.{method})."
        )


def _sample(name: str, v, n: int, dtype):
    v = jnp.asarray(v)
    if v.size != n or v.ndim > 1:
        want = "a scalar or shape (1,)" if n == 1 else f"shape ({n},)"
        raise ValueError(f"`{name}` must be {want} (one sample); got shape {v.shape}.")
    return jnp.reshape(v, (n,)).astype(dtype)


def online_step(rule: AbstractOnlineRule, unravel, read, carry, xs):
    """One online sample on the flat carry; what `update` and `fit_online`'s scan both run.

    **Arguments:**

    - `rule`: the update rule.
    - `unravel`: flat x -> DRN (from `ravel_pytree`).
    - `read`: the per-step reader of `jaxdrn._rtrl._stream` (delays and scales one sample).
    - `carry`: (x, cov, c history, sensitivity history, input history), histories as tuples
        with index k-1 holding time t-k.
    - `xs`: (u_t (n_in,), y_t (n_out,)) in physical units.

    **Returns:** (new carry, (c(t) physical (n_out,), `OnlineInfo`)).
    """
    x, cov, chist, shist, phist = carry
    model = unravel(x)
    phist, z_in, yn, w = read(phist, xs)
    delays = model.feedback_delays
    z_fb = jnp.concatenate([chist[d - 1] for d in delays])
    c, s = _structured_step(model, z_in, z_fb, [shist[d - 1] for d in delays])  # eq. (14)
    guard = rule.safeguards
    s, s_clipped = _limit(s, _norm(s), guard.max_sensitivity)
    root_w = jnp.sqrt(w)
    # physical units, so that F of eq. (12) is what the recursion minimises (with forgetting)
    psi, e = root_w[:, None] * s, root_w * (yn - c)
    dx, cov_new, trace = rule.gain(cov, psi, e)
    dx, dx_clipped = _limit(dx, _norm(dx), guard.max_step)
    cov_limited = jnp.asarray(False)
    if cov.size and guard.max_cov is not None:
        bound = guard.max_cov * x.shape[0]
        factor, cov_limited = _limit(jnp.ones((), x.dtype), trace, bound)
        cov_new, trace = factor * cov_new, factor * trace
    # no reduction over the new P (it would cost a pass over P x P): its trace stands for it
    ok = jnp.all(jnp.isfinite(dx)) & jnp.isfinite(trace) & jnp.all(jnp.isfinite(s))
    x = jnp.where(ok, x + dx, x)
    if cov.size:
        cov0 = rule.initial_cov(x.shape[0], x.dtype)
        trace0 = rule.initial_trace(x.shape[0], x.dtype)
        cov, trace = jnp.where(ok, cov_new, cov0), jnp.where(ok, trace, trace0)
    s = jnp.where(ok, s, 0.0)
    shist = tuple(jnp.where(ok, a, 0.0) for a in shist)
    flags = jnp.stack([s_clipped, dx_clipped, cov_limited & ok, ~ok])
    c_phys = model._scale_out(c)
    if rule.feedback == "a posteriori":  # unchanged x after a reset gives c again
        c = unravel(x).cell(z_in, z_fb)
    return (x, cov, (c,) + chist[:-1], (s,) + shist[:-1], phist), (c_phys, OnlineInfo(flags, trace))
