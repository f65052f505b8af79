"""Dynamic backpropagation forward in time (RTRL): eqs. (13)-(14), the Jacobian, J^T J for LM.

The parameters are handled as one flat vector x (`jax.flatten_util.ravel_pytree(model)`, fields
in the order w1, w3, b1, w2, b2, each row-major); that is also the column order of the Jacobian.
The scan carries the output history c(t-1..t-h), the total sensitivities dc(t-k)/dx of eq. (14)
for k = 1..h, and the accumulators, so memory does not grow with the sequence length Q. Given a
`RawSeq` (what `loss_and_grad` passes), the scan also delays and scales the raw data itself, with
the short input history in the carry, so nothing of length Q is built from the data either.

One network's Gauss-Newton terms (what `fit`'s Levenberg-Marquardt needs each epoch) are computed
block by block instead (`gauss_newton_blocks`): per block of `GN_BLOCK` steps the rollout gives
every output, the explicit derivatives of all steps are formed at once, only eq. (14)'s linear
recursion loops over time, and J^T W J is one matrix product per block. Memory is one block's,
whatever Q; under `vmap` (ensembles) `gauss_newton` keeps the one-step scan. (The training
engine's DRN problem hands vmapped single-output members to the native lane kernel instead where
it runs: `jaxdrn._train.DRNProblem.gauss_newton`.)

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
import numpy as np
from jax.flatten_util import ravel_pytree

from ._drn import DRN
from ._loss import RawSeq, SeqData

SENSITIVITIES = ("structured", "vjp", "jvp")
# Time steps per block of the one-network Gauss-Newton pass (`gauss_newton_blocks`): long
# enough that the per-block work is large matrix operations, short enough that a block's
# temporaries (about 3 x GN_BLOCK x P numbers) stay small. 0: the one-step scan throughout
# (read at trace time; benchmarks/peers.py times both).
GN_BLOCK = 1024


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


def uses_outputs(data, sensitivity: str = "structured") -> bool:
    """Whether `gauss_newton` on `data` runs the blocked pass (which can take given outputs)."""
    return sensitivity == "structured" and isinstance(data, SeqData) and bool(GN_BLOCK)


def gauss_newton(model: DRN, data: SeqData, *, sensitivity: str = "structured", outputs=None):
    """F, J^T W J and J^T W r summed over a batch of sequences (leading axis), for
    Levenberg-Marquardt.

    One network with the structured derivatives runs the blocked pass (`gauss_newton_blocks`);
    under `vmap` (an ensemble) each member runs the one-step scan (`rtrl_scan`), whose memory
    does not grow with the number of members times the block.

    **Arguments:**

    - `model`: the DRN.
    - `data`: prepared sequences stacked on a leading experiment axis.
    - `sensitivity`: `"structured"`, `"vjp"` or `"jvp"`.
    - `outputs`: None, or the closed-loop outputs of `model` on `data` in normalised units,
        (experiments, Q, n_out), as `model.rollout` gives them (e.g. from LM's accepted trial
        point): the blocked pass then skips its own rollout. Used only where `uses_outputs`.

    **Returns:**

    (F, JtJ (P, P), Jtr (P,)); the gradient of F is 2 * Jtr.
    """
    scan = lambda mm, d: _over_experiments(
        lambda e: rtrl_scan(mm, e, want="gn", sensitivity=sensitivity), d
    )
    if not uses_outputs(data, sensitivity):
        return scan(model, data)
    x = ravel_pytree(model)[0]
    # the layout from host zeros, so that neither function below closes over traced arrays
    shape = jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), model)
    unravel = ravel_pytree(shape)[1]
    blocked = lambda xx, d, c: _over_experiments(
        lambda e: gauss_newton_blocks(unravel(xx), e[0], outputs=e[1]), (d, c)
    )
    fn = jax.custom_batching.custom_vmap(blocked)

    @fn.def_vmap
    def _members(axis_size, in_batched, xx, d, c):
        # the one-step scan computes c(t) in its loop anyway: the outputs are not needed
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, tuple(in_batched[:2]))
        out = jax.vmap(lambda a, e: scan(unravel(a), e), in_axes=axes)(xx, d)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return fn(x, data, outputs)


def _gn_block(model: DRN, carry, z_in, yn, w, c=None):
    """Advance the blocked Gauss-Newton pass over one block of L time steps (L static).

    The carry holds c(t0-1..t0-h) (h, n_out), dc(t0-k)/dx (h, n_out, P) and the accumulators
    (F, its compensation, J^T W J, J^T W r). The closed-loop outputs come from the rollout
    (eqs. 9-11); with them every z_fb(t) is known, so the explicit derivatives of eqs. (9)-(11)
    are computed for all L steps at once. Only the linear recursion of eq. (14) stays a loop
    over time, and J^T W J of the block is one matrix product of its (P, L) rows. `c`, when
    given, is the block's rollout (L, n_out) computed elsewhere (the same numbers).
    """
    chist, shist, f0, comp0, jtj0, jtr0 = carry
    x, _ = ravel_pytree(model)
    n_steps, p = z_in.shape[0], x.shape[0]
    n_out, m, h = model.n_out, model.hidden, model.max_feedback_delay
    w1, w3, b1, w2 = model.w1, model.w3, model.b1, model.output_weights()
    dtype = x.dtype
    c = model.rollout(z_in, chist) if c is None else c  # (L, n_out), eqs. (9)-(11)
    chain = jnp.concatenate([chist[::-1], c])  # chain[h + t] = c(t0 + t)
    z_fb = jnp.concatenate([chain[h - d : h - d + n_steps] for d in model.feedback_delays], 1)
    y = jnp.tanh(z_in @ w1.T + z_fb @ w3.T + b1)  # (L, m), eqs. (10)-(11)
    delta = w2[None] * (1.0 - y * y)[:, None, :]  # (L, n_out, m): de c_o / de n_j
    eye = jnp.eye(n_out, dtype=dtype)
    outer = lambda a, b: (a[..., None] * b[:, None, None, :]).reshape(n_steps, n_out, -1)
    ex = jnp.concatenate(
        [
            outer(delta, z_in),
            outer(delta, z_fb),
            delta,
            (eye[None, :, :, None] * y[:, None, None, :]).reshape(n_steps, n_out, n_out * m),
            jnp.broadcast_to(eye, (n_steps, n_out, n_out)),
        ],
        axis=2,
    )  # explicit de c(t)/dx, (L, n_out, P), in the order of ravel_pytree(model)
    efb = jnp.einsum("lom,mf->lof", delta, w3)  # de c(t)/dc(t - d_k), (L, n_out, n_out * nfb)

    if n_out == 1:  # without the size-1 axis, which made XLA copy the scanned arrays
        ex, efb, shist = ex[:, 0], efb[:, 0], shist[:, 0]

    def step(hist, xs):  # eq. (14): the total derivative, the only recursion in time
        ex_t, efb_t = xs
        s = ex_t
        for k, d in enumerate(model.feedback_delays):
            if n_out == 1:
                s = s + efb_t[k] * hist[d - 1]
            else:
                s = s + efb_t[:, k * n_out : (k + 1) * n_out] @ hist[d - 1]
        return (s,) + hist[:-1], s

    hist0 = tuple(shist[k] for k in range(h))
    hist, sens = jax.lax.scan(step, hist0, (ex, efb), unroll=max(h, 1))
    rows = sens.reshape(n_steps * n_out, p).T  # (P, L n_out): J^T of the block
    r = (c - yn).reshape(-1)
    wv = w.reshape(-1)
    # F of eq. (12); across blocks by compensated summation (see rtrl_scan)
    term = jnp.sum(wv * r * r) - comp0
    f = f0 + term
    comp = (f - f0) - term
    jtj = jtj0 + jax.lax.dot_general(rows * wv, rows, (((1,), (1,)), ((), ())))
    jtr = jtr0 + rows @ (wv * r)
    hist = jnp.stack(hist).reshape(h, n_out, p)
    return chain[n_steps:][::-1], hist, f, comp, jtj, jtr


def gauss_newton_blocks(model: DRN, data: SeqData, *, block: int | None = None, outputs=None):
    """F, J^T W J and J^T W r of one prepared sequence, block by block (structured derivatives).

    The same numbers as `rtrl_scan(model, data, want="gn")` (to rounding), faster for one
    network: the per-step loop keeps only eq. (14)'s linear recursion, and J^T W J is one matrix
    product per block instead of a (P, P) outer product per step. Temporary memory is that of
    one block (about 3 L P numbers), whatever the record's length.

    **Arguments:**

    - `model`: the DRN.
    - `data`: one prepared sequence (no leading axis).
    - `block`: time steps per block (default `GN_BLOCK`).
    - `outputs`: None, or `model.rollout(data.z_in, data.c0)` (Q, n_out) already computed: then
        no block rolls the network out again.

    **Returns:**

    (F, JtJ (P, P), Jtr (P,)).
    """
    x = ravel_pytree(model)[0]
    p, dtype = x.shape[0], x.dtype
    q = data.z_in.shape[0]
    h, n_out = model.max_feedback_delay, model.n_out
    zero = jnp.zeros((), dtype)
    carry = (data.c0, jnp.zeros((h, n_out, p), dtype), zero, zero, jnp.zeros((p, p), dtype))
    carry = carry + (jnp.zeros((p,), dtype),)
    if q == 0:
        return zero, carry[4], carry[5]
    size = min(int(block or GN_BLOCK or q), q)
    n_blocks, tail = divmod(q, size)
    arrays = (data.z_in, data.yn, data.w) + (() if outputs is None else (outputs,))
    if n_blocks == 1:
        carry = _gn_block(model, carry, *(a[:size] for a in arrays))
    else:

        def body(cr, i):
            cut = lambda a: jax.lax.dynamic_slice_in_dim(a, i * size, size)
            return _gn_block(model, cr, *(cut(a) for a in arrays)), None

        carry = jax.lax.scan(body, carry, jnp.arange(n_blocks))[0]
    if tail:
        carry = _gn_block(model, carry, *(a[n_blocks * size :] for a in arrays))
    return carry[2], carry[4], carry[5]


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
