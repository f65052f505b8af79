"""One Levenberg-Marquardt iteration with MATLAB `trainlm` semantics, compiled with `lax` loops."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve

MAX_TRIALS = 100  # trial steps per LM iteration at most (see lm_step)


def lm_step(
    loss_fn, x, f, jtj, jtr, mu, *, mu_dec: float, mu_inc: float, mu_max: float, outputs=None,
    skip=None,
):  # fmt: skip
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
    - `outputs`: None, or what the problem's rollout produced at `x` (a PyTree); then `loss_fn`
        returns (F, outputs) and the accepted trial point's outputs are returned too, so that the
        next Gauss-Newton pass need not roll the network out again.
    - `skip`: None, or a boolean scalar: when true no trial step is taken (x, F and mu come back
        unchanged). The engine passes "training has stopped" here instead of wrapping the call
        in `lax.cond`: under `vmap` a cond with a batched predicate runs both branches anyway,
        and the batching rules of the problem's loss (e.g. the DRN's lane pass) are not
        applied inside its branches.

    **Returns:**

    (new x, new F, new mu, accepted), and with `outputs` the outputs at the new x as a fifth
    entry; x and F unchanged when no step was accepted before mu exceeded `mu_max` (or within
    `MAX_TRIALS` trials; the next iteration goes on from the raised mu).
    """
    with_outputs = outputs is not None
    if not with_outputs:
        plain_loss = loss_fn
        loss_fn, outputs = (lambda xx: (plain_loss(xx), ())), ()
    eye = jnp.eye(x.shape[0], dtype=x.dtype)

    # At most MAX_TRIALS trial steps per call, whatever the settings: with mu_inc close to 1 (or
    # an inf mu_max) "raise mu until accepted or above mu_max" could take forever inside one
    # compiled loop, where Ctrl-C does not reach. trainlm's defaults need at most ~31 trials.
    def cond(carry):
        _, _, mu_c, accepted, i, _ = carry
        return (~accepted) & (mu_c <= mu_max) & (i < MAX_TRIALS)

    def body(carry):
        _, _, mu_c, _, i, _ = carry
        chol = jnp.linalg.cholesky(jtj + mu_c * eye)
        x_try = x - cho_solve((chol, True), jtr)
        f_try, out_try = loss_fn(x_try)
        ok = jnp.isfinite(f_try) & (f_try < f)
        # trainlm floors mu at 1e-20 after a decrease.
        mu_next = jnp.where(ok, jnp.maximum(mu_c * mu_dec, 1e-20), mu_c * mu_inc)
        x_new, f_new = jnp.where(ok, x_try, x), jnp.where(ok, f_try, f)
        # a rejected trial leaves the outputs of x (the loop stops at the first accepted one)
        out_new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), out_try, outputs)
        return x_new, f_new, mu_next.astype(mu_c.dtype), ok, i + 1, out_new

    start = jnp.asarray(False) if skip is None else jnp.asarray(skip)  # "accepted": no trial
    init = (x, f, mu, start, jnp.asarray(0, jnp.int32), outputs)
    out = jax.lax.while_loop(cond, body, init)
    return out[:4] + (out[5],) if with_outputs else out[:4]


def check_lm_settings(*, mu, mu_dec, mu_inc, mu_max, dtype=None) -> None:
    """Raise naming the setting unless the LM settings let the loop terminate (in `dtype`).

    `mu_inc > 1` (else raising mu never reaches `mu_max`), `0 < mu_dec < 1`, `mu > 0`, all finite,
    and `mu` and `mu_max` finite in the parameters' dtype (1e39 is inf in float32, and
    `inf <= inf` never stops). Traced values are skipped.

    **Arguments:**

    - `mu`, `mu_dec`, `mu_inc`, `mu_max`: the settings (real scalars).
    - `dtype`: the dtype the loop runs in (the model's), or None to skip that check.

    **Returns:**

    None.
    """
    values = {"mu": mu, "mu_dec": mu_dec, "mu_inc": mu_inc, "mu_max": mu_max}
    if any(isinstance(v, jax.core.Tracer) for v in values.values()):
        return
    for name, v in values.items():
        a = np.asarray(v) if not isinstance(v, (str, bytes)) else np.asarray(None)
        if isinstance(v, bool) or a.shape != () or a.dtype.kind not in "iuf":
            raise TypeError(f"`{name}` must be a real number; got {v!r}.")
        if not np.isfinite(a):
            raise ValueError(f"`{name}` must be finite; got {v!r}.")
        values[name] = float(a)
    if not values["mu"] > 0:
        raise ValueError(f"`mu` must be positive; got {mu!r}.")
    if not 0 < values["mu_dec"] < 1:
        raise ValueError(f"`mu_dec` must lie in (0, 1) (it lowers mu on success); got {mu_dec!r}.")
    if not values["mu_inc"] > 1:
        raise ValueError(
            f"`mu_inc` must be > 1 (it raises mu after a failed trial step, until `mu_max`); "
            f"got {mu_inc!r}."
        )
    if not values["mu_max"] > 0:
        raise ValueError(f"`mu_max` must be positive; got {mu_max!r}.")
    if dtype is None:
        return
    big = float(jnp.finfo(dtype).max)
    for name in ("mu", "mu_max"):
        if values[name] > big:
            raise ValueError(
                f"`{name}`={values[name]!r} is not finite in the model's dtype {jnp.dtype(dtype)} "
                f"(largest {big:.3g}); LM could then never stop. Use a smaller value."
            )
