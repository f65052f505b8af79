"""The online update rules: recursive least squares with forgetting, and a plain gradient step."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from ._online import FEEDBACK, AbstractOnlineRule
from ._online_guard import Safeguards, _number, _trace
from ._validate import check_choice, is_concrete


class OnlineRLS(AbstractOnlineRule):
    """Recursive Gauss-Newton (recursive least squares with exponential forgetting).

    Minimises sum_k lambda^(t-k) |y(k) - c(k)|^2 one sample at a time: with psi = dc(t)/dx and
    the a priori error e, K = P psi^T (lambda I + psi P psi^T)^-1, x += K e,
    P = (P - K psi P) / lambda. Memory of about 1 / (1 - lambda) samples.

    **Arguments:**

    - `forgetting`: lambda in (0, 1]; 1 weighs all samples equally (a fixed plant).
    - `init_cov`: P at the start, `init_cov * I` (large: trust the data; small: trust the
        starting network); or one non-negative value per parameter, shape (n_params,) in the
        order of `ravel_pytree(model)`, for P = diag(init_cov): a zero holds that parameter
        fixed (its row and column of P stay zero), e.g. to update only the output layer.
    - `safeguards`: a `Safeguards`.
    - `feedback`: `"a priori"` or `"a posteriori"` (see `AbstractOnlineRule`).
    """

    forgetting: Float[ArrayLike, ""]
    init_cov: Float[ArrayLike, ""]

    def __init__(
        self, forgetting=0.999, init_cov=1.0, safeguards: Safeguards | None = None, *,
        feedback: str = "a priori",
    ):  # fmt: skip
        self.forgetting = _number("forgetting", forgetting)
        if not isinstance(self.forgetting, jax.Array) and not float(self.forgetting) <= 1.0:
            raise ValueError(f"`forgetting` must be in (0, 1]; got {forgetting!r}.")
        self.init_cov = _init_cov(init_cov)
        self.safeguards = _check_safeguards(safeguards)
        self.feedback = check_choice("feedback", feedback, FEEDBACK)

    def initial_cov(self, n_params, dtype):
        p0 = self._p0(n_params, dtype)
        return jnp.diag(p0) if p0.ndim else p0 * jnp.eye(n_params, dtype=dtype)

    def initial_trace(self, n_params, dtype):
        p0 = self._p0(n_params, dtype)
        return jnp.sum(p0) if p0.ndim else p0 * n_params

    def _p0(self, n_params, dtype):
        p0 = jnp.asarray(self.init_cov, dtype)
        if p0.ndim and p0.shape != (n_params,):
            raise ValueError(
                f"`init_cov` has shape {p0.shape} but the network has {n_params} parameters; "
                f"give a scalar or shape ({n_params},)."
            )
        return p0

    def gain(self, cov, psi, e):
        lam = jnp.asarray(self.forgetting, cov.dtype)
        p_psi = cov @ psi.T  # (P, n_out)
        s = lam * jnp.eye(psi.shape[0], dtype=cov.dtype) + psi @ p_psi
        # With s = L L^T and g = P psi^T L^-T: K e = g L^-1 e and K psi P = g g^T. Every entry
        # g_i g_j is computed as g_j g_i, so P stays exactly symmetric, and trace(P) follows
        # from |g|^2 without a pass over the new P.
        n_out = psi.shape[0]
        if n_out <= _UNROLLED:
            g, v = _unrolled_solve(s, p_psi, e)
        else:
            chol = jnp.linalg.cholesky(s)
            g = jax.scipy.linalg.solve_triangular(chol, p_psi.T, lower=True).T
            v = jax.scipy.linalg.solve_triangular(chol, e, lower=True)
        if n_out <= _UNROLLED:  # a sum of rank-one terms, not a reduction over a P x P x n_out
            outer = sum(g[:, k, None] * g[None, :, k] for k in range(n_out))
        else:
            outer = jnp.sum(g[:, None, :] * g[None, :, :], axis=-1)
        trace = (_trace(cov) - jnp.sum(g * g)) / lam
        return g @ v, (cov - outer) / lam, trace


# Up to this many outputs the n_out x n_out Cholesky factor and the two triangular solves are
# written out on scalars: inside a scan, a LAPACK call per sample costs more than the whole
# P x P update of a small network.
_UNROLLED = 4


def _unrolled_solve(s, p_psi, e):
    """g = p_psi L^-T and v = L^-1 e for s = L L^T (Cholesky), unrolled over the n_out rows.

    **Arguments:**

    - `s`: the symmetric positive definite (n_out, n_out) matrix.
    - `p_psi`: (n_params, n_out).
    - `e`: (n_out,).

    **Returns:** (g (n_params, n_out), v (n_out,)).
    """
    n = s.shape[0]
    chol = [[None] * n for _ in range(n)]
    for j in range(n):
        d = s[j, j] - sum(chol[j][k] * chol[j][k] for k in range(j))
        chol[j][j] = jnp.sqrt(d)
        for i in range(j + 1, n):
            chol[i][j] = (s[i, j] - sum(chol[i][k] * chol[j][k] for k in range(j))) / chol[j][j]
    g, v = [], []
    for i in range(n):
        g.append((p_psi[:, i] - sum(chol[i][k] * g[k] for k in range(i))) / chol[i][i])
        v.append((e[i] - sum(chol[i][k] * v[k] for k in range(i))) / chol[i][i])
    return jnp.stack(g, axis=1), jnp.stack(v)


class OnlineGradient(AbstractOnlineRule):
    """A plain gradient step on the instantaneous error: x += eta psi^T e.

    **Arguments:**

    - `learning_rate`: eta >= 0 (0 keeps the parameters: a free run that still carries the
        sensitivities).
    - `normalised`: divide the step by 1 + |psi|^2 (normalised LMS: scale-free and stable for
        eta < 2 on a linear model).
    - `safeguards`: a `Safeguards` (`max_cov` is not used).
    - `feedback`: `"a priori"` or `"a posteriori"` (see `AbstractOnlineRule`).
    """

    learning_rate: Float[ArrayLike, ""]
    normalised: bool = eqx.field(static=True)

    def __init__(
        self, learning_rate=1e-3, *, normalised=False, safeguards=None, feedback="a priori"
    ):
        self.learning_rate = _number("learning_rate", learning_rate, allow_zero=True)
        if not isinstance(normalised, bool):
            raise TypeError(f"`normalised` must be a bool; got {normalised!r}.")
        self.normalised = normalised
        self.safeguards = _check_safeguards(safeguards)
        self.feedback = check_choice("feedback", feedback, FEEDBACK)

    def initial_cov(self, n_params, dtype):
        return jnp.zeros((0,), dtype)

    def gain(self, cov, psi, e):
        step = jnp.asarray(self.learning_rate, psi.dtype) * (psi.T @ e)
        if self.normalised:
            step = step / (1.0 + jnp.sum(psi * psi))
        return step, cov, jnp.zeros((), psi.dtype)


def _init_cov(value):
    """A positive scalar, or per-parameter values (n_params,), non-negative, not all zero."""
    if isinstance(value, (jax.Array, np.ndarray, list, tuple)) and np.ndim(value) >= 1:
        if isinstance(value, jax.Array) and not is_concrete(value):
            return value
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim != 1:
            raise ValueError(f"`init_cov` must be a scalar or shape (n_params,); got {arr.shape}.")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0) or not np.any(arr > 0):
            raise ValueError(
                "`init_cov` per parameter must be finite and non-negative, with at least one "
                "positive entry."
            )
        return arr
    return _number("init_cov", value)


def _check_safeguards(safeguards):
    if safeguards is None:
        return Safeguards()
    if not isinstance(safeguards, Safeguards):
        raise TypeError(
            f"`safeguards` must be a jaxdrn.Safeguards; got {type(safeguards).__name__}."
        )
    return safeguards
