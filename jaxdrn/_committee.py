"""A committee of DRNs: the mean of several trained networks' outputs, each network run on its own.

Averaging independently trained networks cancels part of the error in which they differ (their
random initialisation, the minimum each training settled in) and keeps the part they share. In a
free run every member feeds back its *own* outputs (eq. 11's recurrence, run K times), and only
the outputs are averaged: the committee is K DRN simulations and a mean, not one DRN with averaged
weights (which would be a different, untrained network). A committee is stored as its stack of
members (`save_model` of a DRN with a leading member axis; `load_model` returns the stack).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._drn import DRN
from ._loss import check_drn


@eqx.filter_jit
def _members_run(models: DRN, u, options: dict):
    return eqx.filter_vmap(lambda m: m(u, **options))(models)


def committee_predict(models: DRN, u: Float[Array, "Q ..."], **options) -> Float[Array, "Q ..."]:
    """The output of a committee of DRNs: the mean over members of each member's own run.

    **Arguments:**

    - `models`: the members, a DRN with a leading member axis (`init_ensemble`,
        `EnsembleResult.models`, `RecordsFit.models`, or `load_model` of a saved stack); one
        member (K = 1) gives that network's output.
    - `u`: inputs, as for `DRN.__call__`.
    - `options`: `u_init`, `y_init`, `y` and `mode`, as for `DRN.__call__`, the same for every
        member. With the default `mode="parallel"` (free run) every member feeds back its own
        outputs and only the outputs are averaged; `mode="series-parallel"` averages the
        members' one-step-ahead predictions from the measured outputs `y`.

    **Returns:**

    The mean output, shaped as one member's output: (Q,) for one output, (Q, n_out) otherwise.
    """
    check_drn(models, batched=True, name="models")
    unknown = sorted(set(options) - {"u_init", "y_init", "y", "mode"})
    if unknown:
        raise TypeError(
            f"committee_predict got unknown options {unknown}; it takes u_init, y_init, y and "
            "mode (see DRN.__call__)."
        )
    return jnp.mean(_members_run(models, jnp.asarray(u), options), axis=0)
