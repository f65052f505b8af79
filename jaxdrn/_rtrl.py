"""Dynamic backpropagation forward in time (RTRL): eqs. (13)-(14), the Jacobian, J^T J for LM.

The parameters are handled as one flat vector x (`jax.flatten_util.ravel_pytree(model)`, fields
in the order w1, w3, b1, w2, b2, each row-major); that is also the column order of the Jacobian.
The scan carries the output history c(t-1..t-h), the total sensitivities dc(t-k)/dx of eq. (14)
for k = 1..h, and the accumulators, so memory does not grow with the sequence length Q. Given a
`RawSeq` (what `loss_and_grad` passes), the scan also delays and scales the raw data itself, with
the short input history in the carry, so nothing of length Q is built from the data either.

Three ways of getting the per-step derivatives are offered (`sensitivity=`):
- `"structured"` (default): the explicit derivatives written out by hand from eqs. (9)-(11) (the
  DRN's structure makes them a few outer products); fastest, above all for vmapped ensembles.
- `"vjp"`: one reverse pass through the cell per output channel gives all explicit
  derivatives at once, de c(t)/dx (n_out x P) and de c(t)/dc(t-k) (n_out x n_out per delay).
  With a scalar output this is a single reverse pass per step, O(P) work instead of the O(P m)
  of P forward tangents.
- `"jvp"`: `jax.jvp` pushes the P tangent directions (e_i for x, dc(t-k)/dx_i for the fed-back
  outputs) through the cell, which gives the total derivative of eq. (14) directly, as forward
  mode intends.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from ._drn import DRN
from ._loss import RawSeq, SeqData

SENSITIVITIES = ("structured", "vjp", "jvp")


def _structured_step(model: DRN, z_in_t, z_fb, s_fb):
    """c(t) and dc(t)/dx from hand-derived explicit derivatives (checked against autodiff in tests).

    With delta_o = w2[o] * (1 - y^2): de c_o/dw1 = delta_o (x) z_in, de c_o/dw3 = delta_o (x) z_fb,
    de c_o/db1 = delta_o, de c_o/dw2[o] = y, de c_o/db2[o] = 1, and de c_o/dz_fb = w3^T delta_o.
    Written with broadcasts and small reductions instead of dots: under `vmap` over many networks
    XLA fuses them into a few loops per step, where batched tiny matmuls would each be a kernel.
    """
    w1, w3, b1, w2, b2 = model.w1, model.w3, model.b1, model.output_weights(), model.output_biases()
    n_out = w2.shape[0]
    # matrix-vector products as broadcasts and sums: fused loops, not one dot call each per step
    n = jnp.sum(w1 * z_in_t, axis=1) + jnp.sum(w3 * z_fb, axis=1) + b1  # eq. (11)
    y = jnp.tanh(n)  # eq. (10)
    c = jnp.sum(w2 * y, axis=1) + b2  # eq. (9)
    delta = w2 * (1.0 - y * y)  # (n_out, m)
    eye = jnp.eye(n_out, dtype=c.dtype)
    if n_out == 1:
        d0 = delta[0]
        one = jnp.ones((1,), c.dtype)
        pieces = [jnp.outer(d0, z_in_t).ravel(), jnp.outer(d0, z_fb).ravel(), d0, y, one]
        ex = jnp.concatenate(pieces)[None]
    else:
        ex = jnp.concatenate(
            [
                (delta[:, :, None] * z_in_t).reshape(n_out, -1),
                (delta[:, :, None] * z_fb).reshape(n_out, -1),
                delta,
                (eye[:, :, None] * y).reshape(n_out, -1),
                eye,
            ],
            axis=1,
        )  # same order as ravel_pytree(model): w1, w3, b1, w2, b2
    efb = jnp.sum(delta[:, :, None] * w3[None], axis=1)  # delta @ w3, (n_out, df)
    s = ex
    for k, s_k in enumerate(s_fb):  # eq. (14)
        d_k = efb[:, k * n_out : (k + 1) * n_out]
        # (a size-1 reduction would end XLA's fusion, so SISO multiplies directly)
        s = s + (d_k * s_k if n_out == 1 else jnp.sum(d_k[:, :, None] * s_k[None], axis=1))
    return c, s


def _step_sensitivity(model_of, x, z_in_t, z_fb, s_fb, sensitivity):
    """c(t) and its total derivative dc(t)/dx (n_out, P), eq. (14); s_fb lists dc(t-d_k)/dx."""
    if sensitivity == "structured":
        return _structured_step(model_of(x), z_in_t, z_fb, s_fb)
    cell = lambda xx, zz: model_of(xx).cell(z_in_t, zz)
    if sensitivity == "jvp":
        tangents_fb = jnp.concatenate(s_fb, axis=0).T  # (P, nfb * n_out)
        eye = jnp.eye(x.shape[0], dtype=x.dtype)
        push = lambda tx, tz: jax.jvp(cell, (x, z_fb), (tx, tz))
        c, dc = jax.vmap(push, out_axes=(None, 0))(eye, tangents_fb)
        return c, dc.T
    c, vjp_fn = jax.vjp(cell, x, z_fb)
    n_out = c.shape[0]
    # explicit derivatives de c(t)/dx and de c(t)/dc(t - d_k), one row per output channel
    ex, efb = jax.vmap(vjp_fn)(jnp.eye(n_out, dtype=c.dtype))
    s = ex
    for k, s_k in enumerate(s_fb):  # eq. (14)
        d_k = efb[:, k * n_out : (k + 1) * n_out]
        s = s + (d_k * s_k if n_out == 1 else d_k @ s_k)
    return c, s


def _stream(model: DRN, data: SeqData | RawSeq):
    """What the scan reads per step, and how it turns that into (z_in(t), y_n(t), weight).

    A `SeqData` is read as prepared. A `RawSeq` is delayed and scaled one step at a time, with the
    input history p(t-1..t-hi) in the carry: then nothing of length Q is built inside the compiled
    function (a prepared copy of the data would be O(Q) temporary memory), and without padding the
    weight of eq. (12) is one number per channel (the output scale squared).

    **Returns:**

    (initial extra carry, xs, step function (extra, x_t) -> (extra, z, y_n, w)).
    """
    if isinstance(data, SeqData):
        if model.n_out == 1:
            # the (Q, 1) columns scanned as (Q,) vectors: with their size-1 axis XLA copied them
            # whole before the loop (a layout change), O(Q) temporary memory
            read = lambda extra, xs: (extra, xs[0], xs[1][None], xs[2][None])
            return (), (data.z_in, data.yn[:, 0], data.w[:, 0]), read
        return (), (data.z_in, data.yn, data.w), lambda extra, xs: (extra,) + tuple(xs)
    dtype = model.w1.dtype
    out_sc = model.output_scaling
    w = jnp.ones((model.n_out,), dtype) * (1.0 if out_sc is None else jnp.asarray(out_sc[1], dtype))
    w = w * w

    def read(phist, xs):
        u_t, y_t = xs
        p = model.normalise_input(u_t.astype(dtype))
        # z_in(t) = [p(t - d) for d in input_delays]; phist[k-1] holds p(t-k)
        z = jnp.concatenate([p if d == 0 else phist[d - 1] for d in model.input_delays])
        return (p,) + phist[:-1] if phist else (), z, model.normalise_output(y_t.astype(dtype)), w

    p0 = tuple(data.p0[k] for k in range(data.p0.shape[0]))
    return p0, (data.u, data.y), read


def rtrl_scan(
    model: DRN, data: SeqData | RawSeq, *, want: str = "grad", sensitivity: str = "structured"
):
    """One forward-in-time pass over one sequence with the sensitivities of eq. (14).

    **Arguments:**

    - `model`: the DRN.
    - `data`: one prepared sequence (`jaxdrn._loss.prepare`) or one raw sequence
        (`jaxdrn._loss.raw_sequences`, delayed and scaled inside the scan; same result to rounding).
    - `want`: `"grad"` for (F, dF/dx) by eq. (13); `"gn"` for (F, J^T W J, J^T W r) with r = c - y,
        the Gauss-Newton terms that Levenberg-Marquardt needs, accumulated in the scan; `"jac"` for
        (F, J) with the Jacobian rows dc(t)/dx in physical units, shape (Q, n_out, P).
    - `sensitivity`: `"structured"`, `"vjp"` or `"jvp"` (see the module docstring).

    **Returns:**

    A tuple as described for `want`; all vectors over the flat x of
    `ravel_pytree(model)`.
    """
    x, unravel = ravel_pytree(model)
    p = x.shape[0]
    n_out = model.n_out
    h = model.max_feedback_delay
    delays = model.feedback_delays
    dtype = x.dtype
    # The histories are tuples (index k-1 holds time t-k), so shifting them is free: no copies.
    c_init = tuple(data.c0[k] for k in range(h))
    s_init = tuple(jnp.zeros((n_out, p), dtype) for _ in range(h))  # ICs do not depend on x
    if want == "grad":
        acc0 = (jnp.zeros((), dtype), jnp.zeros((p,), dtype))
    elif want == "gn":
        acc0 = (jnp.zeros((), dtype), jnp.zeros((p, p), dtype), jnp.zeros((p,), dtype))
    else:
        acc0 = (jnp.zeros((), dtype),)

    extra0, xs, read = _stream(model, data)

    def step(carry, xs):
        chist, shist, acc, comp, extra = carry
        extra, z_in_t, y_t, w_t = read(extra, xs)
        z_fb = jnp.concatenate([chist[d - 1] for d in delays])
        s_fb = [shist[d - 1] for d in delays]
        c, s = _step_sensitivity(unravel, x, z_in_t, z_fb, s_fb, sensitivity)
        r = c - y_t
        # F of eq. (12) by compensated (Kahan) summation: a plain running sum over 1e6 steps
        # loses ~4e-4 relative in float32, and LM compares this F with the rollout's `sse`
        # (an XLA reduction); compensated, both are accurate to a few ulps.
        term = jnp.sum(w_t * r * r) - comp
        f = acc[0] + term
        comp = (f - acc[0]) - term
        if want == "grad":
            # eq. (13), with dF/dc(t) = -2 w e(t)
            wr = w_t * r
            g = wr[0] * s[0] if n_out == 1 else jnp.sum(wr[:, None] * s, axis=0)
            acc = (f, acc[1] + 2.0 * g)
        elif want == "gn":
            ws = w_t[:, None] * s
            acc = (f, acc[1] + s.T @ ws, acc[2] + ws.T @ r)
        else:
            acc = (f,)
        carry = ((c,) + chist[:-1], (s,) + shist[:-1], acc, comp, extra)
        return carry, (s if want == "jac" else None)

    # h steps per loop iteration: the rotated histories are back in their carry positions after
    # h steps, so XLA updates them in place instead of copying every (n_out, P) slot each step
    comp0 = jnp.zeros((), dtype)
    carry0 = (c_init, s_init, acc0, comp0, extra0)
    (_, _, acc, _, _), rows = jax.lax.scan(step, carry0, xs, unroll=max(h, 1))
    if want == "jac":
        sc = 1.0 if model.output_scaling is None else jnp.asarray(model.output_scaling[1], dtype)
        return acc[0], rows * jnp.reshape(sc, (-1, 1))
    return acc


def gauss_newton(model: DRN, data: SeqData, *, sensitivity: str = "structured"):
    """F, J^T W J and J^T W r summed over a batch of sequences (leading axis), for
    Levenberg-Marquardt.

    **Arguments:**

    - `model`: the DRN.
    - `data`: prepared sequences stacked on a leading experiment axis.
    - `sensitivity`: `"structured"`, `"vjp"` or `"jvp"`.

    **Returns:**

    (F, JtJ (P, P), Jtr (P,)); the gradient of F is 2 * Jtr.
    """
    return _over_experiments(
        lambda d: rtrl_scan(model, d, want="gn", sensitivity=sensitivity), data
    )


def rtrl_loss_and_flat_grad(model: DRN, data: SeqData, *, sensitivity: str = "structured"):
    """F and dF/dx (flat) summed over a batch of sequences (leading axis) by RTRL.

    **Arguments:**

    - `model`: the DRN.
    - `data`: prepared sequences stacked on a leading experiment axis.
    - `sensitivity`: `"structured"`, `"vjp"` or `"jvp"`.

    **Returns:**

    (F, flat gradient (P,)).
    """
    return _over_experiments(
        lambda d: rtrl_scan(model, d, want="grad", sensitivity=sensitivity), data
    )


def _over_experiments(fn, data):
    """`fn` of each experiment of `data` (leading experiment axis), summed.

    One experiment is passed on as it is: `vmap` over the experiment axis would move the time
    axis of every array to the front for the scan, a copy of the whole record (O(Q) memory).
    """
    if jax.tree_util.tree_leaves(data)[0].shape[0] == 1:
        return fn(jax.tree_util.tree_map(lambda a: a[0], data))
    out = jax.vmap(fn)(data)
    return jax.tree_util.tree_map(lambda a: jnp.sum(a, axis=0), out)
