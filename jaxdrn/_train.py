"""Training a DRN: `fit` with Levenberg-Marquardt, gradient descent or Adam, validation stopping.

Architecture (shared with `fit_ensemble` and checkpointing): everything that changes during
training is one PyTree, `TrainState` (flat parameters, optimiser state, mu, best parameters and
their criterion, validation fail count, epoch, done flag, stop code, history buffers). A jitted
`run_chunk(state, ..., n)` advances it by up to n epochs inside one `lax.while_loop`, stopping early
once `done`; the host loop calls it chunk by chunk and only there prints progress and writes
checkpoints. Each loop iteration evaluates the current point x_k (loss, derivatives, validation
loss), records it at history index k, checks the stopping rules in trainlm's order, and only then
takes the step to x_{k+1}: so history index k is "after k epochs" and index 0 the initial network.
"""

import dataclasses
import os
import sys
import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from ._bptt import total_sse
from ._drn import DRN
from ._grad import GRADIENT_METHODS, SENSITIVITY, flat_loss_and_grad
from ._lm import lm_step
from ._loss import as_dataset, check_data
from ._rtrl import gauss_newton
from ._validate import check_choice, check_positive, check_positive_int

METHODS = ("lm", "adam", "gd")
STOP_REASONS = ("running", "epochs", "goal", "min_grad", "mu_max", "validation", "non-finite loss")


@dataclasses.dataclass(frozen=True)
class Options:
    """Training settings. Only `method`, `gradient`, `epochs` and `has_val` shape the compiled
    program; the numbers reach it as arrays (`hyper`), so sweeping them does not recompile.
    """

    method: str = "lm"
    gradient: str = "rtrl"
    epochs: int = 100
    learning_rate: float = 1e-3
    goal: float = 0.0
    min_grad: float = 1e-7
    mu_dec: float = 0.1
    mu_inc: float = 10.0
    mu_max: float = 1e10
    max_fail: int = 6
    has_val: bool = False


class Hyper(NamedTuple):
    """The numeric settings as traced scalars (see `Options`)."""

    learning_rate: jax.Array
    goal: jax.Array
    min_grad: jax.Array
    mu_dec: jax.Array
    mu_inc: jax.Array
    mu_max: jax.Array
    max_fail: jax.Array
    epochs: jax.Array

    @classmethod
    def of(cls, opts: "Options", dtype) -> "Hyper":
        """Hyperparameters of `opts` as arrays of `dtype` (max_fail, epochs as int32)."""
        # NumPy scalars: traced by the jitted runner like JAX arrays, but free to create.
        f = lambda v: np.asarray(v, np.dtype(dtype))
        return cls(
            f(opts.learning_rate), f(opts.goal), f(opts.min_grad), f(opts.mu_dec),
            f(opts.mu_inc), f(opts.mu_max), np.asarray(opts.max_fail, np.int32),
            np.asarray(opts.epochs, np.int32),
        )  # fmt: skip


def history_length(epochs: int) -> int:
    """Length of the history buffers: epochs + 1 rounded up to a power of two (>= 16), so that
    runs with different `epochs` mostly share one compiled program."""
    return max(16, 1 << (int(epochs)).bit_length())


def _static(opts: "Options") -> "Options":
    # The part of the settings that keys compilation (numbers reset to their defaults; epochs
    # only through the bucketed history length).
    # epochs = length - 1, so that history_length(_static(o).epochs) == history_length(o.epochs)
    length = history_length(opts.epochs)
    return Options(opts.method, opts.gradient, length - 1, has_val=opts.has_val)


class TrainState(eqx.Module):
    """The whole training state of one network; with a leading axis, of an ensemble."""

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


def _optimizer(opts: Options, learning_rate):
    if opts.method == "adam":
        return optax.adam(learning_rate)
    return optax.sgd(learning_rate)


def init_state(model: DRN, opts: Options, mu: float) -> TrainState:
    """The state before the first epoch (pure JAX, so it can be vmapped over models).

    **Arguments:**
    - `model`: the initial network.
    - `opts`: training settings.
    - `mu`: initial Levenberg-Marquardt damping.

    **Returns:** a `TrainState`.
    """
    x = ravel_pytree(model)[0]
    dt = x.dtype
    opt_state = () if opts.method == "lm" else _optimizer(opts, 1.0).init(x)
    nan = jnp.full((history_length(opts.epochs),), jnp.nan, dt)
    i32 = lambda v: jnp.asarray(v, jnp.int32)
    return TrainState(
        x=x,
        opt_state=opt_state,
        mu=jnp.asarray(mu, dt),
        best_x=x,
        best_val=jnp.asarray(jnp.inf, dt),
        best_epoch=i32(0),
        fail=i32(0),
        epoch=i32(0),
        done=jnp.asarray(False),
        stop=i32(0),
        loss=nan,
        val_loss=nan,
        mu_hist=nan,
    )


def _epoch(state: TrainState, template: DRN, data, val, opts: Options, hp: Hyper):
    unravel = ravel_pytree(template)[1]
    x, k = state.x, state.epoch
    model = unravel(x)
    if opts.method == "lm":
        f, jtj, jtr = gauss_newton(model, data, sensitivity=SENSITIVITY[opts.gradient])
        g = 2.0 * jtr
    else:
        f, g = flat_loss_and_grad(model, data, opts.gradient)
        jtj = jtr = None
    vf = total_sse(model, val) if opts.has_val else f
    finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(g))
    improved = finite & (vf < state.best_val)
    best_x = jnp.where(improved, x, state.best_x)
    best_val = jnp.where(improved, vf, state.best_val)
    best_epoch = jnp.where(improved, k, state.best_epoch)
    # trainlm: a new best resets the count, a worse validation loss (or a non-finite one) adds
    # one, an equal one leaves it.
    worse = ~(vf <= state.best_val)
    fail = jnp.where(improved, 0, jnp.where(worse, state.fail + 1, state.fail))
    fail = fail if opts.has_val else state.fail
    gnorm = jnp.sqrt(jnp.sum(g * g))
    # trainlm's order of checks, with a non-finite loss (gd/adam) first.
    checks = [
        (~finite, 6),
        (k >= hp.epochs, 1),
        (f <= hp.goal, 2),
        (gnorm < hp.min_grad, 3),
    ]
    if opts.method == "lm":
        checks.append((state.mu > hp.mu_max, 4))
    if opts.has_val:
        checks.append((fail >= hp.max_fail, 5))
    stop = jnp.asarray(0, jnp.int32)
    for cond, code in reversed(checks):
        stop = jnp.where(cond, code, stop)
    done = stop != 0

    def step(_):
        if opts.method == "lm":
            loss_fn = lambda xx: total_sse(unravel(xx), data)
            x_new, _, mu_new, _ = lm_step(
                loss_fn, x, f, jtj, jtr, state.mu,
                mu_dec=hp.mu_dec, mu_inc=hp.mu_inc, mu_max=hp.mu_max,
            )  # fmt: skip
            return x_new, state.opt_state, mu_new
        updates, opt_state = _optimizer(opts, hp.learning_rate).update(g, state.opt_state, x)
        return optax.apply_updates(x, updates), opt_state, state.mu

    x_new, opt_state, mu_new = jax.lax.cond(
        done, lambda _: (x, state.opt_state, state.mu), step, None
    )
    return TrainState(
        x=x_new,
        opt_state=opt_state,
        mu=mu_new,
        best_x=best_x,
        best_val=best_val,
        best_epoch=best_epoch,
        fail=fail,
        epoch=jnp.where(done, k, k + 1),
        done=done,
        stop=stop,
        loss=state.loss.at[k].set(f),
        val_loss=state.val_loss.at[k].set(vf) if opts.has_val else state.val_loss,
        mu_hist=state.mu_hist.at[k].set(state.mu),
    )


def run_chunk(state: TrainState, template: DRN, data, val, opts: Options, hp: Hyper, n):
    """Advance training by up to `n` epochs in one `lax.while_loop`, stopping early when done.

    **Arguments:**
    - `state`: the training state (unbatched; `vmap` for ensembles).
    - `template`: a network of the trained configuration (gives the parameter layout).
    - `data`, `val`: stacked training and validation `SeqData` (`val` None without validation).
    - `opts`: static settings (only method, gradient, epochs, has_val are used).
    - `hp`: the numeric settings as arrays.
    - `n`: number of epochs (a traced integer, so changing it does not recompile).

    **Returns:** the advanced state.
    """

    def cond(carry):
        s, i = carry
        return (~s.done) & (i < n)

    def body(carry):
        s, i = carry
        return _epoch(s, template, data, val, opts, hp), i + 1

    return jax.lax.while_loop(cond, body, (state, jnp.asarray(0, jnp.int32)))[0]


_run_chunk = eqx.filter_jit(run_chunk)


@dataclasses.dataclass
class FitResult:
    """Outcome of `fit`.

    Attributes: `model` (best by validation loss when validation was given, else by training
    loss), `final_model` (the last iterate), `history` (dict of per-epoch lists, index k = after k
    epochs: "loss" F on the training data, "val_loss" when validation was given, "mu" for LM, "time"
    cumulative wall seconds, measured per chunk and spread evenly over its epochs), `stop_reason`
    (one of "epochs", "goal", "min_grad", "mu_max", "validation", "non-finite loss"), `epochs`
    (number of parameter updates done), `best_epoch`.
    """

    model: DRN
    final_model: DRN
    history: dict
    stop_reason: str
    epochs: int
    best_epoch: int


def make_options(
    method, gradient, epochs, learning_rate, mu, mu_dec, mu_inc, mu_max, min_grad, max_fail, goal,
    chunk, checkpoint, checkpoint_every,
):  # fmt: skip
    """Validate the `fit`/`fit_ensemble` options at the API boundary (errors name the argument).

    **Returns:** (Options without validation, checkpoint interval, epochs per chunk).
    """
    check_choice("method", method, METHODS)
    check_choice("gradient", gradient, GRADIENT_METHODS)
    check_positive_int("epochs", epochs)
    check_positive_int("max_fail", max_fail)
    for name, v in (("learning_rate", learning_rate), ("mu", mu), ("mu_dec", mu_dec),
                    ("mu_inc", mu_inc), ("mu_max", mu_max)):  # fmt: skip
        check_positive(name, v)
    check_positive("goal", goal, allow_zero=True)
    check_positive("min_grad", min_grad, allow_zero=True)
    every = check_positive_int("checkpoint_every", checkpoint_every)
    if checkpoint is not None:  # fail now, not after the first chunk of epochs
        folder = os.path.dirname(os.path.abspath(os.fspath(checkpoint)))
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"`checkpoint`: folder {folder!r} does not exist.")
    chunk = check_positive_int("chunk", chunk) if chunk is not None else None
    opts = Options(
        method, gradient, int(epochs), float(learning_rate), float(goal), float(min_grad),
        float(mu_dec), float(mu_inc), float(mu_max), int(max_fail),
    )  # fmt: skip
    return opts, every, chunk or (every if checkpoint else 20)


# Host-side helpers compiled once per configuration: a `fit` call then costs a few dispatches
# beyond its epochs, instead of dozens of small eager operations.
_as_dataset = eqx.filter_jit(as_dataset)
_init_state = eqx.filter_jit(init_state)
_unravel = eqx.filter_jit(lambda template, *xs: tuple(ravel_pytree(template)[1](x) for x in xs))


def prepare_data(model, u, y, validation):
    """Check and stack training and validation data (see `jaxdrn._loss.as_dataset`)."""
    check_data(u, y)
    data = _as_dataset(model, u, y)
    val = None
    if validation is not None:
        if not isinstance(validation, (tuple, list)) or len(validation) != 2:
            raise TypeError("`validation` must be a pair (u_val, y_val).")
        check_data(*validation, name="validation")
        val = _as_dataset(model, *validation, name="validation")
    return data, val


def history_of(state: TrainState, opts: Options, times: list) -> dict:
    """Per-epoch history lists from the state's buffers (host side, one member)."""
    n = int(state.epoch) + int(bool(state.done))
    hist = {"loss": np.asarray(state.loss)[:n].tolist(), "time": list(times[:n])}
    if opts.has_val:
        hist["val_loss"] = np.asarray(state.val_loss)[:n].tolist()
    if opts.method == "lm":
        hist["mu"] = np.asarray(state.mu_hist)[:n].tolist()
    return hist


def spread_times(times: list, n_recorded: int, t_start: float, t_now: float) -> None:
    """Append cumulative wall times for the epochs recorded since the last chunk."""
    new = n_recorded - len(times)
    for i in range(new):
        times.append(t_start + (t_now - t_start) * (i + 1) / new)


def drive(run, state, *, n_recorded, chunk, times, progress, describe, save=None, every=None):
    """The host loop: run chunks until done, with progress lines and checkpoints between chunks.

    **Arguments:**
    - `run`: state, n -> state (the compiled chunk runner with data bound).
    - `state`: the starting state.
    - `n_recorded`: state -> number of history entries recorded (max over members).
    - `chunk`: epochs per compiled call.
    - `times`: list of cumulative times, extended in place.
    - `progress`: print a line after each chunk when true.
    - `describe`: state -> progress text.
    - `save`: optional callable(state) writing a checkpoint, every `every` epochs and at the end.

    **Returns:** the final state.
    """
    t0 = time.perf_counter() - (times[-1] if times else 0.0)
    last_saved = n_recorded(state)
    n = jnp.asarray(chunk, jnp.int32)
    while not np.all(np.asarray(state.done)):
        t_start = times[-1] if times else 0.0
        state = run(state, n)
        jax.block_until_ready(state)
        spread_times(times, n_recorded(state), t_start, time.perf_counter() - t0)
        if progress:
            print(describe(state) + f"  {times[-1]:.2f}s", file=sys.stderr, flush=True)
        if save is not None:
            rec = n_recorded(state)
            if rec - last_saved >= every or np.all(np.asarray(state.done)):
                save(state, times)
                last_saved = rec
    return state


def fit(
    model: DRN,
    u,
    y,
    *,
    method: str = "lm",
    gradient: str = "rtrl",
    epochs: int = 100,
    validation=None,
    learning_rate: float = 1e-3,
    mu: float = 1e-3,
    mu_dec: float = 0.1,
    mu_inc: float = 10.0,
    mu_max: float = 1e10,
    min_grad: float = 1e-7,
    max_fail: int = 6,
    goal: float = 0.0,
    chunk: int | None = None,
    progress: bool = False,
    checkpoint=None,
    checkpoint_every: int = 10,
    resume=None,
) -> FitResult:
    """Train a DRN in closed loop (parallel) on one or several sequences.

    **Arguments:**
    - `model`: the initial network (its key fixes the run: same model, data and options give
      bit-identical results on the same machine).
    - `u`, `y`: inputs and targets; one array each, or lists/tuples of arrays for several
      experiments (each rolled out from zero initial conditions; F sums over them).
    - `method`: `"lm"` (Levenberg-Marquardt on exact RTRL Jacobians, MATLAB trainlm semantics),
      `"gd"` (plain gradient descent, as the paper) or `"adam"`.
    - `gradient`: how derivatives are computed: `"rtrl"`, `"vjp"` or `"jvp"` (RTRL variants, see
      `loss_and_grad`) or `"bptt"` (LM always uses RTRL Jacobians; `"vjp"`/`"jvp"` select how).
    - `epochs`: maximum number of epochs (parameter updates).
    - `validation`: optional `(u_val, y_val)` (arrays or lists); then training stops after
      `max_fail` epochs without a new best validation loss and the best network is returned.
    - `learning_rate`: step size for gd/adam.
    - `mu`, `mu_dec`, `mu_inc`, `mu_max`: LM damping start, factors and limit (trainlm defaults).
    - `min_grad`: stop when the gradient norm of F falls below this.
    - `max_fail`: validation failures allowed (trainlm: 6).
    - `goal`: stop when F <= goal.
    - `chunk`: epochs per compiled call (default `checkpoint_every` with checkpoints, else 20).
    - `progress`: print a progress line to stderr after each chunk.
    - `checkpoint`: path; the training state and best model are written there atomically every
      `checkpoint_every` epochs and at the end.
    - `checkpoint_every`: epochs between checkpoints.
    - `resume`: path of a checkpoint written by a run with the same model configuration, data and
      options; training continues from it and reaches the same result as an uninterrupted run.

    **Returns:** a `FitResult`.
    """
    from ._io import read_checkpoint, write_checkpoint

    if not isinstance(model, DRN):
        raise TypeError(f"`model` must be a jaxdrn.DRN; got {type(model).__name__}.")
    if model.w1.ndim != 2:
        raise TypeError("`model` is a batched DRN; train several networks with fit_ensemble.")
    opts, every, chunk = make_options(
        method, gradient, epochs, learning_rate, mu, mu_dec, mu_inc, mu_max, min_grad, max_fail,
        goal, chunk, checkpoint, checkpoint_every,
    )  # fmt: skip
    data, val = prepare_data(model, u, y, validation)
    opts = dataclasses.replace(opts, has_val=val is not None)
    state = _init_state(model, _static(opts), np.asarray(mu, np.dtype(model.w1.dtype)))
    times: list = []
    if resume is not None:
        state, times = read_checkpoint(resume, state, opts, model)
    hp = Hyper.of(opts, state.x.dtype)
    run = lambda s, n: _run_chunk(s, model, data, val, _static(opts), hp, n)

    def describe(s):
        k = int(s.epoch) - 1 + int(bool(s.done))
        text = f"epoch {k}/{opts.epochs}  loss {float(s.loss[k]):.6g}"
        if opts.has_val:
            text += f"  val {float(s.val_loss[k]):.6g}"
        if opts.method == "lm":
            text += f"  mu {float(s.mu_hist[k]):.1e}"
        return text

    save = None
    if checkpoint is not None:
        save = lambda s, t: write_checkpoint(checkpoint, s, t, opts, model)
    state = drive(
        run, state, n_recorded=lambda s: int(s.epoch) + int(bool(s.done)), chunk=chunk,
        times=times, progress=progress, describe=describe, save=save, every=every,
    )  # fmt: skip
    best, final = _unravel(model, state.best_x, state.x)
    return FitResult(
        model=best,
        final_model=final,
        history=history_of(state, opts, times),
        stop_reason=STOP_REASONS[int(state.stop)],
        epochs=int(state.epoch),
        best_epoch=int(state.best_epoch),
    )
