"""Weight decay and Bayesian regularisation (MATLAB's `trainbr`) on any least-squares problem.

Regularised performance index (Foresee and Hagan, 1997; MacKay, 1992):

    F(x) = beta E_D(x) + alpha E_W(x),   E_D = sum of squared residuals,  E_W = x . x,

minimised as E_D + lam E_W with lam = alpha / beta (the same minimiser). Bayesian regularisation
re-estimates alpha and beta from the Gauss-Newton Hessian H = 2 beta J^T J + 2 alpha I at the
current point:

    gamma = P - 2 alpha tr(H^-1)          (effective number of parameters)
    alpha = gamma / (2 E_W),   beta = (N - gamma) / (2 E_D)

with N the number of residuals. These are the fixed-point conditions of the evidence
p(data | alpha, beta) of a Gaussian prior on x and Gaussian noise (exact for linear models).

The decay lam travels in the data PyTree, `(inner data, lam)`, not in the problem: every member of
an ensemble (each one a dataset variant of the engine) then carries its own lam, as `trainbr`
keeps its own alpha and beta per network.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp


class WeightDecay(eqx.Module):
    """A problem plus lam x . x; `data` is the pair `(inner data, lam)` with lam >= 0 a scalar.

    **Arguments:**

    - `problem`: any problem with `loss(x, data)` and `gauss_newton(x, data)`.
    """

    problem: Any

    def loss(self, x, data):
        """E_D(x) + lam x . x."""
        inner, lam = data
        return self.problem.loss(x, inner) + lam * (x @ x)

    def gauss_newton(self, x, data):
        """(F, J^T J + lam I, J^T r + lam x): the regulariser as sqrt(lam) x extra residuals."""
        inner, lam = data
        f, jtj, jtr = self.problem.gauss_newton(x, inner)
        eye = jnp.eye(x.shape[0], dtype=x.dtype)
        return f + lam * (x @ x), jtj + lam * eye, jtr + lam * x

    def loss_and_grad(self, x, data):
        """F and its gradient."""
        f, jtj, jtr = self.gauss_newton(x, data)
        return f, 2.0 * jtr


def mackay_update(jtj, e_d, e_w, n_residuals, alpha, beta):
    """One re-estimation of alpha, beta and gamma from the Gauss-Newton Hessian (see module doc).

    Works under `jit` and `vmap` (one call per ensemble member).

    **Arguments:**

    - `jtj`: J^T J of the data residuals, (P, P).
    - `e_d`: E_D, the sum of squared residuals.
    - `e_w`: E_W = x . x.
    - `n_residuals`: N, the number of residuals (samples times outputs).
    - `alpha`, `beta`: the current hyperparameters (> 0).

    **Returns:** `(alpha, beta, gamma)`, the new values and the effective number of parameters
    gamma in [0, P]. Guards keep them positive and finite when E_D or E_W vanish.
    """
    p = jtj.shape[0]
    dtype = jtj.dtype
    eye = jnp.eye(p, dtype=dtype)
    h = 2.0 * beta * jtj + 2.0 * alpha * eye
    # tr(H^-1) from a Cholesky factor; eigen-decomposition would give the same in O(P^3) too
    chol = jax.scipy.linalg.cho_factor(h)
    tr_inv = jnp.trace(jax.scipy.linalg.cho_solve(chol, eye))
    gamma = jnp.clip(p - 2.0 * alpha * tr_inv, 0.0, p)
    tiny = jnp.finfo(dtype).tiny
    new_alpha = jnp.maximum(gamma, 1e-3) / (2.0 * jnp.maximum(e_w, tiny))
    new_beta = jnp.maximum(n_residuals - gamma, 1.0) / (2.0 * jnp.maximum(e_d, tiny))
    return new_alpha, new_beta, gamma


def initial_hyper(e_d, e_w, n_residuals, p):
    """A starting point with a weak prior: beta from the residuals as if gamma = P, lam small.

    **Arguments:**

    - `e_d`, `e_w`: E_D and E_W at the initial parameters.
    - `n_residuals`: N.
    - `p`: the number of parameters.

    **Returns:** `(alpha, beta)` with lam = alpha / beta small.
    """
    beta = jnp.maximum(n_residuals - p, 1.0) / (2.0 * jnp.maximum(e_d, 1e-30))
    alpha = p / (2.0 * jnp.maximum(e_w, 1e-30)) * 1e-3
    return alpha, beta
