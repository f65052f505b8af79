"""RTRL for an ensemble of same-configuration single-output DRNs, the member axis last.

`vmap` of the one-network scan (`jaxdrn._rtrl.rtrl_scan`) puts the member axis first, so every
step is a batch of tiny (P,)-vector ops that XLA:CPU cannot vectorise across members. Here the
members of a chunk are the last (lane) axis of every array and eq. (14) is written out in closed
form with the explicit derivatives of eqs. (9)-(11), delta = w2 (1 - y^2):
de c/dw1 = delta (x) z_in, de c/dw3 = delta (x) z_fb, de c/db1 = delta, de c/dw2 = y,
de c/db2 = 1 and de c/dc(t-k) = sum_j delta_j w3[j, k]. Every step is then a few elementwise
loops over (P, chunk) arrays that stay in cache; `lax.map` runs the chunks one after another.
Measured at m = 10, K = 4096 on one core, that loop is bound by cache bandwidth: each step reads
and writes a few (P, chunk) arrays (the sensitivities and the gradient), so float32 is twice as
fast as float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from ._drn import DRN
from ._loss import RawSeq


def supported(models: DRN) -> bool:
    """Whether the lane layout handles this configuration (one output; any inputs and delays)."""
    return models.n_out == 1


def _chunk_grad(template: DRN, xc, seqs: list[RawSeq], unroll: int):
    """F (B,) and dF/dx (P, B) for one chunk of B members, flat weights xc (P, B)."""
    m, di, df = template.hidden, template.w1.shape[1], template.w3.shape[1]
    dtype = xc.dtype
    # rows of x in ravel_pytree order: w1 (m, di), w3 (m, df), b1, w2, b2 (row-major)
    o1, o3, ob = m * di, m * (di + df), m * (di + df + 1)
    w1 = xc[:o1].reshape(m, di, -1)
    w3 = xc[o1:o3].reshape(m, df, -1)
    b1, w2, b2 = xc[o3:ob], xc[ob : ob + m], xc[ob + m]
    b = xc.shape[1]
    p = xc.shape[0]
    h = template.max_feedback_delay
    delays = template.feedback_delays
    in_delays = template.input_delays
    out_sc = template.output_scaling
    wgt = 1.0 if out_sc is None else float(out_sc[1][0]) ** 2  # eq. (12) in physical units

    # The sensitivities dc(t-k)/dx live in a ring of h slots, s(t) in slot t mod h. Rotating a
    # tuple history instead makes XLA copy every (P, B) slot each step (the while loop's carry
    # positions change); with the ring, each slot is overwritten in place by the step that
    # reads it last. So one loop iteration runs `period` steps (a multiple of h) with the slot
    # roles fixed at trace time.
    period = h * unroll

    def step(carry, u_t, y_t, phase):
        phist, chist, slots, f, g = carry
        pt = template._scale_in(u_t.astype(dtype))  # (n_in,), shared by all members
        z_in = jnp.concatenate([pt if d == 0 else phist[d - 1] for d in in_delays])
        z_fb = [chist[d - 1] for d in delays]  # (B,) each
        n = b1 + sum(w1[:, i] * z_in[i] for i in range(di))  # eq. (11)
        n = n + sum(w3[:, k] * z_fb[k] for k in range(df))
        y = jnp.tanh(n)  # eq. (10)
        c = jnp.sum(w2 * y, axis=0) + b2  # eq. (9)
        delta = w2 * (1.0 - y * y)  # (m, B)
        ex = jnp.concatenate(
            [
                (delta[:, None] * z_in[None, :, None]).reshape(m * di, b),
                (delta[:, None] * jnp.stack(z_fb)[None]).reshape(m * df, b),
                delta,
                y,
                jnp.ones((1, b), dtype),
            ]
        )
        s = ex
        for k, d in enumerate(delays):  # eq. (14): de c/dc(t-d) = sum_j delta_j w3[j, k]
            s = s + jnp.sum(delta * w3[:, k], axis=0) * slots[(phase - d) % h]
        r = c - template._unscale_out(y_t.astype(dtype))[0]
        wr = wgt * r
        slots = slots[:phase] + (s,) + slots[phase + 1 :]  # s(t - h) is no longer needed
        return (
            (pt,) + phist[:-1] if phist else (),
            (c,) + chist[:-1],
            slots,
            f + wr * r,
            g + (2.0 * wr) * s,  # eq. (13)
        )

    def one(seq: RawSeq):
        q = seq.u.shape[0]
        n_iter = q // period

        def body(i, carry):
            t0 = i * period
            us = jax.lax.dynamic_slice_in_dim(seq.u, t0, period)
            ys = jax.lax.dynamic_slice_in_dim(seq.y, t0, period)
            for j in range(period):
                carry = step(carry, us[j], ys[j], j % h)
            return carry

        p0 = tuple(seq.p0[k] for k in range(seq.p0.shape[0]))
        c0 = tuple(jnp.broadcast_to(seq.c0[k, 0], (b,)) for k in range(h))
        # slot (-k) mod h holds s(-k) = 0: the initial conditions do not depend on x
        s0 = tuple(jnp.zeros((p, b), dtype) for _ in range(h))
        carry = (p0, c0, s0, jnp.zeros((b,), dtype), jnp.zeros((p, b), dtype))
        carry = jax.lax.fori_loop(0, n_iter, body, carry)
        for t in range(n_iter * period, q):  # the last q mod period steps (period | t0)
            carry = step(carry, seq.u[t], seq.y[t], t % h)
        return carry[3], carry[4]

    parts = [one(seq) for seq in seqs]
    return sum(f for f, _ in parts), sum(g for _, g in parts)


def lanes_loss_and_flat_grad(models: DRN, seqs: list[RawSeq], *, chunk: int, unroll: int = 1):
    """F and dF/dx for K stacked single-output DRNs on the same data, by eq. (14) in lanes.

    **Arguments:**

    - `models`: DRNs stacked on a leading member axis (one configuration, `n_out == 1`).
    - `seqs`: the experiments (`jaxdrn._loss.raw_sequences`); F is summed over them.
    - `chunk`: members per chunk (the lane width of every step's arrays). K need not be a
        multiple: the last chunk is padded with copies of the last member and cut off again.
    - `unroll`: rings of h = max feedback delay time steps per loop iteration.

    **Returns:**

    (F (K,), flat gradients (K, P) in the order of `ravel_pytree` of one member).
    """
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    xs = jax.vmap(lambda mm: ravel_pytree(mm)[0])(models)  # (K, P)
    k, p = xs.shape
    b = min(chunk, k)
    n = -(-k // b)
    if n * b > k:  # copies compute what the last member computes, so they cannot fail
        xs = jnp.concatenate([xs, jnp.repeat(xs[-1:], n * b - k, axis=0)])
    lanes = xs.reshape(n, b, p).transpose(0, 2, 1)  # (chunks, P, B): members last
    f, g = jax.lax.map(lambda xc: _chunk_grad(template, xc, seqs, unroll), lanes)
    return f.reshape(n * b)[:k], g.transpose(0, 2, 1).reshape(n * b, p)[:k]
