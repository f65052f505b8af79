"""One Levenberg-Marquardt iteration with MATLAB `trainlm` semantics, compiled with `lax` loops."""

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve


def lm_step(loss_fn, x, f, jtj, jtr, mu, *, mu_dec: float, mu_inc: float, mu_max: float):
    """Raise mu until a trial step lowers F, then lower it (trainlm's inner loop).

    The step solves (J^T J + mu I) dx = -J^T r by Cholesky; J = dc/dx comes from the RTRL pass, so
    this is exact Gauss-Newton on the closed-loop (dynamic) Jacobian. A trial point whose loss is
    not finite (or whose Cholesky factor failed and gave NaNs) is rejected like a worse one: mu goes
    up, so a fault can never be accepted.

    **Arguments:**

    - `loss_fn`: flat parameters -> F (closed-loop SSE of eq. 12).
    - `x`, `f`: current flat parameters and their loss.
    - `jtj`, `jtr`: J^T W J (P, P) and J^T W r (P,) at `x`.
    - `mu`: current damping.
    - `mu_dec`, `mu_inc`, `mu_max`: trainlm's factors and limit.

    **Returns:**

    (new x, new F, new mu, accepted); x and F unchanged when no step was accepted
    before mu exceeded `mu_max`.
    """
    eye = jnp.eye(x.shape[0], dtype=x.dtype)

    def cond(carry):
        _, _, mu_c, accepted = carry
        return (~accepted) & (mu_c <= mu_max)

    def body(carry):
        _, _, mu_c, _ = carry
        chol = jnp.linalg.cholesky(jtj + mu_c * eye)
        x_try = x - cho_solve((chol, True), jtr)
        f_try = loss_fn(x_try)
        ok = jnp.isfinite(f_try) & (f_try < f)
        # trainlm floors mu at 1e-20 after a decrease.
        mu_next = jnp.where(ok, jnp.maximum(mu_c * mu_dec, 1e-20), mu_c * mu_inc)
        return jnp.where(ok, x_try, x), jnp.where(ok, f_try, f), mu_next.astype(mu_c.dtype), ok

    return jax.lax.while_loop(cond, body, (x, f, mu, jnp.asarray(False)))
