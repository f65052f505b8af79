"""Public entry points for F, its gradient and the dynamic Jacobian (dispatching to RTRL or
BPTT)."""

from __future__ import annotations

import equinox as eqx
from jax.flatten_util import ravel_pytree

from ._bptt import bptt_loss_and_grad
from ._drn import DRN
from ._loss import as_dataset, check_data
from ._rtrl import SENSITIVITIES, rtrl_loss_and_flat_grad, rtrl_scan
from ._validate import check_choice

GRADIENT_METHODS = ("rtrl", "vjp", "jvp", "bptt")
# RTRL variants by the way they get the per-step derivatives (see jaxdrn._rtrl).
SENSITIVITY = {"rtrl": "structured", "vjp": "vjp", "jvp": "jvp", "bptt": "structured"}


def flat_loss_and_grad(model: DRN, data, method: str):
    """F and the flat gradient dF/dx for prepared (stacked) data; used by the trainers.

    **Arguments:**
    - `model`: the DRN.
    - `data`: a `SeqData` with a leading experiment axis.
    - `method`: `"rtrl"` (RTRL, hand-derived explicit derivatives), `"vjp"` (RTRL, explicit
      derivatives by one reverse pass per step), `"jvp"` (RTRL with `jax.jvp` forward tangents)
      or `"bptt"`.

    **Returns:** (F, gradient (P,)) over the flat x of `ravel_pytree(model)`.
    """
    if method == "bptt":
        f, g = bptt_loss_and_grad(model, data)
        return f, ravel_pytree(g)[0]
    return rtrl_loss_and_flat_grad(model, data, sensitivity=SENSITIVITY[method])


@eqx.filter_jit
def _loss_and_grad(model, u, y, u_init, y_init, method):
    data = as_dataset(model, u, y, u_init=u_init, y_init=y_init)
    f, g = flat_loss_and_grad(model, data, method)
    return f, ravel_pytree(model)[1](g)


def loss_and_grad(model: DRN, u, y, *, method: str = "rtrl", u_init=None, y_init=None):
    """F of eq. (12) (closed-loop sum of squared errors) and its gradient, shaped like the model.

    **Arguments:**
    - `model`: the DRN.
    - `u`, `y`: inputs and targets; one array each, or lists/tuples of arrays for several
      experiments (F is then summed over them).
    - `method`: `"rtrl"` (eqs. 13-14 forward in time with hand-derived explicit derivatives),
      `"vjp"` (RTRL, explicit derivatives by one reverse pass per step), `"jvp"` (RTRL with
      `jax.jvp` forward tangents) or `"bptt"` (reverse mode through the scan).
    - `u_init`, `y_init`: initial histories as in `DRN.__call__` (default zeros).

    **Returns:** (F, gradient as a `DRN` whose arrays are dF/d(weight)).
    """
    check_choice("method", method, GRADIENT_METHODS)
    check_data(u, y)
    return _loss_and_grad(model, u, y, u_init, y_init, method)


@eqx.filter_jit
def _jacobian(model, u, u_init, y_init, sensitivity):
    import jax.numpy as jnp

    y = (
        [jnp.zeros(a.shape[:1] + (model.n_out,)) for a in u]
        if isinstance(u, (list, tuple))
        else None
    )
    if y is None:
        y = jnp.zeros(jnp.shape(u)[:1] + (model.n_out,))
    data = as_dataset(model, u, y, u_init=u_init, y_init=y_init)
    rows = [
        rtrl_scan(model, _index(data, i), want="jac", sensitivity=sensitivity)[1]
        for i in range(data.z_in.shape[0])
    ]
    return rows


def _index(data, i):
    import jax

    return jax.tree_util.tree_map(lambda a: a[i], data)


def jacobian(model: DRN, u, *, u_init=None, y_init=None, sensitivity: str = "structured"):
    """The dynamic Jacobian dc(t)/dx of the closed-loop outputs, by the RTRL pass of eq. (14).

    **Arguments:**
    - `model`: the DRN.
    - `u`: inputs, one array (or a list of arrays: one Jacobian each).
    - `u_init`, `y_init`: initial histories as in `DRN.__call__`.
    - `sensitivity`: `"structured"`, `"vjp"` or `"jvp"` (see `jaxdrn._rtrl`).

    **Returns:** (Q, P) for one output, (Q, n_out, P) otherwise (a list of those for a list `u`);
    the columns follow `jax.flatten_util.ravel_pytree(model)[0]`.
    """
    check_choice("sensitivity", sensitivity, SENSITIVITIES)
    check_data(u)
    rows = _jacobian(model, u, u_init, y_init, sensitivity)
    if model.n_out == 1:
        rows = [r[:, 0, :] for r in rows]
    return rows if isinstance(u, (list, tuple)) else rows[0]
