"""Training settings as values: the optimiser, when to stop, and where to checkpoint.

`LevenbergMarquardt` and any `optax.GradientTransformation` are optimisers; `Stopping` holds the
stopping rules; `Checkpoint` says where the training state is written and whether to resume. The
engine (`jaxdrn._engine`) reads their numbers as traced arrays, so sweeping them does not
recompile. `keyword_options` turns jaxdrn 0.1's keyword arguments (`method="lm"`, `epochs=`,
`learning_rate=`, `mu=`, ..., `checkpoint=PATH`, `checkpoint_every=`, `resume=`) into these values.
"""

import os

import equinox as eqx
import optax

from ._lm import check_lm_settings
from ._validate import check_choice, check_positive, check_positive_int

METHODS = ("lm", "adam", "gd")


class LevenbergMarquardt(eqx.Module):
    """Levenberg-Marquardt on the exact Gauss-Newton terms J^T J, J^T r (MATLAB trainlm).

    Each epoch raises the damping mu by `mu_inc` until a trial step lowers the loss, then lowers
    it by `mu_dec`; training stops once mu exceeds `mu_max`.

    **Arguments:**

    - `mu`: the initial damping, > 0.
    - `mu_dec`: factor applied to mu after an accepted step, in (0, 1).
    - `mu_inc`: factor applied to mu after a rejected trial step, > 1.
    - `mu_max`: the largest damping; beyond it training stops with `StopReason.mu_max`. `mu` and
        `mu_max` must be finite in the model's dtype (checked when training starts).
    """

    mu: float = 1e-3
    mu_dec: float = 0.1
    mu_inc: float = 10.0
    mu_max: float = 1e10

    def __check_init__(self):
        for name in ("mu", "mu_dec", "mu_inc", "mu_max"):
            check_positive(name, getattr(self, name))
        # the trial loop terminates only with these (see check_lm_settings)
        check_lm_settings(mu=self.mu, mu_dec=self.mu_dec, mu_inc=self.mu_inc, mu_max=self.mu_max)


class Stopping(eqx.Module):
    """When training stops (trainlm's rules, checked in its order after each epoch).

    **Arguments:**

    - `epochs`: the maximum number of epochs (parameter updates).
    - `goal`: stop once the training loss F <= goal.
    - `min_grad`: stop once the norm of the gradient of F falls below this.
    - `max_fail`: with validation data, stop after this many epochs in a row without a new best
        validation loss (a new best resets the count, an equal loss leaves it).
    """

    epochs: int = 100
    goal: float = 0.0
    min_grad: float = 1e-7
    max_fail: int = 6

    def __check_init__(self):
        for name in ("epochs", "max_fail"):
            check_count(name, getattr(self, name))
        check_positive("goal", self.goal, allow_zero=True)
        check_positive("min_grad", self.min_grad, allow_zero=True)


INT32_MAX = 2**31 - 1  # counters are int32 in the compiled loop


def check_count(name: str, value) -> int:
    """`check_positive_int`, and at most `INT32_MAX` (the compiled loop counts in int32)."""
    value = check_positive_int(name, value)
    if value > INT32_MAX:
        raise ValueError(f"`{name}` must be at most 2**31 - 1 = {INT32_MAX}; got {value}.")
    return value


def _check_path(name: str, path) -> None:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"`{name}` must be a path (str or os.PathLike); got {type(path).__name__}.")


class Checkpoint(eqx.Module):
    """Write the training state atomically every `every` epochs and at the end; resume from it.

    A resumed run reaches the same result, bit for bit, as an uninterrupted one.

    **Arguments:**

    - `path`: the checkpoint file (its folder must exist), or None to write nothing (only
        meaningful together with a `resume` path).
    - `every`: epochs between checkpoints (also the epochs per compiled call unless `chunk=` says
        otherwise).
    - `resume`: `False` (start afresh, overwriting `path`), `True` (continue from `path` when it
        exists, else start afresh: a job script can simply be run again after it was killed) or a
        path (continue from that checkpoint, which must exist).
    - `check_data`: the checkpoint stores a fingerprint of the training and validation data, and
        resuming with other data is refused; `False` allows it deliberately (the history then
        mixes both datasets).
    """

    path: str | os.PathLike | None
    every: int = 10
    resume: bool | str | os.PathLike = False
    check_data: bool = True

    def __check_init__(self):
        if self.path is not None:
            _check_path("checkpoint", self.path)
        check_count("checkpoint_every", self.every)
        if not isinstance(self.check_data, bool):
            raise TypeError(f"`check_data` must be True or False; got {self.check_data!r}.")
        if not isinstance(self.resume, bool):
            _check_path("resume", self.resume)
        elif self.path is None and self.resume:
            raise ValueError("`resume=True` needs a checkpoint `path` to resume from.")

    def resume_path(self):
        """The file to resume from, or None to start afresh."""
        if self.resume is True:
            return self.path if os.path.exists(self.path) else None
        return None if self.resume is False else self.resume


class FirstOrderShorthand(eqx.Module):
    """What `method="adam"`/`"gd"` with `learning_rate=` builds: `optax.adam`/`optax.sgd` with the
    rate as a traced number, so runs differing only in the rate share one compiled program (an
    `optax.adam(1e-2)` passed directly is a new program for every new rate).

    **Arguments:**

    - `method`: `"adam"` or `"gd"`.
    - `learning_rate`: the step size.
    """

    method: str = eqx.field(static=True)
    learning_rate: float = 1e-3

    def __check_init__(self):
        check_choice("method", self.method, ("adam", "gd"))
        check_positive("learning_rate", self.learning_rate)

    def transformation(self, learning_rate) -> optax.GradientTransformation:
        """The optax transformation for a (possibly traced) `learning_rate`."""
        factory = optax.adam if self.method == "adam" else optax.sgd
        return factory(learning_rate)


Optimiser = LevenbergMarquardt | FirstOrderShorthand | optax.GradientTransformation


def check_optimiser(optimiser) -> None:
    """Raise TypeError unless `optimiser` is one the engine runs."""
    if not isinstance(
        optimiser, (LevenbergMarquardt, FirstOrderShorthand, optax.GradientTransformation)
    ):
        raise TypeError(
            "`optimiser` must be a jaxdrn.LevenbergMarquardt or an optax.GradientTransformation; "
            f"got {type(optimiser).__name__}."
        )


def check_option(name: str, value, kind) -> None:
    """Raise TypeError unless `value` is None or a `kind` (named after the argument)."""
    if value is not None and not isinstance(value, kind):
        raise TypeError(f"`{name}` must be a jaxdrn.{kind.__name__}; got {type(value).__name__}.")


def keyword_options(
    *, optimiser, stopping, checkpoint, method, epochs, learning_rate, mu, mu_dec, mu_inc, mu_max,
    min_grad, max_fail, goal, checkpoint_every, resume,
):  # fmt: skip
    """Build (optimiser, stopping, checkpoint) from the option objects or jaxdrn 0.1's keywords.

    A keyword left at None takes its default; a keyword given together with the object it
    belongs to (e.g. `epochs=` with `stopping=`) raises TypeError, since one would be ignored.
    `checkpoint` may be a `Checkpoint` or, as in 0.1, a path (then `checkpoint_every` and a
    `resume` path apply; `resume=PATH` alone resumes without writing).

    **Returns:**

    (optimiser, Stopping, Checkpoint or None).
    """

    def given(names, values):
        return [n for n, v in zip(names, values, strict=True) if v is not None]

    lm_kw = given(("mu", "mu_dec", "mu_inc", "mu_max"), (mu, mu_dec, mu_inc, mu_max))
    if optimiser is None:
        method = check_choice("method", "lm" if method is None else method, METHODS)
        if method == "lm":
            if learning_rate is not None:
                check_positive("learning_rate", learning_rate)
            defaults = LevenbergMarquardt()
            pick = lambda v, d: d if v is None else v
            optimiser = LevenbergMarquardt(
                pick(mu, defaults.mu), pick(mu_dec, defaults.mu_dec),
                pick(mu_inc, defaults.mu_inc), pick(mu_max, defaults.mu_max),
            )  # fmt: skip
        else:
            check_positive("mu", 1e-3 if mu is None else mu)  # 0.1 checked these for gd/adam too
            lr = 1e-3 if learning_rate is None else learning_rate
            optimiser = FirstOrderShorthand(method, lr)
    else:
        check_optimiser(optimiser)
        clash = given(("method", "learning_rate"), (method, learning_rate)) + lm_kw
        if clash:
            raise TypeError(f"give `{clash[0]}` inside `optimiser`, not next to it.")
    stop_kw = (epochs, goal, min_grad, max_fail)
    if stopping is None:
        d = Stopping()
        stopping = Stopping(*(dv if v is None else v for v, dv in zip(
            stop_kw, (d.epochs, d.goal, d.min_grad, d.max_fail), strict=True)))  # fmt: skip
    else:
        check_option("stopping", stopping, Stopping)
        clash = given(("epochs", "goal", "min_grad", "max_fail"), stop_kw)
        if clash:
            raise TypeError(f"give `{clash[0]}` inside `stopping`, not next to it.")
    if isinstance(checkpoint, Checkpoint):
        clash = given(("checkpoint_every", "resume"), (checkpoint_every, resume))
        if clash:
            raise TypeError(f"give `{clash[0]}` inside `checkpoint`, not next to it.")
    elif checkpoint is not None or resume is not None:
        every = 10 if checkpoint_every is None else checkpoint_every
        checkpoint = Checkpoint(checkpoint, every, False if resume is None else resume)
    elif checkpoint_every is not None:
        check_positive_int("checkpoint_every", checkpoint_every)
    return optimiser, stopping, checkpoint
