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

`WeightDecay` is the fixed-lam problem for the engine. Bayesian regularisation runs its own
compiled loop (`train_bayes`), because alpha and beta change every epoch, inside the
Levenberg-Marquardt iterations and with mu carried over, as in `trainbr`: each member of an
ensemble keeps its own alpha, beta and gamma, and the members run vmapped in one call.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._engine import TrainState, init_state
from ._lm import lm_step
from ._loop import drive
from ._plan import make_plan
from ._stop import StopReason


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


class Hyperparameters(NamedTuple):
    """trainbr's per-member numbers, carried in the engine state's `opt_state` slot."""

    alpha: jax.Array
    beta: jax.Array
    gamma: jax.Array


def bayes_init(x, alpha, beta, plan, mu) -> TrainState:
    """The engine's state before the first epoch, with alpha, beta (and gamma = P) as its
    `opt_state` (one member; vmap for ensembles)."""
    dt = x.dtype
    hyper = Hyperparameters(
        jnp.asarray(alpha, dt), jnp.asarray(beta, dt), jnp.asarray(x.shape[0], dt)
    )
    return eqx.tree_at(lambda s: s.opt_state, init_state(x, plan, mu), hyper)


def bayes_epoch(s: TrainState, problem, data, val, n_residuals, hp) -> TrainState:
    """One epoch of MATLAB's trainbr for one member: an LM step on F = beta E_D + alpha E_W,
    then alpha, beta and gamma re-estimated (`mackay_update`), with mu carried over.

    As trainbr: the step solves (beta J^T J + (mu + alpha) I) dx = -(beta J^T r + alpha x) and
    is accepted when F falls (mu raised until then, `jaxdrn._lm.lm_step`); after an accepted
    step gamma comes from the Hessian at the point the Jacobian was taken, E_D and E_W from the
    new point. The hold-out loss (plain E_D on `val`) picks the best iterate and stops after
    `max_fail` epochs without a new best, as in the engine.

    **Arguments:**

    - `s`: the member's state (the engine's `TrainState`, `opt_state` its `Hyperparameters`).
    - `problem`: the data problem (`loss`, `gauss_newton` give E_D and its Gauss-Newton terms).
    - `data`, `val`: training and hold-out data of `problem`.
    - `n_residuals`: N, the number of training residuals.
    - `hp`: the engine's numeric settings (`jaxdrn._plan.Hyper`).

    **Returns:** the state after the epoch.
    """
    code = lambda item: int(item._value)
    x, k, (a, b, g) = s.x, s.epoch, s.opt_state
    e_d, jtj, jtr = problem.gauss_newton(x, data)
    p = x.shape[0]
    eye = jnp.eye(p, dtype=x.dtype)
    perf = b * e_d + a * (x @ x)
    half_grad = b * jtr + a * x
    vf = problem.loss(x, val)
    finite = jnp.isfinite(perf) & jnp.all(jnp.isfinite(half_grad))
    improved = finite & (vf < s.best_val)
    worse = ~(vf <= s.best_val)
    fail = jnp.where(improved, 0, jnp.where(worse, s.fail + 1, s.fail))
    gnorm = 2.0 * jnp.sqrt(half_grad @ half_grad)
    checks = [  # the engine's order (jaxdrn._engine)
        (~finite, StopReason.non_finite),
        (k >= hp.epochs, StopReason.epochs),
        (gnorm < hp.min_grad, StopReason.min_grad),
        (s.mu > hp.mu_max, StopReason.mu_max),
        (fail >= hp.max_fail, StopReason.validation),
    ]
    stop = jnp.asarray(code(StopReason.running), jnp.int32)
    for cond, reason in reversed(checks):
        stop = jnp.where(cond, code(reason), stop)
    done = stop != code(StopReason.running)

    def step(_):
        x_new, _, mu_new, ok = lm_step(
            lambda xx: b * problem.loss(xx, data) + a * (xx @ xx), x, perf, b * jtj + a * eye,
            half_grad, s.mu, mu_dec=hp.mu_dec, mu_inc=hp.mu_inc, mu_max=hp.mu_max,
        )  # fmt: skip
        e_w_new = x_new @ x_new
        e_d_new = problem.loss(x_new, data)
        # XLA:CPU runs independent operations at once, and jaxlib's batched Cholesky (LAPACK
        # potrf under vmap) splits its batch over the same intra-op thread pool and blocks
        # until its parts finish: with the step's and MacKay's factorisations independent, two
        # ran at once and waited for each other (seen: 3 of ~15 fits of 32 members hung, every
        # pool thread in CholeskyFactorizationKernel; jax 0.10.2, 2 cores). Tying MacKay's to
        # the step's result runs them one after the other: 0 * E_D is 0 for a finite E_D,
        # and a step with a non-finite E_D is not kept (`ok`).
        jtj_after = jtj + jnp.zeros((), jtj.dtype) * e_d_new
        na, nb, ng = mackay_update(jtj_after, e_d_new, e_w_new, n_residuals, a, b)
        keep = lambda new, old: jnp.where(ok, new, old)
        return x_new, mu_new, Hyperparameters(keep(na, a), keep(nb, b), keep(ng, g))

    x_new, mu_new, hyper = jax.lax.cond(done, lambda _: (x, s.mu, s.opt_state), step, None)
    return TrainState(
        x=x_new, opt_state=hyper, mu=mu_new,
        best_x=jnp.where(improved, x, s.best_x), best_val=jnp.where(improved, vf, s.best_val),
        best_epoch=jnp.where(improved, k, s.best_epoch), fail=fail,
        epoch=jnp.where(done, k, k + 1), done=done, stop=stop, loss=s.loss.at[k].set(e_d),
        val_loss=s.val_loss.at[k].set(vf), mu_hist=s.mu_hist.at[k].set(s.mu),
    )  # fmt: skip


@eqx.filter_jit
def _bayes_chunk(states, problem, data, val, n_residuals, hp, n):
    def one(s):
        def cond(carry):
            return (~carry[0].done) & (carry[1] < n)

        def body(carry):
            return bayes_epoch(carry[0], problem, data, val, n_residuals, hp), carry[1] + 1

        return jax.lax.while_loop(cond, body, (s, jnp.asarray(0, jnp.int32)))[0]

    return jax.vmap(one)(states)


def train_bayes(problem, xs, data, val, n_residuals, *, alpha, beta, optimiser, stopping,
                progress=False) -> TrainState:  # fmt: skip
    """Bayesian regularisation (trainbr) of K members at once: alpha and beta every epoch.

    **Arguments:**

    - `problem`: the data problem (an `AbstractProblem` giving E_D).
    - `xs`: initial flat parameters (K, P).
    - `data`, `val`: training and hold-out data, shared by the members.
    - `n_residuals`: N, the number of training residuals.
    - `alpha`, `beta`: initial hyperparameters (K,) (see `initial_hyper`).
    - `optimiser`: a `jaxdrn.LevenbergMarquardt` (its mu, factors and limit).
    - `stopping`: a `jaxdrn.Stopping` (epochs, min_grad, max_fail on the hold-out loss).
    - `progress`: as for the engine.

    **Returns:** the final engine `TrainState` (leading member axis): `best_x` by hold-out
    loss, `stop` codes, and `opt_state` the `Hyperparameters` alpha, beta and gamma of the last
    accepted step.
    """
    plan, hp, mu = make_plan(optimiser, stopping, True, xs.dtype)
    states = jax.vmap(lambda x, a, b: bayes_init(x, a, b, plan, mu))(xs, alpha, beta)
    n_res = jnp.asarray(n_residuals, xs.dtype)
    n_rec = lambda s: int(np.max(np.asarray(s.epoch) + np.asarray(s.done)))

    def summary(s, seconds):
        e = n_rec(s) - 1
        best = float(np.min(np.asarray(s.best_val)))
        live = int(np.sum(~np.asarray(s.done)))
        gam = np.asarray(s.opt_state.gamma)
        text = (
            f"trainbr epoch {e}/{stopping.epochs}  best {best:.6g}  gamma {gam.min():.1f}-"
            f"{gam.max():.1f}  running {live}/{xs.shape[0]}  {seconds:.2f}s"
        )
        return {"epoch": e, "best": best, "running": live, "time": seconds, "text": text}

    return drive(
        lambda s, n: _bayes_chunk(s, problem, data, val, n_res, hp, n), states,
        n_recorded=n_rec, chunk=20, times=[], progress=progress, summary=summary,
        epochs=int(stopping.epochs),
    )  # fmt: skip
