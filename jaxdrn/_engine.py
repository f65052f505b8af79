"""The training engine: one loop for any `AbstractProblem`, with validation stopping, checkpoints.

Everything that changes during training is one PyTree, `TrainState` (flat parameters, optimiser
state, mu, best parameters and their criterion, validation fail count, epoch, done flag, stop code,
history buffers). A jitted `run_chunk(state, problem, data, val, plan, hp, n)` advances it by up
to n epochs inside one `lax.while_loop`, stopping early once `done`; the host loop (`drive`) calls
it chunk by chunk and only there reports progress and writes checkpoints. Each loop iteration
evaluates the current point x_k (loss, derivatives, validation loss), records it at history index
k, checks the stopping rules in trainlm's order, and only then takes the step to x_{k+1}: so
history index k is "after k epochs" and index 0 the initial point. Ensembles (`jaxdrn._members`)
run the same chunk under `vmap` or `shard_map`.

What keys compilation is the `Plan` (optimiser kind and optax transformation, history length,
whether there is validation data) and the problem's static fields; every number of the option
objects reaches the program as an array (`Hyper`), so sweeping them does not recompile.
"""

import dataclasses
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from . import _io
from ._compile import quick_jit
from ._lm import lm_step
from ._loop import (
    check_progress,
    checkpoint_saver,
    data_check,
    drive,
    history_of,
    prepare_checkpoint,
)
from ._options import Checkpoint, Stopping
from ._plan import Hyper, Plan, make_plan, settings
from ._problem import AbstractProblem, check_problem
from ._stop import StopReason, stop_reason


class TrainState(eqx.Module):
    """The whole training state of one parameter vector; with a leading axis, of an ensemble."""

    x: jax.Array
    opt_state: Any
    mu: jax.Array
    best_x: jax.Array
    best_val: jax.Array
    best_epoch: jax.Array
    fail: jax.Array
    epoch: jax.Array
    done: jax.Array
    stop: jax.Array
    loss: jax.Array
    val_loss: jax.Array
    mu_hist: jax.Array


def init_state(x, plan: Plan, mu) -> TrainState:
    """The state before the first epoch (pure JAX, so it can be vmapped over members).

    **Arguments:**

    - `x`: the initial flat parameters (P,).
    - `plan`: the static settings.
    - `mu`: the initial Levenberg-Marquardt damping.

    **Returns:**

    A `TrainState`.
    """
    dt = x.dtype
    opt_state = () if plan.kind == "lm" else plan.first_order(1.0).init(x)
    nan = jnp.full((plan.length,), jnp.nan, dt)
    i32 = lambda v: jnp.asarray(v, jnp.int32)
    return TrainState(
        x=x, opt_state=opt_state, mu=jnp.asarray(mu, dt), best_x=x,
        best_val=jnp.asarray(jnp.inf, dt), best_epoch=i32(0), fail=i32(0), epoch=i32(0),
        done=jnp.asarray(False), stop=i32(0), loss=nan, val_loss=nan, mu_hist=nan,
    )  # fmt: skip


_code = lambda item: int(item._value)


def _epoch(
    state: TrainState, problem: AbstractProblem, data, val, plan: Plan, hp: Hyper, outputs=None
):
    """One epoch; with `outputs` (LM only: `problem.loss_and_outputs`' outputs at state.x) the
    Gauss-Newton pass reuses them, and the new point's outputs are returned beside the state."""
    x, k = state.x, state.epoch
    if plan.kind == "lm":
        if outputs is None:
            f, jtj, jtr = problem.gauss_newton(x, data)
        else:
            f, jtj, jtr = problem.gauss_newton_at(x, data, outputs)
        g = 2.0 * jtr
    else:
        f, g = problem.loss_and_grad(x, data)
        jtj = jtr = None
    vf = problem.loss(x, val) if plan.has_val else f
    finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(g))
    improved = finite & (vf < state.best_val)
    best_x = jnp.where(improved, x, state.best_x)
    best_val = jnp.where(improved, vf, state.best_val)
    best_epoch = jnp.where(improved, k, state.best_epoch)
    # trainlm: a new best resets the count, a worse validation loss (or a non-finite one) adds
    # one, an equal one leaves it.
    worse = ~(vf <= state.best_val)
    fail = jnp.where(improved, 0, jnp.where(worse, state.fail + 1, state.fail))
    fail = fail if plan.has_val else state.fail
    gnorm = jnp.sqrt(jnp.sum(g * g))
    # trainlm's order of checks, with a non-finite loss (gd/adam) first.
    checks = [
        (~finite, StopReason.non_finite),
        (k >= hp.epochs, StopReason.epochs),
        (f <= hp.goal, StopReason.goal),
        (gnorm < hp.min_grad, StopReason.min_grad),
    ]
    if plan.kind == "lm":
        checks.append((state.mu > hp.mu_max, StopReason.mu_max))
    if plan.has_val:
        checks.append((fail >= hp.max_fail, StopReason.validation))
    stop = jnp.asarray(_code(StopReason.running), jnp.int32)
    for cond, reason in reversed(checks):
        stop = jnp.where(cond, _code(reason), stop)
    done = stop != _code(StopReason.running)

    def step(_):
        updates, opt_state = plan.first_order(hp.learning_rate).update(g, state.opt_state, x)
        return optax.apply_updates(x, updates), opt_state, state.mu

    if plan.kind == "lm":
        # no lax.cond around the trials: `skip=done` takes none once training has stopped
        # (x and mu unchanged, as the cond gave), and under vmap the trial losses keep their
        # batching rule (an ensemble's members roll out in lanes; see lm_step)
        lm = dict(mu_dec=hp.mu_dec, mu_inc=hp.mu_inc, mu_max=hp.mu_max, skip=done)
        opt_state, out_new = state.opt_state, outputs
        if outputs is None:
            loss_fn = lambda xx: problem.loss(xx, data)
            x_new, _, mu_new, _ = lm_step(loss_fn, x, f, jtj, jtr, state.mu, **lm)
        else:
            loss_fn = lambda xx: problem.loss_and_outputs(xx, data)
            x_new, _, mu_new, _, out_new = lm_step(
                loss_fn, x, f, jtj, jtr, state.mu, outputs=outputs, **lm
            )
    else:
        x_new, opt_state, mu_new = jax.lax.cond(
            done, lambda _: (x, state.opt_state, state.mu), step, None
        )
        out_new = outputs
    new = TrainState(
        x=x_new, opt_state=opt_state, mu=mu_new, best_x=best_x, best_val=best_val,
        best_epoch=best_epoch, fail=fail, epoch=jnp.where(done, k, k + 1), done=done, stop=stop,
        loss=state.loss.at[k].set(f),
        val_loss=state.val_loss.at[k].set(vf) if plan.has_val else state.val_loss,
        mu_hist=state.mu_hist.at[k].set(state.mu),
    )  # fmt: skip
    return new if outputs is None else (new, out_new)


def run_chunk(
    state: TrainState, problem: AbstractProblem, data, val, plan: Plan, hp: Hyper, n,
    reuse: bool = False,
):  # fmt: skip
    """Advance training by up to `n` epochs in one `lax.while_loop`, stopping early when done.

    **Arguments:**

    - `state`: the training state (unbatched; `vmap` for ensembles).
    - `problem`: the problem (loss and derivatives over the flat parameters).
    - `data`, `val`: the training and validation data (`val` None without validation).
    - `plan`: the static settings.
    - `hp`: the numeric settings as arrays.
    - `n`: number of epochs (a traced integer, so changing it does not recompile).
    - `reuse`: Levenberg-Marquardt only: carry the problem's rollout outputs
        (`loss_and_outputs`) through the loop, so each Gauss-Newton pass starts from the accepted
        trial point's outputs instead of rolling the network out again (one rollout per chunk
        instead of one per epoch; the same numbers). Off for ensembles, where the carry would be
        members x record long and whose Gauss-Newton pass does not use it.

    **Returns:**

    The advanced state.
    """
    zero = jnp.asarray(0, jnp.int32)
    if reuse and plan.kind == "lm":
        # A loop carry, not a TrainState field: checkpoints keep their format, and a resumed or
        # next chunk recomputes the outputs from x (one rollout, as the first pass did before).
        def body_out(carry):
            s, i, out = carry
            s, out = _epoch(s, problem, data, val, plan, hp, out)
            return s, i + 1, out

        init = (state, zero, problem.loss_and_outputs(state.x, data)[1])
        cond_out = lambda carry: (~carry[0].done) & (carry[1] < n)
        return jax.lax.while_loop(cond_out, body_out, init)[0]

    def cond(carry):
        s, i = carry
        return (~s.done) & (i < n)

    def body(carry):
        s, i = carry
        return _epoch(s, problem, data, val, plan, hp), i + 1

    return jax.lax.while_loop(cond, body, (state, zero))[0]


# Counted, so tests can check that changing numbers does not recompile (eqx.debug.get_num_traces).
traced_chunk = eqx.debug.assert_max_traces(run_chunk, max_traces=None)
# compiled with XLA:CPU's faster-compiling emitters: most of a first `fit` call (jaxdrn._compile)
_run_chunk = quick_jit(traced_chunk)
_init_state = quick_jit(init_state)


@dataclasses.dataclass
class TrainOutcome:
    """What `train` returns (front-ends such as `fit` turn it into their result class).

    **Attributes:**

    - `x_best`: the best parameters (by validation loss when validation data was given, else by
        training loss).
    - `x_final`: the last iterate.
    - `history`: dict of per-epoch lists, index k = after k epochs: "loss", "val_loss" (with
        validation), "mu" (Levenberg-Marquardt), "time" (cumulative wall seconds, measured per
        chunk and spread evenly over its epochs).
    - `stop_reason`: a `StopReason` entry (its `str` is the short reason, e.g. "epochs").
    - `epochs`: the number of parameter updates done.
    - `best_epoch`: the epoch of `x_best`.
    - `state`: the final `TrainState`.
    """

    x_best: jax.Array
    x_final: jax.Array
    history: dict
    stop_reason: str
    epochs: int
    best_epoch: int
    state: TrainState = dataclasses.field(repr=False, default=None)


def _summary(plan: Plan, epochs: int):
    def summary(s, seconds):
        k = int(s.epoch) - 1 + int(bool(s.done))
        out = {"epoch": k, "epochs": epochs, "loss": float(s.loss[k]), "time": seconds}
        text = f"epoch {k}/{epochs}  loss {out['loss']:.6g}"
        if plan.has_val:
            out["val_loss"] = float(s.val_loss[k])
            text += f"  val {out['val_loss']:.6g}"
        if plan.kind == "lm":
            out["mu"] = float(s.mu_hist[k])
            text += f"  mu {out['mu']:.1e}"
        out["text"] = text + f"  {seconds:.2f}s"
        return out

    return summary


def train(
    problem: AbstractProblem,
    x0,
    data,
    *,
    optimiser,
    stopping: Stopping,
    validation=None,
    checkpoint: Checkpoint | None = None,
    progress: bool | Callable = False,
    chunk: int | None = None,
) -> TrainOutcome:
    """Train the flat parameters `x0` of `problem` on `data`.

    **Arguments:**

    - `problem`: an `AbstractProblem`.
    - `x0`: the initial flat parameters, shape (P,).
    - `data`: the training data PyTree (passed to the problem's methods unchanged).
    - `optimiser`: a `LevenbergMarquardt` or any `optax.GradientTransformation`.
    - `stopping`: a `Stopping`.
    - `validation`: validation data PyTree (same kind as `data`) or None.
    - `checkpoint`: a `Checkpoint` or None.
    - `progress`: False, True (print a line to stderr per chunk) or a callable receiving each
        chunk's summary dict ("epoch", "epochs", "loss", "val_loss", "mu", "time", "text").
    - `chunk`: epochs per compiled call (default the checkpoint interval, else 20).

    **Returns:**

    A `TrainOutcome`.
    """
    check_problem(problem)
    check_progress(progress)
    path, every, resume, chunk = prepare_checkpoint(checkpoint, chunk)
    has_val = validation is not None
    plan, hp, mu = make_plan(optimiser, stopping, has_val, x0.dtype)
    state = _init_state(x0, plan, mu)
    opts = settings(optimiser, stopping, has_val)
    times: list = []
    fp, same_data = data_check(checkpoint, data, validation)
    if resume is not None:
        state, times = _io.read_checkpoint(
            resume, state, opts, problem.fingerprint(), data=fp, check_data=same_data
        )
    state = drive(
        lambda s, n: _run_chunk(s, problem, data, validation, plan, hp, n, reuse=True), state,
        n_recorded=lambda s: int(s.epoch) + int(bool(s.done)), chunk=chunk, times=times,
        progress=progress, summary=_summary(plan, int(stopping.epochs)),
        save=checkpoint_saver(path, problem, opts, data=fp), every=every,
        epochs=int(stopping.epochs),
    )  # fmt: skip
    return TrainOutcome(
        x_best=state.best_x, x_final=state.x, history=history_of(state, plan, times),
        stop_reason=stop_reason(state.stop), epochs=int(state.epoch),
        best_epoch=int(state.best_epoch), state=state,
    )  # fmt: skip
