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
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _io
from ._lm import check_lm_settings, lm_step
from ._options import (
    Checkpoint,
    FirstOrderShorthand,
    LevenbergMarquardt,
    Stopping,
    check_count,
    check_optimiser,
    check_option,
)
from ._problem import AbstractProblem, check_problem
from ._stop import StopReason, stop_reason


def history_length(epochs: int) -> int:
    """Length of the history buffers: epochs + 1 rounded up to a power of two (>= 16), so that
    runs with different `epochs` mostly share one compiled program. At most `HISTORY_START` to
    begin with: `drive` grows the buffers (doubling) as the epochs actually run, so a huge
    `epochs` with an early stop never allocates its whole history."""
    return max(16, 1 << min(int(epochs), HISTORY_START - 1).bit_length())


HISTORY_START = 2**16


def grow_history(state, need: int):
    """`state` with history buffers (last axis) of at least `need` entries (NaN-padded)."""
    length = state.loss.shape[-1]
    if need <= length:
        return state
    new = max(16, 1 << (int(need) - 1).bit_length())
    pad = lambda a: jnp.concatenate(
        [a, jnp.full(a.shape[:-1] + (new - length,), jnp.nan, a.dtype)], -1
    )
    return eqx.tree_at(
        lambda s: (s.loss, s.val_loss, s.mu_hist), state,
        (pad(state.loss), pad(state.val_loss), pad(state.mu_hist)),
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Plan:
    """The static part of the settings (it keys compilation).

    **Attributes:**

    - `kind`: `"lm"`, `"shorthand"` (optax.adam/sgd with a traced rate) or `"optax"`.
    - `transform`: the optax transformation (`"optax"`), its factory (`"shorthand"`) or None.
    - `length`: the history buffers' length (see `history_length`).
    - `has_val`: whether validation data is given.
    """

    kind: str
    transform: Any
    length: int
    has_val: bool

    def first_order(self, learning_rate) -> optax.GradientTransformation:
        """The optax transformation, with `learning_rate` for the shorthand kind."""
        return self.transform if self.kind == "optax" else self.transform(learning_rate)


class Hyper(NamedTuple):
    """The numeric settings as arrays (traced by the compiled loop; see `Plan`)."""

    learning_rate: jax.Array
    goal: jax.Array
    min_grad: jax.Array
    mu_dec: jax.Array
    mu_inc: jax.Array
    mu_max: jax.Array
    max_fail: jax.Array
    epochs: jax.Array


def make_plan(optimiser, stopping: Stopping, has_val: bool, dtype) -> tuple[Plan, Hyper, Any]:
    """Split the option objects into the static `Plan`, the `Hyper` arrays and the initial mu.

    **Arguments:**

    - `optimiser`: a `LevenbergMarquardt`, a `FirstOrderShorthand` or an optax transformation.
    - `stopping`: the `Stopping` rules.
    - `has_val`: whether validation data is given.
    - `dtype`: the parameters' dtype.

    **Returns:**

    (plan, hyper, mu as an array of `dtype`).
    """
    check_optimiser(optimiser)
    check_option("stopping", stopping, Stopping)
    lm = optimiser if isinstance(optimiser, LevenbergMarquardt) else LevenbergMarquardt()
    lr = 1.0
    if isinstance(optimiser, LevenbergMarquardt):
        kind, transform = "lm", None
        check_lm_settings(
            mu=lm.mu, mu_dec=lm.mu_dec, mu_inc=lm.mu_inc, mu_max=lm.mu_max, dtype=dtype
        )
    elif isinstance(optimiser, FirstOrderShorthand):
        kind, lr = "shorthand", optimiser.learning_rate
        transform = optax.adam if optimiser.method == "adam" else optax.sgd
    else:
        kind, transform = "optax", optimiser
    # NumPy scalars: traced by the jitted runner like JAX arrays, but free to create.
    f = lambda v: np.asarray(v, np.dtype(dtype))
    hyper = Hyper(
        f(lr), f(stopping.goal), f(stopping.min_grad), f(lm.mu_dec), f(lm.mu_inc), f(lm.mu_max),
        np.asarray(stopping.max_fail, np.int32), np.asarray(stopping.epochs, np.int32),
    )  # fmt: skip
    return Plan(kind, transform, history_length(stopping.epochs), has_val), hyper, f(lm.mu)


def settings(optimiser, stopping: Stopping, has_val: bool) -> dict:
    """The settings as JSON-able values, stored in checkpoints and compared on resume (an optax
    transformation's own numbers cannot be read back, so only its kind is compared)."""
    if isinstance(optimiser, LevenbergMarquardt):
        opt = {"lm": [float(optimiser.mu_dec), float(optimiser.mu_inc), float(optimiser.mu_max)]}
    elif isinstance(optimiser, FirstOrderShorthand):
        opt = {optimiser.method: float(optimiser.learning_rate)}
    else:
        opt = {"optax": "GradientTransformation"}
    return {
        "optimiser": opt, "epochs": int(stopping.epochs), "goal": float(stopping.goal),
        "min_grad": float(stopping.min_grad), "max_fail": int(stopping.max_fail),
        "has_val": bool(has_val),
    }  # fmt: skip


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


def _epoch(state: TrainState, problem: AbstractProblem, data, val, plan: Plan, hp: Hyper):
    x, k = state.x, state.epoch
    if plan.kind == "lm":
        f, jtj, jtr = problem.gauss_newton(x, data)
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
        if plan.kind == "lm":
            x_new, _, mu_new, _ = lm_step(
                lambda xx: problem.loss(xx, data), x, f, jtj, jtr, state.mu,
                mu_dec=hp.mu_dec, mu_inc=hp.mu_inc, mu_max=hp.mu_max,
            )  # fmt: skip
            return x_new, state.opt_state, mu_new
        updates, opt_state = plan.first_order(hp.learning_rate).update(g, state.opt_state, x)
        return optax.apply_updates(x, updates), opt_state, state.mu

    x_new, opt_state, mu_new = jax.lax.cond(
        done, lambda _: (x, state.opt_state, state.mu), step, None
    )
    return TrainState(
        x=x_new, opt_state=opt_state, mu=mu_new, best_x=best_x, best_val=best_val,
        best_epoch=best_epoch, fail=fail, epoch=jnp.where(done, k, k + 1), done=done, stop=stop,
        loss=state.loss.at[k].set(f),
        val_loss=state.val_loss.at[k].set(vf) if plan.has_val else state.val_loss,
        mu_hist=state.mu_hist.at[k].set(state.mu),
    )  # fmt: skip


def run_chunk(state: TrainState, problem: AbstractProblem, data, val, plan: Plan, hp: Hyper, n):
    """Advance training by up to `n` epochs in one `lax.while_loop`, stopping early when done.

    **Arguments:**

    - `state`: the training state (unbatched; `vmap` for ensembles).
    - `problem`: the problem (loss and derivatives over the flat parameters).
    - `data`, `val`: the training and validation data (`val` None without validation).
    - `plan`: the static settings.
    - `hp`: the numeric settings as arrays.
    - `n`: number of epochs (a traced integer, so changing it does not recompile).

    **Returns:**

    The advanced state.
    """

    def cond(carry):
        s, i = carry
        return (~s.done) & (i < n)

    def body(carry):
        s, i = carry
        return _epoch(s, problem, data, val, plan, hp), i + 1

    return jax.lax.while_loop(cond, body, (state, jnp.asarray(0, jnp.int32)))[0]


# Counted, so tests can check that changing numbers does not recompile (eqx.debug.get_num_traces).
traced_chunk = eqx.debug.assert_max_traces(run_chunk, max_traces=None)
_run_chunk = eqx.filter_jit(traced_chunk)
_init_state = eqx.filter_jit(init_state)


def spread_times(times: list, n_recorded: int, t_start: float, t_now: float) -> None:
    """Append cumulative wall times for the epochs recorded since the last chunk."""
    new = n_recorded - len(times)
    for i in range(new):
        times.append(t_start + (t_now - t_start) * (i + 1) / new)


def drive(
    run, state, *, n_recorded, chunk, times, progress, summary, save=None, every=None, epochs=None
):
    """The host loop: run chunks until done, reporting progress and writing checkpoints between.

    **Arguments:**

    - `run`: state, n -> state (the compiled chunk runner with problem and data bound).
    - `state`: the starting state.
    - `n_recorded`: state -> number of history entries recorded (max over members).
    - `chunk`: epochs per compiled call.
    - `times`: list of cumulative times, extended in place.
    - `progress`: False, True (print each chunk's summary line to stderr) or a callable receiving
        each chunk's summary dict.
    - `summary`: (state, seconds) -> summary dict with a "text" entry.
    - `save`: optional callable(state, times) writing a checkpoint, every `every` epochs and at
        the end. A failed write (full disk, permissions) warns and training goes on, so the
        result is never lost to it.
    - `epochs`: the epoch limit (sizes the history buffers; see `grow_history`).

    **Returns:**

    The final state.
    """
    t0 = time.perf_counter() - (times[-1] if times else 0.0)
    last_saved = n_recorded(state)
    n = jnp.asarray(chunk, jnp.int32)
    while not np.all(np.asarray(state.done)):
        t_start = times[-1] if times else 0.0
        reach = int(np.max(np.asarray(state.epoch))) + chunk
        state = grow_history(state, (reach if epochs is None else min(reach, epochs)) + 1)
        state = run(state, n)
        jax.block_until_ready(state)
        spread_times(times, n_recorded(state), t_start, time.perf_counter() - t0)
        if progress is True:
            print(summary(state, times[-1])["text"], file=sys.stderr, flush=True)
        elif progress:
            progress(summary(state, times[-1]))
        if save is not None:
            rec = n_recorded(state)
            if rec - last_saved >= every or np.all(np.asarray(state.done)):
                try:
                    save(state, times)
                except OSError as err:  # the trained state matters more than this file
                    warnings.warn(
                        f"`checkpoint`: writing the checkpoint failed ({err}); training goes on "
                        "and its result is returned, but the checkpoint is not up to date.",
                        stacklevel=3,
                    )
                last_saved = rec
    return state


def check_progress(progress) -> None:
    """Raise TypeError unless `progress` is a bool or a callable."""
    if not isinstance(progress, bool) and not callable(progress):
        raise TypeError(f"`progress` must be True, False or a callable; got {progress!r}.")


def prepare_checkpoint(checkpoint: Checkpoint | None, chunk):
    """Check the checkpoint option and the chunk size; fail now, not after the first chunk.

    **Returns:**

    (path to write or None, epochs between checkpoints, resume path or None, epochs per chunk).
    """

    check_option("checkpoint", checkpoint, Checkpoint)
    path = None if checkpoint is None else checkpoint.path
    if path is not None:  # fail now, not after the first chunk of training
        _io.check_writable(path, name="checkpoint")
    chunk = check_count("chunk", chunk) if chunk is not None else None
    every = 10 if checkpoint is None else checkpoint.every
    resume = None if checkpoint is None else checkpoint.resume_path()
    return path, every, resume, chunk or (every if path is not None else 20)


def history_of(state: TrainState, plan: Plan, times: list) -> dict:
    """Per-epoch history lists from the state's buffers (host side, one member)."""
    n = int(state.epoch) + int(bool(state.done))
    hist = {"loss": np.asarray(state.loss)[:n].tolist(), "time": list(times[:n])}
    if plan.has_val:
        hist["val_loss"] = np.asarray(state.val_loss)[:n].tolist()
    if plan.kind == "lm":
        hist["mu"] = np.asarray(state.mu_hist)[:n].tolist()
    return hist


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


def checkpoint_saver(path, problem: AbstractProblem, opts: dict, full=lambda s: s, data=None):
    """A callable(state, times) writing `problem`'s checkpoint to `path` (None: no saving).

    `full` maps the state as it lies in the loop to the one written (e.g. unpadded members);
    `data` is the data fingerprint stored with it (see `data_check`).
    """
    if path is None:
        return None

    def save(state, times):
        state = full(state)
        best = state.best_x
        best = best if best.ndim == 1 else best[int(np.argmin(np.asarray(state.best_val)))]
        model = problem.checkpoint_model(best)
        _io.write_checkpoint(path, state, times, opts, problem.fingerprint(), model, data=data)

    return save


def data_check(checkpoint, data, validation) -> tuple[str | None, bool]:
    """(fingerprint of the training and validation data, whether a resume must match it).

    Computed only when a checkpoint is written or read: resuming on other data would mix two
    datasets in one history and compare their losses in the choice of the best model.
    """
    if checkpoint is None or (checkpoint.path is None and checkpoint.resume_path() is None):
        return None, False
    return _io.data_fingerprint(data, validation), bool(checkpoint.check_data)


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
        lambda s, n: _run_chunk(s, problem, data, validation, plan, hp, n), state,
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
