"""Training DRN ensembles on measured records: initial windows, warm start, regularisation.

Built on the training engine (`jaxdrn.train_ensemble` over an `AbstractProblem`):

- every record (training and hold-out) is rolled out from its own first h samples (the initial
  window), not from zeros, so records need not start at rest;
- `training="open-closed"` first trains series-parallel (one-step-ahead, `OneStepProblem`), a
  cheap and robust warm start, then closed loop (free-run error, `DRNProblem`);
- `regularisation` adds lam x . x to the training loss (never to the hold-out criterion): a fixed
  lam (weight decay; lam rides as one extra entry of the parameter vector that no optimiser
  moves, zero gradient and zero Jacobian column, see `Penalised`), or `"bayes"`, MATLAB's
  trainbr: alpha and beta re-estimated by MacKay's rule from the Gauss-Newton Hessian after
  every accepted Levenberg-Marquardt step, per member, with mu carried over
  (`jaxdrn._regularise.train_bayes`).
- `criterion="guarded"` keeps the iterate (and counts early-stopping failures) by the hold-out
  error or, where it is larger, the training error in the same relative units (`Guarded`): a
  half-trained network can match a short hold-out record by luck while it still fits its own
  training data badly, and the plain hold-out error would keep that iterate and stop there.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._data import as_records
from ._drn import DRN
from ._loss import prepare, stack
from ._members import train_ensemble
from ._options import LevenbergMarquardt, Stopping
from ._predict import initial_window
from ._problem import AbstractProblem
from ._regularise import initial_hyper, train_bayes
from ._series import OneStepProblem, one_step_data
from ._stop import stop_reason
from ._train import DRNProblem

TRAINING = ("closed", "open-closed")
CRITERIA = ("holdout", "guarded")


class Penalised(AbstractProblem):
    """A problem plus lam w . w, with lam the last entry of x (held fixed by the optimiser).

    `data` is `(inner data, weight)`: weight 1 for training data, 0 for validation data, so the
    hold-out criterion stays the plain data error.

    **Arguments:**

    - `problem`: the data problem (`loss`, `gauss_newton` over w = x[:-1]).
    """

    problem: Any

    @staticmethod
    def _split(x):
        return x[:-1], jax.lax.stop_gradient(x[-1])

    def loss(self, x, data):
        """E_D(w) + weight lam w . w."""
        (inner, weight), (w, lam) = data, self._split(x)
        return self.problem.loss(w, inner) + weight * lam * (w @ w)

    def gauss_newton(self, x, data):
        """(F, J^T J, J^T r) over x; the lam row and column are zero."""
        (inner, weight), (w, lam) = data, self._split(x)
        f, jtj, jtr = self.problem.gauss_newton(w, inner)
        p = w.shape[0]
        decay = weight * lam
        jtj = (
            jnp.zeros((p + 1, p + 1), x.dtype)
            .at[:p, :p]
            .set(jtj + decay * jnp.eye(p, dtype=x.dtype))
        )
        jtr = jnp.concatenate([jtr + decay * w, jnp.zeros((1,), x.dtype)])
        return f + decay * (w @ w), jtj, jtr

    def loss_and_grad(self, x, data):
        """F and its gradient (zero for lam)."""
        f, _, jtr = self.gauss_newton(x, data)
        return f, 2.0 * jtr

    def fingerprint(self) -> dict:
        """What a checkpoint must match."""
        inner = getattr(self.problem, "fingerprint", lambda: {})()
        return {"problem": "Penalised", "inner": inner}


class Guarded(AbstractProblem):
    """A problem whose validation loss is guarded by the training loss.

    Training data is `(inner data, None)` (the plain problem). Validation data is
    `(inner hold-out data, (inner training data, ratio))` with `ratio` = SS_hold / SS_train, the
    hold-out's and the training data's total sums of squares about their means: the loss is
    max(F_hold, ratio F_train), the hold-out error or, where the network explains its own
    training data worse (in the same relative units, FIT or NRMSE), the training error.

    **Arguments:**

    - `problem`: the data problem.
    """

    problem: Any

    def loss(self, x, data):
        """F on training data; max(F_hold, ratio F_train) on guarded validation data."""
        inner, guard = data
        f = self.problem.loss(x, inner)
        if guard is None:
            return f
        train, ratio = guard
        return jnp.maximum(f, ratio * self.problem.loss(x, train))

    def gauss_newton(self, x, data):
        """The problem's (F, J^T J, J^T r) on the training data."""
        return self.problem.gauss_newton(x, data[0])

    def loss_and_grad(self, x, data):
        """The problem's F and gradient on the training data."""
        return self.problem.loss_and_grad(x, data[0])

    def fingerprint(self) -> dict:
        """What a checkpoint must match."""
        inner = getattr(self.problem, "fingerprint", lambda: {})()
        return {"problem": "Guarded", "inner": inner}


def total_squares(seq) -> float:
    """Sum over outputs of the weighted squares of the targets about their mean (stacked data)."""
    yn, w = np.asarray(seq.yn, np.float64), np.asarray(seq.w, np.float64)
    axes = tuple(range(yn.ndim - 1))
    mean = np.sum(w * yn, axis=axes) / np.maximum(np.sum(w, axis=axes), 1.0)
    return float(np.sum(w * (yn - mean) ** 2))


def guarded_data(seq, val):
    """(training, validation) data of `Guarded` from stacked training and hold-out sequences."""
    ss_train, ss_val = total_squares(seq), total_squares(val)
    ratio = ss_val / ss_train if ss_train > 0 else 1.0
    return (seq, None), (val, (seq, jnp.asarray(ratio, seq.yn.dtype)))


@dataclasses.dataclass
class RecordsFit:
    """Outcome of `fit_records`.

    **Attributes:**

    - `models`: the trained members (a DRN with a leading member axis), best by hold-out error.
    - `stop_reasons`: per member.
    - `best_epoch`: per member (closed-loop phase).
    - `warm_start_epochs`: epochs of the open-loop phase per member (0 without it).
    - `decay`: per member, the final lam = alpha / beta (0 without regularisation).
    - `gamma`: per member, the effective number of parameters (Bayesian regularisation; else
      None).
    - `initial_window`: samples of every record used as initial conditions.
    """

    models: DRN
    stop_reasons: list
    best_epoch: np.ndarray
    warm_start_epochs: np.ndarray
    decay: np.ndarray
    gamma: np.ndarray | None
    initial_window: int


def window_data(model: DRN, records):
    """Closed-loop training data of records, each rolled out from its own initial window."""
    seqs = []
    for i, r in enumerate(records):
        u_init, y_init, u, y = initial_window(model, r)
        seqs.append(prepare(model, u, y, u_init=u_init, y_init=y_init, name=f"[{i}]"))
    return stack(seqs)


@eqx.filter_jit
def _members_gauss_newton(problem, xs, data):
    return jax.vmap(problem.gauss_newton, in_axes=(0, None))(xs, data)


def _residual_count(records, model: DRN) -> int:
    return sum(initial_window(model, r)[2].shape[0] for r in records) * model.n_out


def fit_records(
    models: DRN,
    train,
    holdout,
    *,
    training: str = "open-closed",
    regularisation=None,
    epochs: int = 100,
    warm_start_epochs: int = 30,
    max_fail: int = 8,
    bayes_every: int | None = None,
    criterion: str = "holdout",
    skip_warm_start=None,
    progress=False,
) -> RecordsFit:
    """Train an ensemble of DRNs on measured records with Levenberg-Marquardt.

    **Arguments:**

    - `models`: the initial members, a DRN with a leading member axis (`init_ensemble`).
    - `train`: training records (`IOData` or a list).
    - `holdout`: hold-out records: early stopping (and the best iterate) of every phase.
    - `training`: `"closed"` (free-run error only) or `"open-closed"` (series-parallel warm
      start for `warm_start_epochs`, then closed loop).
    - `regularisation`: None, a float lam >= 0 (weight decay: training loss E_D + lam x . x), or
      `"bayes"` (Bayesian regularisation as trainbr, lam re-estimated per member); it applies
      to the closed-loop phase (the warm start is unregularised and stopped early).
    - `epochs`: most closed-loop epochs.
    - `warm_start_epochs`: most open-loop epochs.
    - `max_fail`: epochs without a better hold-out error before a phase stops.
    - `bayes_every`: ignored (deprecated): alpha and beta are now re-estimated after every
      accepted step, as in trainbr.
    - `criterion`: what keeps the best iterate and stops a closed-loop phase early:
      `"holdout"` (the hold-out error) or `"guarded"` (the hold-out error, or the training error
      in the same relative units where that is larger, see `Guarded`).
    - `skip_warm_start`: optional boolean mask (K,) of members that enter the closed-loop
      phase from their initial weights, not from the warm start (members initialised from a
      linear model, `drn_from_arx`: they already are the series-parallel least-squares fit of
      their linear part, and a warm start would trade their free-run error for a one-step one).
    - `progress`: passed to the engine.

    **Returns:** a `RecordsFit`.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"`criterion` must be one of {CRITERIA}; got {criterion!r}.")
    if training not in TRAINING:
        raise ValueError(f"`training` must be one of {TRAINING}; got {training!r}.")
    if bayes_every is not None:
        warnings.warn(
            "`bayes_every` is ignored: Bayesian regularisation re-estimates alpha and beta "
            "every epoch (as MATLAB's trainbr).",
            DeprecationWarning,
            stacklevel=2,
        )
    bayes = isinstance(regularisation, str)
    if bayes and regularisation != "bayes":
        raise ValueError(
            f"`regularisation` must be None, a number or 'bayes'; got {regularisation!r}."
        )
    if not bayes and regularisation is not None:
        if isinstance(regularisation, bool) or not isinstance(regularisation, (int, float)):
            raise TypeError(
                f"`regularisation` must be None, a number or 'bayes'; got {regularisation!r}."
            )
        if not regularisation >= 0:
            raise ValueError(f"`regularisation` (the decay) must be >= 0; got {regularisation!r}.")
    train, holdout = as_records(train, "train"), as_records(holdout, "holdout")
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    xs = jax.vmap(lambda m: ravel_pytree(m)[0])(models)
    k = xs.shape[0]
    skip = None if skip_warm_start is None else np.asarray(skip_warm_start)
    if skip is not None and (skip.shape != (k,) or skip.dtype != bool):
        raise ValueError(
            f"`skip_warm_start` must be a boolean mask of the {k} members; got "
            f"{skip.dtype} of shape {skip.shape}."
        )
    lm = LevenbergMarquardt()
    warm = np.zeros(k, int)
    # only the members that do not skip it run the warm start (its cost grows with the lanes)
    warming = np.ones(k, bool) if skip is None else ~skip
    if training == "open-closed" and warm_start_epochs > 0 and warming.any():
        op = OneStepProblem(template)
        idx = np.flatnonzero(warming)
        out = train_ensemble(
            op, xs if idx.size == k else xs[idx], one_step_data(template, train), optimiser=lm,
            stopping=Stopping(epochs=warm_start_epochs, max_fail=max_fail),
            validation=one_step_data(template, holdout), progress=progress,
        )  # fmt: skip
        xs = xs.at[idx].set(out.x_best)
        warm[idx] = np.asarray(out.best_epoch)
    seq, val = window_data(template, train), window_data(template, holdout)
    base = DRNProblem(template)
    if criterion == "guarded":
        base, (seq, val) = Guarded(base), guarded_data(seq, val)
    decay = np.zeros(k)
    gamma = None
    stopping = Stopping(epochs=epochs, max_fail=max_fail)
    if bayes:
        n_res = _residual_count(train, template)
        f, _, _ = _members_gauss_newton(base, xs, seq)
        alpha, beta = jax.vmap(initial_hyper, in_axes=(0, 0, None, None))(
            f, jnp.sum(xs * xs, axis=1), n_res, xs.shape[1]
        )
        out = train_bayes(base, xs, seq, val, n_res, alpha=alpha, beta=beta, optimiser=lm,
                          stopping=stopping, progress=progress)  # fmt: skip
        x_best, gamma = out.best_x, np.asarray(out.opt_state.gamma)
        decay = np.asarray(out.opt_state.alpha / out.opt_state.beta)
        stops, best_epoch = [stop_reason(c) for c in np.asarray(out.stop)], out.best_epoch
    else:
        if regularisation is None:
            problem, tr, va = base, seq, val
        else:
            problem = Penalised(base)
            tr, va = (seq, jnp.ones((), xs.dtype)), (val, jnp.zeros((), xs.dtype))
            xs = jnp.concatenate([xs, jnp.full((k, 1), float(regularisation), xs.dtype)], axis=1)
            decay = np.full(k, float(regularisation))
        out = train_ensemble(problem, xs, tr, optimiser=lm, stopping=stopping, validation=va,
                             progress=progress)  # fmt: skip
        x_best = out.x_best if regularisation is None else out.x_best[:, :-1]
        stops, best_epoch = out.stop_reasons, out.best_epoch
    unravel = jax.vmap(ravel_pytree(template)[1])
    return RecordsFit(
        models=unravel(x_best),
        stop_reasons=[str(s) for s in stops],
        best_epoch=np.asarray(best_epoch),
        warm_start_epochs=warm,
        decay=decay,
        gamma=gamma,
        initial_window=max(template.max_input_delay, template.max_feedback_delay),
    )
