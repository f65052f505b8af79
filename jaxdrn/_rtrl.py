"""Dynamic backpropagation forward in time (RTRL): eqs. (13)-(14), the Jacobian, J^T J for LM.

The parameters are handled as one flat vector x (`jax.flatten_util.ravel_pytree(model)`, fields
in the order w1, w3, b1, w2, b2, each row-major); that is also the column order of the Jacobian.
The scan carries the output history c(t-1..t-h), the total sensitivities dc(t-k)/dx of eq. (14)
for k = 1..h, and the accumulators, so memory does not grow with the sequence length Q.

Two ways of getting the per-step derivatives are offered (`sensitivity=`):
- `"vjp"` (default): one reverse pass through the cell per output channel gives all explicit
  derivatives at once, de c(t)/dx (n_out x P) and de c(t)/dc(t-k) (n_out x n_out per delay).
  With a scalar output this is a single reverse pass per step, O(P) work instead of the O(P m)
  of P forward tangents: cheaper, and the reason it is the default.
- `"jvp"`: `jax.jvp` pushes the P tangent directions (e_i for x, dc(t-k)/dx_i for the fed-back
  outputs) through the cell, which gives the total derivative of eq. (14) directly, as forward
  mode intends.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from ._drn import DRN
from ._loss import SeqData

SENSITIVITIES = ("vjp", "jvp")


def _step_sensitivity(model_of, x, z_in_t, z_fb, s_fb, sensitivity):
    """c(t) and its total derivative dc(t)/dx (n_out, P), eq. (14); s_fb is (nfb, n_out, P)."""
    cell = lambda xx, zz: model_of(xx).cell(z_in_t, zz)
    if sensitivity == "jvp":
        tangents_fb = s_fb.reshape(-1, x.shape[0]).T  # (P, nfb * n_out)
        eye = jnp.eye(x.shape[0], dtype=x.dtype)
        push = lambda tx, tz: jax.jvp(cell, (x, z_fb), (tx, tz))
        c, dc = jax.vmap(push, out_axes=(None, 0))(eye, tangents_fb)
        return c, dc.T
    c, vjp_fn = jax.vjp(cell, x, z_fb)
    n_out = c.shape[0]
    ex, efb = jax.vmap(vjp_fn)(
        jnp.eye(n_out, dtype=c.dtype)
    )  # explicit derivatives, rows per output
    nfb = s_fb.shape[0]
    d = efb.reshape(n_out, nfb, n_out)  # de c(t)/dc(t - d_k), eq. (14)
    return c, ex + jnp.einsum("okj,kjp->op", d, s_fb)


def rtrl_scan(model: DRN, data: SeqData, *, want: str = "grad", sensitivity: str = "vjp"):
    """One forward-in-time pass over one sequence with the sensitivities of eq. (14).

    **Arguments:**
    - `model`: the DRN.
    - `data`: one prepared sequence (`jaxdrn._loss.prepare`).
    - `want`: `"grad"` for (F, dF/dx) by eq. (13); `"gn"` for (F, J^T W J, J^T W r) with r = c - y,
      the Gauss-Newton terms that Levenberg-Marquardt needs, accumulated in the scan; `"jac"` for
      (F, J) with the Jacobian rows dc(t)/dx in physical units, shape (Q, n_out, P).
    - `sensitivity`: `"vjp"` or `"jvp"` (see the module docstring).

    **Returns:** a tuple as described for `want`; all vectors over the flat x of
    `ravel_pytree(model)`.
    """
    x, unravel = ravel_pytree(model)
    p = x.shape[0]
    n_out = model.n_out
    h = model.max_feedback_delay
    idx = jnp.asarray(model.feedback_delays) - 1
    dtype = x.dtype
    s_init = jnp.zeros((h, n_out, p), dtype)  # initial conditions do not depend on x
    if want == "grad":
        acc0 = (jnp.zeros((), dtype), jnp.zeros((p,), dtype))
    elif want == "gn":
        acc0 = (jnp.zeros((), dtype), jnp.zeros((p, p), dtype), jnp.zeros((p,), dtype))
    else:
        acc0 = (jnp.zeros((), dtype),)

    def step(carry, xs):
        chist, shist, acc = carry
        z_in_t, y_t, w_t = xs
        c, s = _step_sensitivity(
            unravel, x, z_in_t, chist[idx].reshape(-1), shist[idx], sensitivity
        )
        r = c - y_t
        f = acc[0] + jnp.sum(w_t * r * r)
        if want == "grad":
            acc = (f, acc[1] + 2.0 * (w_t * r) @ s)  # eq. (13): dF/dc(t) = -2 w e(t)
        elif want == "gn":
            ws = w_t[:, None] * s
            acc = (f, acc[1] + s.T @ ws, acc[2] + ws.T @ r)
        else:
            acc = (f,)
        carry = (
            jnp.concatenate([c[None], chist[:-1]], axis=0),
            jnp.concatenate([s[None], shist[:-1]], axis=0),
            acc,
        )
        return carry, (s if want == "jac" else None)

    (_, _, acc), rows = jax.lax.scan(step, (data.c0, s_init, acc0), (data.z_in, data.yn, data.w))
    if want == "jac":
        sc = 1.0 if model.output_scaling is None else jnp.asarray(model.output_scaling[1], dtype)
        return acc[0], rows * jnp.reshape(sc, (-1, 1))
    return acc


def gauss_newton(model: DRN, data: SeqData, *, sensitivity: str = "vjp"):
    """F, J^T W J and J^T W r summed over a batch of sequences (leading axis), for
    Levenberg-Marquardt.

    **Arguments:**
    - `model`: the DRN.
    - `data`: prepared sequences stacked on a leading experiment axis.
    - `sensitivity`: `"vjp"` or `"jvp"`.

    **Returns:** (F, JtJ (P, P), Jtr (P,)); the gradient of F is 2 * Jtr.
    """
    out = jax.vmap(lambda d: rtrl_scan(model, d, want="gn", sensitivity=sensitivity))(data)
    return jax.tree_util.tree_map(lambda a: jnp.sum(a, axis=0), out)


def rtrl_loss_and_flat_grad(model: DRN, data: SeqData, *, sensitivity: str = "vjp"):
    """F and dF/dx (flat) summed over a batch of sequences (leading axis) by RTRL.

    **Arguments:**
    - `model`: the DRN.
    - `data`: prepared sequences stacked on a leading experiment axis.
    - `sensitivity`: `"vjp"` or `"jvp"`.

    **Returns:** (F, flat gradient (P,)).
    """
    out = jax.vmap(lambda d: rtrl_scan(model, d, want="grad", sensitivity=sensitivity))(data)
    return jax.tree_util.tree_map(lambda a: jnp.sum(a, axis=0), out)
