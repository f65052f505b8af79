"""Training a DRN: `DRNProblem` (the DRN as an `AbstractProblem`) and `fit`, its front-end.

`fit` checks and prepares the data, builds the option objects (also from jaxdrn 0.1's keyword
shorthands), and hands the flat parameters to the engine (`jaxdrn._engine.train`); everything
about the training loop itself lives there.
"""

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import numpy as np
from jax.flatten_util import ravel_pytree

from ._bptt import total_sse, total_sse_and_outputs
from ._compile import quick_jit
from ._convert import as_experiments
from ._drn import DRN
from ._engine import train
from ._grad import GRADIENT_METHODS, LANE_CHUNK, SENSITIVITY, flat_loss_and_grad
from ._io import model_config
from ._loss import as_dataset, check_data, check_drn
from ._options import Checkpoint, Stopping, keyword_options
from ._problem import AbstractProblem
from ._records_in import model_records
from ._rtrl import gauss_newton, uses_outputs
from ._rtrl_lanes import member_fn, native_choice
from ._rtrl_lanes import supported as lanes_supported
from ._validate import check_choice

# Fewer members than this in one vmapped call of `DRNProblem.loss` or `gauss_newton` run the
# vmapped one-network pass instead of the lanes (one lane's rollout is slower than the one-network
# scan; LM members on a CPU mesh run one at a time).
MIN_LANES = 2


class DRNProblem(AbstractProblem):
    """A DRN's closed-loop least-squares problem, F of eq. (12), over its flat parameters.

    The flat vector follows `jax.flatten_util.ravel_pytree(model)`; `data` is a `SeqData` with a
    leading experiment axis (`jaxdrn._loss.as_dataset`).

    **Arguments:**

    - `model`: a network of the trained configuration (gives the parameter layout).
    - `gradient`: `"rtrl"`, `"vjp"`, `"jvp"` (RTRL variants) or `"bptt"` (first-order
        optimisers only; Levenberg-Marquardt always uses RTRL Jacobians, eq. 14).
    """

    model: DRN
    gradient: str = eqx.field(static=True, default="rtrl")

    def _unravel(self, x) -> DRN:
        return ravel_pytree(self.model)[1](x)

    def _layout(self):
        # the flat layout from host zeros, so that the lane hooks close over no traced arrays
        shape = jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), self.model)
        return shape, ravel_pytree(shape)[1]

    def loss(self, x, data):
        if not lanes_supported(self.model):
            return total_sse(self._unravel(x), data)
        # Under vmap (an ensemble's LM trial points, validation losses) the members roll out in
        # lanes (jaxdrn._rtrl_lanes, `want="loss"`), the same F to rounding (2.4e-15 relative
        # measured); one network runs `total_sse` as before. Measured (K = 256, Q = 1000,
        # m = 10, float64, shared machine): 0.028 against 0.19 CPU-ms per member and trial.
        # One member at a time (LM on a CPU mesh) keeps the scan, which is faster on one lane.
        shape, unravel = self._layout()
        one = lambda xx, d: total_sse(unravel(xx), d)
        return member_fn(shape, "loss", chunk=LANE_CHUNK, single=one, min_lanes=MIN_LANES)(x, data)

    def gauss_newton(self, x, data):
        sensitivity = SENSITIVITY[self.gradient]
        if not self.native_lanes(x.dtype):
            return gauss_newton(self._unravel(x), data, sensitivity=sensitivity)
        # Under vmap (an ensemble's LM epochs) the members run in the native kernel's lanes,
        # J^T W J accumulated in register tiles (jaxdrn._native), the same numbers to rounding;
        # one network runs the blocked pass as before. Measured (Q = 1000, m = 10, 2 cores):
        # K = 256, float64 8.1 against 2.6 M network-steps/s (the vmapped one-step scan).
        shape, unravel = self._layout()
        one = lambda xx, d: gauss_newton(unravel(xx), d, sensitivity=sensitivity)
        return member_fn(shape, "gn", chunk=LANE_CHUNK, single=one, min_lanes=MIN_LANES)(x, data)

    def loss_and_outputs(self, x, data):
        # F as `loss` computes it (`total_sse`), keeping the closed-loop outputs, which the
        # blocked Gauss-Newton pass of the same x would otherwise roll out again (`fit`'s LM
        # hands the accepted trial point's outputs to the next epoch's pass).
        if not uses_outputs(data, SENSITIVITY[self.gradient]):
            return self.loss(x, data), ()
        return total_sse_and_outputs(self._unravel(x), data)

    def gauss_newton_at(self, x, data, outputs):
        if not uses_outputs(data, SENSITIVITY[self.gradient]):
            return self.gauss_newton(x, data)
        model = self._unravel(x)
        return gauss_newton(model, data, sensitivity=SENSITIVITY[self.gradient], outputs=outputs)

    def loss_and_grad(self, x, data):
        reverse = self.gradient == "bptt" and self.native_lanes(x.dtype)
        if not (self.gradient == "rtrl" and lanes_supported(self.model) or reverse):
            return flat_loss_and_grad(self._unravel(x), data, self.gradient)
        # Under vmap (ensembles) the members run in lanes (jaxdrn._rtrl_lanes), the same numbers
        # to rounding; one network runs the one-network scan. BPTT runs in lanes only in the
        # native kernel (its reverse mode); elsewhere it keeps the vmapped reverse pass.
        shape, unravel = self._layout()
        one = lambda xx, d: flat_loss_and_grad(unravel(xx), d, self.gradient)
        return member_fn(shape, "grad", chunk=LANE_CHUNK, single=one, reverse=reverse)(x, data)

    def parallel_members(self) -> bool:
        # the lane pass (fused loops only) is what loss_and_grad runs under vmap
        return self.gradient == "rtrl" and lanes_supported(self.model)

    def native_lanes(self, dtype) -> bool:
        # RTRL's lanes and BPTT's (the kernel's reverse mode) both run in the kernel
        lanes = self.gradient in ("rtrl", "bptt") and lanes_supported(self.model)
        return lanes and native_choice(self.model, dtype)

    def fingerprint(self) -> dict:
        return {"model": model_config(self.model), "gradient": self.gradient}

    def checkpoint_model(self, x):
        return model_config(self.model), self._unravel(x)


@dataclasses.dataclass
class FitResult:
    """Outcome of `fit`.

    **Attributes:**

    - `model`: the best network (by validation loss when validation was given, else by
        training loss).
    - `final_model`: the last iterate.
    - `history`: dict of per-epoch lists, index k = after k epochs: "loss" F on the training
        data, "val_loss" when validation was given, "mu" for Levenberg-Marquardt, "time"
        cumulative wall seconds, measured per chunk and spread evenly over its epochs.
    - `stop_reason`: a `jaxdrn.StopReason` entry; its `str` is the short reason ("epochs",
        "goal", "min_grad", "mu_max", "validation" or "non-finite loss"), and it compares equal
        to that string.
    - `epochs`: the number of parameter updates done.
    - `best_epoch`: the epoch of `model`.
    """

    model: DRN
    final_model: DRN
    history: dict
    stop_reason: str
    epochs: int
    best_epoch: int


# The data compiled once per configuration: a `fit` call then costs a dispatch instead of dozens
# of small eager operations. The flat parameters are joined and cut on the host instead (NumPy
# copies, the same numbers): each compiled helper was one more compilation in a first call.
_as_dataset = quick_jit(as_dataset)


def _ravel(model):
    """`ravel_pytree(model)[0]`, joined on the host (no compiled function, no eager operations)."""
    leaves = [np.asarray(a).ravel() for a in jax.tree_util.tree_leaves(model)]
    dtype = np.result_type(*leaves)
    # device_put, not jnp.asarray: that compiles a small staging function per new shape
    return jax.device_put(np.concatenate(leaves).astype(dtype, copy=False))


def _unravel(template, *xs):
    """`ravel_pytree(template)[1](x)` for each x, cut on the host: models whose leaves are arrays
    of the template's shapes and dtypes."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    ends = np.cumsum([np.size(a) for a in leaves])[:-1]
    out = []
    for x in xs:
        parts = np.split(np.asarray(x), ends)
        cut = zip(parts, leaves, strict=True)
        new = [jax.device_put(p.reshape(np.shape(a)).astype(a.dtype)) for p, a in cut]
        out.append(jax.tree_util.tree_unflatten(treedef, new))
    return tuple(out)


def prepare_data(model: DRN, u, y, validation):
    """Check and stack training and validation data (see `jaxdrn._loss.as_dataset`).

    Arrays are rolled out from zero initial conditions; `IOData` records (or lists of them)
    from their own initial windows (`jaxdrn._fit_records.window_data`).

    **Returns:**

    (training `SeqData`, validation `SeqData` or None).
    """
    from ._fit_records import window_data  # that module builds on this one

    records = model_records(model, u, y)
    if records is not None:
        data = window_data(model, records)
    else:
        if y is None:
            raise TypeError("`y` is missing: give `u` and `y` arrays, or an IOData as `u`.")
        u, y = (as_experiments(a, label=k, dtype=model.w1.dtype) for k, a in (("u", u), ("y", y)))
        check_data(u, y)
        data = _as_dataset(model, u, y)
    val = None
    if validation is not None:
        dt = None if records is None else records[0].dt
        held = model_records(model, validation, name="validation", dt=dt)
        if held is not None:
            return data, window_data(model, held)
        if not isinstance(validation, (tuple, list)) or len(validation) != 2:
            raise TypeError(
                "`validation` must be a pair (u_val, y_val), an IOData or a list of IOData."
            )
        validation = [
            as_experiments(a, label=k, dtype=model.w1.dtype, name="validation")
            for k, a in zip(("u", "y"), validation, strict=True)
        ]
        check_data(*validation, name="validation")
        val = _as_dataset(model, *validation, name="validation")
    return data, val


def options(
    optimiser, stopping, checkpoint, gradient, method, epochs, learning_rate, mu, mu_dec, mu_inc,
    mu_max, min_grad, max_fail, goal, checkpoint_every, resume,
):  # fmt: skip
    """`keyword_options` plus the check of `gradient` (shared by `fit` and `fit_ensemble`)."""
    opt = keyword_options(
        optimiser=optimiser, stopping=stopping, checkpoint=checkpoint, method=method,
        epochs=epochs, learning_rate=learning_rate, mu=mu, mu_dec=mu_dec, mu_inc=mu_inc,
        mu_max=mu_max, min_grad=min_grad, max_fail=max_fail, goal=goal,
        checkpoint_every=checkpoint_every, resume=resume,
    )  # fmt: skip
    check_choice("gradient", gradient, GRADIENT_METHODS)
    return opt


def fit(
    model: DRN,
    u,
    y=None,
    *,
    optimiser=None,
    gradient: str = "rtrl",
    stopping: Stopping | None = None,
    validation=None,
    checkpoint: Checkpoint | None = None,
    progress: bool | Callable = False,
    chunk: int | None = None,
    method: str | None = None,
    epochs: int | None = None,
    learning_rate: float | None = None,
    mu: float | None = None,
    mu_dec: float | None = None,
    mu_inc: float | None = None,
    mu_max: float | None = None,
    min_grad: float | None = None,
    max_fail: int | None = None,
    goal: float | None = None,
    checkpoint_every: int | None = None,
    resume=None,
) -> FitResult:
    """Train a DRN in closed loop (parallel) on one or several sequences.

    **Arguments:**

    - `model`: the initial network (its key fixes the run: same model, data and options give
        bit-identical results on the same machine).
    - `u`, `y`: inputs and targets; one array each, or lists/tuples of arrays for several
        experiments (each rolled out from zero initial conditions; F sums over them). Or `u`
        is an `IOData` or a list of them and `y` is left out: each record starts from its
        first h samples (h = the largest input or feedback delay; the initial window, as in
        `predict`) and F sums over the rest.
    - `optimiser`: `jaxdrn.LevenbergMarquardt(...)` (the default: exact RTRL Jacobians, MATLAB
        trainlm semantics) or any `optax.GradientTransformation`, e.g. `optax.adam(1e-2)` or
        `optax.sgd(1e-3)` (plain gradient descent, as the paper).
    - `gradient`: how derivatives are computed: `"rtrl"`, `"vjp"` or `"jvp"` (RTRL variants, see
        `loss_and_grad`) or `"bptt"` (LM always uses RTRL Jacobians; `"vjp"`/`"jvp"` select how).
    - `stopping`: `jaxdrn.Stopping(epochs=100, goal=0.0, min_grad=1e-7, max_fail=6)`.
    - `validation`: optional `(u_val, y_val)` (arrays or lists), an `IOData` or a list of
        them (started from their initial windows); then training stops after `max_fail`
        epochs without a new best validation loss and the best network is returned.
    - `checkpoint`: `jaxdrn.Checkpoint(path, every=10, resume=False)`: the training state and
        best model are written there atomically every `every` epochs and at the end.
    - `progress`: True prints a line to stderr after each chunk; a callable instead receives
        each chunk's summary dict ("epoch", "epochs", "loss", "val_loss", "mu", "time", "text"),
        e.g. to drive tqdm, rich or a logger.
    - `chunk`: epochs per compiled call (default the checkpoint interval, else 20).
    - `method`, `epochs`, `learning_rate`, `mu`, `mu_dec`, `mu_inc`, `mu_max`, `min_grad`,
        `max_fail`, `goal`, `checkpoint_every`, `resume`: jaxdrn 0.1's shorthands, which build
        the objects above: `method="lm"` is `LevenbergMarquardt(mu, mu_dec, mu_inc, mu_max)`,
        `method="adam"`/`"gd"` is `optax.adam`/`optax.sgd` with `learning_rate` (default 1e-3,
        traced, so sweeping it does not recompile), `epochs`, `goal`, `min_grad`, `max_fail`
        make the `Stopping`, and `checkpoint=PATH` with `checkpoint_every` and `resume=PATH`
        the `Checkpoint` (`resume=PATH` alone resumes without writing). A shorthand given next
        to its object raises TypeError.

    **Returns:**

    A `FitResult`.
    """
    check_drn(model)
    optimiser, stopping, checkpoint = options(
        optimiser, stopping, checkpoint, gradient, method, epochs, learning_rate, mu, mu_dec,
        mu_inc, mu_max, min_grad, max_fail, goal, checkpoint_every, resume,
    )  # fmt: skip
    data, val = prepare_data(model, u, y, validation)
    out = train(
        DRNProblem(model, gradient), _ravel(model), data, optimiser=optimiser, stopping=stopping,
        validation=val, checkpoint=checkpoint, progress=progress, chunk=chunk,
    )  # fmt: skip
    best, final = _unravel(model, out.x_best, out.x_final)
    return FitResult(
        model=best, final_model=final, history=out.history, stop_reason=out.stop_reason,
        epochs=out.epochs, best_epoch=out.best_epoch,
    )  # fmt: skip
