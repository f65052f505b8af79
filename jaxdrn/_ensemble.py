"""Ensembles of DRNs: `init_ensemble`, and `fit_ensemble`, the front-end of the engine's
`train_ensemble` (`jaxdrn._members`) for K initialisations (x V dataset variants).

`fit_ensemble` stacks the networks' flat parameters, prepares the data (padding the V variants to a
common shape with zero weights), and unflattens what the engine returns; training, masking of
diverged members, checkpoints and sharding all happen in the engine.
"""

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._data import IOData
from ._drn import DRN, stack_drns
from ._loss import SeqData, check_drn
from ._members import train_ensemble
from ._options import Checkpoint, Stopping
from ._records_in import is_records
from ._train import DRNProblem, FitResult, options, prepare_data


def init_ensemble(keys, hidden: int = 10, **kwargs) -> DRN:
    """K freshly initialised DRNs stacked on a leading axis (member k equals `DRN(key=keys[k])`).

    **Arguments:**

    - `keys`: K PRNG keys (e.g. `jax.random.split(key, K)`; typed or raw).
    - `hidden`: hidden neurons per network.
    - `kwargs`: further `DRN` options (n_in, n_out, delays, scaling, dtype).

    **Returns:**

    A `DRN` whose arrays have a leading axis of size K.
    """
    try:
        keys = jnp.asarray(keys)
    except TypeError:  # e.g. a DRN passed first: the keys come first, then `hidden`
        raise TypeError(
            f"`keys` must be an array of K PRNG keys (the first argument); got "
            f"{type(keys).__name__}."
        ) from None
    typed = jnp.issubdtype(keys.dtype, jax.dtypes.prng_key)  # jax.random.key vs PRNGKey
    if keys.ndim != (1 if typed else 2) or keys.shape[0] == 0:
        raise ValueError(
            f"`keys` must hold K >= 1 keys, shape (K,) typed or (K, 2) raw; got {keys.shape}."
        )
    if not typed and keys.dtype != jnp.uint32:
        raise TypeError(f"`keys` must be PRNG keys (typed, or raw uint32); got dtype {keys.dtype}.")
    return eqx.filter_vmap(lambda k: DRN(hidden, key=k, **kwargs))(keys)


def _pad_variants(seqs: list[SeqData]) -> SeqData:
    """Stack per-variant datasets (E_v, Q_v, ...) to (V, E, Q, ...), padding with zero weights."""
    e = max(s.z_in.shape[0] for s in seqs)
    q = max(s.z_in.shape[1] for s in seqs)

    def pad(a, axis_q=True):
        widths = [(0, e - a.shape[0])] + [(0, q - a.shape[1]) if axis_q else (0, 0)]
        return jnp.pad(a, widths + [(0, 0)] * (a.ndim - 2))

    return SeqData(
        jnp.stack([pad(s.z_in) for s in seqs]),
        jnp.stack([pad(s.c0, axis_q=False) for s in seqs]),
        jnp.stack([pad(s.yn) for s in seqs]),
        jnp.stack([pad(s.w) for s in seqs]),
    )


@eqx.filter_jit
def _ravel_members(models):
    return jax.vmap(lambda m: ravel_pytree(m)[0])(models)


@eqx.filter_jit
def _unravel_members(template, *xs):
    unravel = jax.vmap(ravel_pytree(template)[1])
    return tuple(unravel(x) for x in xs)


@dataclasses.dataclass
class EnsembleResult:
    """Outcome of `fit_ensemble`, per member (index `v * K + k`).

    **Attributes:**

    - `models`, `final_models`: DRNs with a leading member axis: best and last iterates.
    - `history`: dict of arrays (members, epochs + 1), NaN after a member stopped, and "time",
        one list for all.
    - `stop_reasons`: list of `jaxdrn.StopReason` entries (each compares equal to its short
        text, e.g. "non-finite loss").
    - `best_val`: each member's selection criterion: best validation loss, or training loss
        without validation.
    - `best_epoch`: each member's epoch of its best network.
    - `variant`, `init`: the dataset-variant and initialisation index of each member.
    - `diverged`: members stopped by a non-finite loss.
    - `best`: index of the best member (diverged members are never chosen unless all diverged).
    - `best_model`: that member's best network.
    - `sharded_state`: with `mesh=`, the final `TrainState` as it lies on the devices, padded
        members included; else None.
    """

    models: DRN
    final_models: DRN
    history: dict
    stop_reasons: list
    best_val: np.ndarray
    best_epoch: np.ndarray
    variant: np.ndarray
    init: np.ndarray
    diverged: np.ndarray
    best: int
    best_model: DRN
    sharded_state: object = None
    _outcome: object = dataclasses.field(repr=False, default=None)

    def member(self, i: int) -> FitResult:
        """The `FitResult` of member `i`, as `fit` would have returned it.

        **Arguments:**

        - `i`: member index.

        **Returns:**

        A `FitResult`.
        """
        out = self._outcome.member(i)
        pick = lambda t: jax.tree_util.tree_map(lambda a: a[i], t)
        return FitResult(
            model=pick(self.models), final_model=pick(self.final_models), history=out.history,
            stop_reason=out.stop_reason, epochs=out.epochs, best_epoch=out.best_epoch,
        )  # fmt: skip


def _variant_data(template, u, y, validation):
    if isinstance(u, IOData):
        raise TypeError(
            "with `variants=True`, `u` must be a list of V datasets (an IOData or a list of "
            "them each); got one IOData."
        )
    if isinstance(u, (list, tuple)) and u and all(is_records(v) for v in u):
        # V record variants, each an IOData or a list of them: the records hold the targets
        if y is not None:
            raise TypeError(
                "with `variants=True` and IOData variants in `u`, leave `y` out (the records "
                "hold the outputs)."
            )
        y = [None] * len(u)
    elif isinstance(u, (list, tuple)) and any(is_records(v) for v in u):
        raise TypeError(
            "with `variants=True`, `u` must hold either V IOData variants or V arrays, not both."
        )
    if not isinstance(u, (list, tuple)) or not isinstance(y, (list, tuple)) or len(u) != len(y):
        raise TypeError("with `variants=True`, `u` and `y` must be equally long lists.")
    if not u:
        raise ValueError("`u` holds no dataset variants.")
    vals = [None] * len(u) if validation is None else validation
    if not isinstance(vals, (list, tuple)) or isinstance(vals, IOData):
        raise TypeError(
            "with `variants=True`, `validation` must be a list of V (u, y) pairs or IOData "
            "variants."
        )
    if len(vals) != len(u):
        raise ValueError(f"`validation` holds {len(vals)} pairs for {len(u)} dataset variants.")
    pairs = [prepare_data(template, a, b, v) for a, b, v in zip(u, y, vals, strict=True)]
    data = _pad_variants([p[0] for p in pairs])
    return data, None if validation is None else _pad_variants([p[1] for p in pairs])


def fit_ensemble(
    models,
    u,
    y=None,
    *,
    variants: bool = False,
    optimiser=None,
    gradient: str = "rtrl",
    stopping: Stopping | None = None,
    validation=None,
    checkpoint: Checkpoint | None = None,
    progress: bool | Callable = False,
    chunk: int | None = None,
    block: int | None = None,
    mesh=None,
    native_threads: int | None = None,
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
) -> EnsembleResult:
    """Train K initialisations (x V dataset variants) at once; each member as `fit` would.

    **Arguments:**

    - `models`: the K initial networks, as a `DRN` with a leading member axis (`init_ensemble`)
        or a list of DRNs of one configuration.
    - `u`, `y`: the training data as for `fit` (an array or a list of experiments, or an
        `IOData` or a list of them with `y` left out), shared by all members; with
        `variants=True`, lists of V array datasets (or `u` a list of V record variants, each
        an `IOData` or a list of them, with `y` left out), and every initialisation is trained
        on every variant (K * V members).
    - `variants`: whether `u`, `y` (and `validation`) hold V dataset variants (e.g. payloads).
    - `validation`: `(u_val, y_val)`, an `IOData` or a list of them, as for `fit`; with
        `variants=True`, a list of V `(u_val, y_val)` pairs (or of V `IOData` variants).
    - `block`: members vmapped together; larger ensembles run block after block (a divisor of
        K near `block` is used), which keeps each block's state in cache. With a mesh, blocks are
        formed within each device's share of the members. None (the default): 64 members for
        Levenberg-Marquardt (every trial step waits for the block's slowest member, so larger
        blocks take more trials: K = 1024 epochs 0.34 s against 0.37 with 256), up to 4096 in
        one block for first-order training where the native lane kernel runs (it keeps its own
        blocks of members in cache, and fewer calls cut the serial work between them: K = 4096
        Adam epochs 1.25x faster), else 256.
        First-order results do not depend on the block; LM's agree to rounding.
    - `mesh`: None (one device), `"auto"` (a 1-D mesh over all `jax.devices()`; nothing changes
        with one device) or a `jax.sharding.Mesh`: the members are split evenly over all its
        devices (over all its axes at once) and trained there with JAX's SPMD partitioning;
        results equal the unsharded call's to rounding. If the member count does not divide by
        the device count, copies of the last member fill the gap and are dropped from the
        results. The returned arrays are gathered (replicated); `sharded_state` holds the final
        state as it lay on the mesh. A mesh's axis types do not matter (jaxdrn uses only its
        devices).
    - `native_threads`: threads over which each call of the native lane kernel splits its
        member blocks (a positive int; static: a new count compiles anew, the results are the
        same bit for bit). None: `JAXDRN_NATIVE_THREADS` if set, else one per core the process
        may use (on a mesh, shared among its devices). Unused where the kernel does not run.
    - `optimiser`, `gradient`, `stopping`, `checkpoint`, `progress`, `chunk` and the shorthands
        `method`, `epochs`, ..., `resume`: as for `fit` (a progress callable receives "epoch",
        "epochs", "best", "running", "members", "time" and "text"). With a first-order
        optimiser, `gradient="bptt"` runs single-output members in the native kernel's lanes by
        reverse mode where that kernel runs (see `ensemble_loss_and_grad`): the same gradients
        to rounding, faster on a CPU than the default `"rtrl"`, with memory growing with the
        record.

    **Returns:**

    An `EnsembleResult`.
    """
    if isinstance(models, (list, tuple)):
        models = stack_drns(models)  # names the field in which members differ
    check_drn(models, batched=True, name="models")
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    optimiser, stopping, checkpoint = options(
        optimiser, stopping, checkpoint, gradient, method, epochs, learning_rate, mu, mu_dec,
        mu_inc, mu_max, min_grad, max_fail, goal, checkpoint_every, resume,
    )  # fmt: skip
    if variants:
        data, val = _variant_data(template, u, y, validation)
    else:
        data, val = prepare_data(template, u, y, validation)
    out = train_ensemble(
        DRNProblem(template, gradient), _ravel_members(models), data, optimiser=optimiser,
        stopping=stopping, validation=val, checkpoint=checkpoint, progress=progress, chunk=chunk,
        variants=bool(variants), block=block, mesh=mesh, native_threads=native_threads,
    )  # fmt: skip
    best_models, final_models = _unravel_members(template, out.x_best, out.x_final)
    return EnsembleResult(
        models=best_models, final_models=final_models, history=out.history,
        stop_reasons=out.stop_reasons, best_val=out.best_val, best_epoch=out.best_epoch,
        variant=out.variant, init=out.init, diverged=out.diverged, best=out.best,
        best_model=jax.tree_util.tree_map(lambda a: a[out.best], best_models),
        sharded_state=out.sharded_state, _outcome=out,
    )  # fmt: skip
