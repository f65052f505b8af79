"""Series-parallel (open-loop) training problem: the DRN's one-step-ahead error on measured data.

With the measured outputs fed back (teacher forcing), the DRN is a static network of the delayed
inputs and outputs, so the residuals of different samples are independent of each other: the
Jacobian is a plain per-sample derivative, and training costs no recurrence. It is MATLAB's
`narxnet` open-loop training, used as a warm start before closed-loop training: it finds the
one-step dynamics quickly and robustly, and closed-loop training then removes the bias that
one-step training leaves in a free-run simulation.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from ._drn import DRN
from ._predict import initial_window
from ._problem import AbstractProblem

BLOCK = 512  # samples per Jacobian block (bounds the (block * n_out, P) Jacobian in memory)


class OneStepData(NamedTuple):
    """Regressors of the one-step-ahead problem, samples of all records flattened.

    `z_in` (N, di) delayed normalised inputs, `z_fb` (N, df) delayed normalised measured outputs,
    `yn` (N, n_out) normalised targets, `w` (N, n_out) weights (output scale squared, 0 for the
    padding), with N a multiple of the block size.
    """

    z_in: Float[Array, "N di"]
    z_fb: Float[Array, "N df"]
    yn: Float[Array, "N n_out"]
    w: Float[Array, "N n_out"]


def one_step_data(model: DRN, records, *, block: int = BLOCK) -> OneStepData:
    """Build the one-step-ahead regressors of records, each from its own initial window.

    **Arguments:**

    - `model`: a DRN of the configuration to train (delays, scaling, dtype).
    - `records`: a list of `IOData`.
    - `block`: the sample count is padded to a multiple of this (weight 0).

    **Returns:** a `OneStepData`.
    """
    parts = []
    dtype = model.w1.dtype
    hf = model.max_feedback_delay
    for r in records:
        u_init, y_init, u, y = initial_window(model, r)
        z_in = model._prepare(u, u_init)
        yn = model._unscale_out(jnp.asarray(y, dtype))
        padded = jnp.concatenate([model._c_init(y_init, dtype)[::-1], yn], axis=0)
        q = yn.shape[0]
        z_fb = jnp.concatenate([padded[hf - d : hf - d + q] for d in model.feedback_delays], 1)
        sc = 1.0 if model.output_scaling is None else jnp.asarray(model.output_scaling[1], dtype)
        parts.append((z_in, z_fb, yn, jnp.ones_like(yn) * jnp.asarray(sc, dtype) ** 2))
    cat = [jnp.concatenate([p[i] for p in parts]) for i in range(4)]
    pad = -cat[0].shape[0] % block
    cat = [jnp.pad(a, ((0, pad), (0, 0))) for a in cat]
    return OneStepData(*cat)


class OneStepProblem(AbstractProblem):
    """The DRN's series-parallel least-squares problem over its flat parameters.

    F(x) = sum_t sum_o w (y_n - c_n)^2 with c_n(t) = cell(z_in(t), z_fb(t)) (eqs. 9-11 with the
    measured outputs fed back). `data` is a `OneStepData`.

    **Arguments:**

    - `model`: a network of the trained configuration (gives the parameter layout).
    - `block`: samples per Jacobian block (must divide the data's sample count).
    """

    model: DRN
    block: int = eqx.field(static=True, default=BLOCK)

    def _unravel(self, x) -> DRN:
        return ravel_pytree(self.model)[1](x)

    def _residuals(self, x, z_in, z_fb, yn, w):
        c = jax.vmap(self._unravel(x).cell)(z_in, z_fb)
        return (jnp.sqrt(w) * (yn - c)).reshape(-1)

    def loss(self, x, data: OneStepData):
        """F(x), the weighted sum of squared one-step errors."""
        r = self._residuals(x, *data)
        return jnp.sum(r * r)

    def gauss_newton(self, x, data: OneStepData):
        """(F, J^T J, J^T r) with r the weighted residuals, accumulated block by block."""
        p = x.shape[0]
        blocks = jax.tree_util.tree_map(lambda a: a.reshape((-1, self.block) + a.shape[1:]), data)

        def body(carry, blk):
            f, jtj, jtr = carry
            r = self._residuals(x, *blk)
            # the residuals are yn - c, so dr/dx = -sqrt(w) dc/dx
            jac = jax.jacfwd(lambda xx: self._residuals(xx, *blk))(x)
            return (f + r @ r, jtj + jac.T @ jac, jtr + jac.T @ r), None

        zero = jnp.zeros((), x.dtype)
        init = (zero, jnp.zeros((p, p), x.dtype), jnp.zeros((p,), x.dtype))
        (f, jtj, jtr), _ = jax.lax.scan(body, init, blocks)
        return f, jtj, jtr

    def loss_and_grad(self, x, data: OneStepData):
        """F and its gradient (reverse mode)."""
        return jax.value_and_grad(lambda xx: self.loss(xx, data))(x)
