"""Safeguards of the online rules: bounds on the sensitivity, the step and the covariance."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from ._validate import check_positive

# Per-sample flags of what the safeguards did, in the order of `OnlineInfo.flags`.
FLAGS = ("sensitivity_clipped", "step_clipped", "cov_limited", "reset")


def _number(name: str, value, *, allow_none: bool = False, allow_zero: bool = False):
    """A positive scalar option as a NumPy float (traced by `jit`, so sweeping it is free)."""
    if value is None and allow_none:
        return None
    if isinstance(value, jax.Array):
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"`{name}` must be a real number; got {value!r}.")
    check_positive(name, value, allow_zero=allow_zero)
    return np.asarray(float(value))


class Safeguards(eqx.Module):
    """Limits that keep an online update stable; each acts only when its bound is crossed.

    A non-finite update (whatever its cause) is never applied: the parameters are kept, the
    covariance is reset to its initial value and the carried sensitivities to zero (flag "reset").
    That guard is always on; the three bounds below may be switched off with `None`.

    **Arguments:**

    - `max_sensitivity`: largest norm of dc(t)/dx (network units); a larger one is scaled down
        to it (flag "sensitivity_clipped"). Bounds the growth of eq. (14) when the closed loop
        of the network is locally unstable.
    - `max_step`: largest Euclidean norm of one parameter change; a larger step is scaled down
        (flag "step_clipped").
    - `max_cov`: largest mean eigenvalue trace(P)/n_params of the RLS covariance; a larger P is
        scaled down to it (flag "cov_limited"). Stops covariance wind-up under forgetting when
        the data excite some directions little (ignored by the gradient rule).
    """

    max_sensitivity: Float[ArrayLike, ""] | None = eqx.field(default=1e3)
    max_step: Float[ArrayLike, ""] | None = eqx.field(default=0.1)
    max_cov: Float[ArrayLike, ""] | None = eqx.field(default=1e2)

    def __init__(self, max_sensitivity=1e3, max_step=0.1, max_cov=1e2):
        self.max_sensitivity = _number("max_sensitivity", max_sensitivity, allow_none=True)
        self.max_step = _number("max_step", max_step, allow_none=True)
        self.max_cov = _number("max_cov", max_cov, allow_none=True)


def _limit(v, size, bound):
    """`v` scaled by bound / size where size > bound (no change for `bound` None); and whether."""
    if bound is None:
        return v, jnp.asarray(False)
    bound = jnp.asarray(bound, v.dtype)
    over = size > bound
    return jnp.where(over, v * (bound / jnp.where(over, size, 1.0)), v), over


def _trace(a):
    # the strided diagonal: jnp.trace masks and sums the whole matrix, a pass over P x P
    return jnp.sum(a.reshape(-1)[:: a.shape[0] + 1])


def _norm(v):
    return jnp.sqrt(jnp.sum(v * v))
