"""Dynamic backpropagation in reverse time (BPTT): reverse-mode autodiff through the rollout
scan."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._drn import DRN
from ._loss import SeqData, sse, sse_and_outputs


def total_sse(model: DRN, data: SeqData):
    """F of eq. (12) summed over a batch of sequences (leading axis), closed loop.

    **Arguments:**

    - `model`: the DRN.
    - `data`: prepared sequences stacked on a leading experiment axis.

    **Returns:**

    The scalar F.
    """
    if data.z_in.shape[0] == 1:  # vmap over one experiment would copy its arrays
        return sse(model, jax.tree_util.tree_map(lambda a: a[0], data))
    return jnp.sum(jax.vmap(lambda d: sse(model, d))(data))


def total_sse_and_outputs(model: DRN, data: SeqData):
    """`total_sse` together with the closed-loop outputs, (experiments, Q, n_out) normalised."""
    if data.z_in.shape[0] == 1:  # as in total_sse
        f, c = sse_and_outputs(model, jax.tree_util.tree_map(lambda a: a[0], data))
        return f, c[None]
    f, c = jax.vmap(lambda d: sse_and_outputs(model, d))(data)
    return jnp.sum(f), c


def bptt_loss_and_grad(model: DRN, data: SeqData):
    """F and its gradient (shaped like the model) by reverse mode through the scan.

    **Arguments:**

    - `model`: the DRN.
    - `data`: prepared sequences stacked on a leading experiment axis.

    **Returns:**

    (F, gradient as a DRN).
    """
    return jax.value_and_grad(total_sse)(model, data)
