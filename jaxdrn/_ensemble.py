"""Ensembles: K initialisations (optionally x V dataset variants) trained in one vmapped call.

The ensemble's state is the `TrainState` of `fit` with a leading member axis (member index
`v * K + k` for variant v and initialisation k), advanced by the same chunk runner under `vmap`:
one compiled call per chunk for all members. Members that are done (stopped, or diverged with a
non-finite loss) are frozen by the loop's `done` flag while the others train on. Because every
leaf of the state has the member axis first, `mesh=` shards it over devices (see `_sharding`): the
members are padded to a multiple of the device count, split evenly, and each device runs its own
members block by block.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._drn import DRN
from ._grad import blocked_vmap
from ._loss import SeqData
from ._sharding import (
    constrain_members,
    gather_members,
    member_sharding,
    place_state,
    put,
    replicated,
    resolve_mesh,
    shard_members,
)
from ._train import (
    STOP_REASONS,
    FitResult,
    Hyper,
    _static,
    drive,
    history_of,
    init_state,
    make_options,
    prepare_data,
    run_chunk,
)
from ._validate import check_positive_int


def init_ensemble(keys, hidden: int = 10, **kwargs) -> DRN:
    """K freshly initialised DRNs stacked on a leading axis (member k equals `DRN(key=keys[k])`).

    **Arguments:**
    - `keys`: K PRNG keys (e.g. `jax.random.split(key, K)`; typed or raw).
    - `hidden`: hidden neurons per network.
    - `kwargs`: further `DRN` options (n_in, n_out, delays, scaling, dtype).

    **Returns:** a `DRN` whose arrays have a leading axis of size K.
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


def _ensemble_chunk(state, template, data, val, opts, hp, n, n_variants, block):
    split = lambda a: a.reshape((n_variants, -1) + a.shape[1:])
    s = jax.tree_util.tree_map(split, state)
    one = lambda st, d, v: run_chunk(st, template, d, v, opts, hp, n)
    # K initialisations share a dataset; large K runs block by block (see blocked_vmap)
    inner = lambda st, d, v: blocked_vmap(lambda m: one(m, d, v), st.x.shape[0], block)(st)
    outer = jax.vmap(inner, in_axes=(0, 0, 0 if val is not None else None))
    s = outer(s, data, val)
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), s)


_run_ensemble_chunk = eqx.filter_jit(_ensemble_chunk)


def _sharded_chunk(state, variant, template, data, val, opts, hp, n, mesh, block):
    # Members of every variant lie mixed on the devices, so each member picks its dataset by its
    # variant index (a local gather: the data is replicated). Without variants nothing is picked
    # and the data stays shared, as in `_ensemble_chunk`.
    if data.z_in.shape[0] == 1:
        pick = lambda t, v: None if t is None else jax.tree_util.tree_map(lambda a: a[0], t)
    else:
        pick = lambda t, v: None if t is None else jax.tree_util.tree_map(lambda a: a[v], t)
    one = lambda st, v: run_chunk(st, template, pick(data, v), pick(val, v), opts, hp, n)
    # shard_map, not a plain jit of the vmap: vmap turns the epochs' while_loop condition into
    # "any member of the batch still running", which across devices is a collective in every
    # epoch. Under shard_map each device runs its own members' loop, with
    # `block`'s lax.map over blocks of its own share, and no device waits for another.
    local = lambda st, v: blocked_vmap(one, v.shape[0], block)(st, v)
    spec = member_sharding(mesh).spec
    # check_vma=False: the body is ordinary single-device code (its scans start from replicated
    # zeros), and nothing in it communicates, so there is no varying/invariant typing to check.
    shard = jax.shard_map(local, mesh=mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)
    s = shard(state, variant)
    return constrain_members(s, mesh)


_run_sharded_chunk = eqx.filter_jit(_sharded_chunk)


def _sharded_runner(state, template, data, val, opts, hp, n_var, mesh, block):
    """Shard the state (padded with copies of the last member) and bind the sharded runner.

    **Returns:** (sharded state, runner state, n -> state, state -> first M members replicated).
    """
    m = state.done.shape[0]
    variant = np.repeat(np.arange(n_var, dtype=np.int32), m // n_var)
    state, variant = place_state(state, mesh), shard_members(variant, mesh)
    # Everything else replicated and global, as jit over a multi-process mesh wants its inputs.
    template, data, val = put((template, data, val), replicated(mesh))
    run = lambda s, n: _run_sharded_chunk(
        s, variant, template, data, val, opts, hp, np.asarray(n), mesh, block
    )
    return state, run, lambda s: gather_members(s, m, mesh)


@eqx.filter_jit
def _init_states(models, opts, mu, n_variants):
    state = eqx.filter_vmap(lambda m: init_state(m, opts, mu))(models)
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([a] * n_variants), state)


@eqx.filter_jit
def _unravel_members(template, *xs):
    unravel = jax.vmap(ravel_pytree(template)[1])
    return tuple(unravel(x) for x in xs)


@dataclasses.dataclass
class EnsembleResult:
    """Outcome of `fit_ensemble`, per member (index `v * K + k`).

    Attributes: `models` and `final_models` (DRNs with a leading member axis: best and last
    iterates), `history` (dict of arrays (members, epochs + 1), NaN after a member stopped, and
    "time", one list for all), `stop_reasons` (list of str), `best_val` (each member's selection
    criterion: best validation loss, or training loss without validation), `best_epoch`,
    `variant` and `init` (the dataset-variant and initialisation index of each member),
    `diverged` (members stopped by a non-finite loss), `best` (index of the best member),
    `best_model`, and `sharded_state` (with `mesh=`: the final `TrainState` as it lies on the
    devices, padded members included; else None).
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
    _states: object = dataclasses.field(repr=False, default=None)
    _opts: object = dataclasses.field(repr=False, default=None)
    _times: list = dataclasses.field(repr=False, default_factory=list)

    def member(self, i: int) -> FitResult:
        """The `FitResult` of member `i`, as `fit` would have returned it.

        **Arguments:**
        - `i`: member index.

        **Returns:** a `FitResult`.
        """
        pick = lambda t: jax.tree_util.tree_map(lambda a: a[i], t)
        s = pick(self._states)
        return FitResult(
            model=pick(self.models),
            final_model=pick(self.final_models),
            history=history_of(s, self._opts, self._times),
            stop_reason=self.stop_reasons[i],
            epochs=int(s.epoch),
            best_epoch=int(s.best_epoch),
        )


def fit_ensemble(
    models,
    u,
    y,
    *,
    variants: bool = False,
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
    block: int = 256,
    mesh=None,
) -> EnsembleResult:
    """Train K initialisations (x V dataset variants) at once; each member as `fit` would.

    **Arguments:**
    - `models`: the K initial networks, as a `DRN` with a leading member axis (`init_ensemble`)
      or a list of DRNs of one configuration.
    - `u`, `y`: the training data as for `fit` (an array or a list of experiments), shared by all
      members; with `variants=True`, lists of V such datasets, and every initialisation is trained
      on every variant (K * V members).
    - `variants`: whether `u`, `y` (and `validation`) hold V dataset variants (e.g. payloads).
    - `validation`: `(u_val, y_val)` as for `fit`; with `variants=True`, a list of V such pairs.
    - `block`: members vmapped together; larger ensembles run block after block (a divisor of
      K near `block` is used), which keeps each block's state in cache. With a mesh, blocks are
      formed within each device's share of the members.
    - `mesh`: None (one device), `"auto"` (a 1-D mesh over all `jax.devices()`; nothing changes
      with one device) or a `jax.sharding.Mesh`: the members are split evenly over all its
      devices (over all its axes at once) and trained there with JAX's SPMD partitioning; results
      equal the unsharded call's to rounding. If the member count does not divide by the device
      count, copies of the last member fill the gap and are dropped from the results. The
      returned arrays are gathered (replicated); `sharded_state` holds the final state as it lay
      on the mesh. A mesh's axis types do not matter (jaxdrn uses only its devices).
    - the other options: as for `fit`.

    **Returns:** an `EnsembleResult`.
    """
    from ._io import read_checkpoint, write_checkpoint

    mesh = resolve_mesh(mesh)
    if isinstance(models, (list, tuple)):
        if not models or not all(isinstance(m, DRN) for m in models):
            raise TypeError("`models` must be a non-empty list of jaxdrn.DRN or a batched DRN.")
        models = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *models)
    if not isinstance(models, DRN) or models.w1.ndim != 3:
        raise TypeError("`models` must be a DRN with a leading member axis (see init_ensemble).")
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    opts, every, chunk = make_options(
        method, gradient, epochs, learning_rate, mu, mu_dec, mu_inc, mu_max, min_grad, max_fail,
        goal, chunk, checkpoint, checkpoint_every,
    )  # fmt: skip
    if variants:
        if not isinstance(u, (list, tuple)) or not isinstance(y, (list, tuple)) or len(u) != len(y):
            raise TypeError("with `variants=True`, `u` and `y` must be equally long lists.")
        if not u:
            raise ValueError("`u` holds no dataset variants.")
        vals = [None] * len(u) if validation is None else validation
        if not isinstance(vals, (list, tuple)) or len(vals) != len(u):
            raise ValueError("with `variants=True`, `validation` must be a list of V (u, y) pairs.")
        pairs = [prepare_data(template, a, b, v) for a, b, v in zip(u, y, vals, strict=True)]
        data = _pad_variants([p[0] for p in pairs])
        val = None if validation is None else _pad_variants([p[1] for p in pairs])
    else:
        d, v = prepare_data(template, u, y, validation)
        data = jax.tree_util.tree_map(lambda a: a[None], d)
        val = None if v is None else jax.tree_util.tree_map(lambda a: a[None], v)
    n_var = data.z_in.shape[0]
    k = models.w1.shape[0]
    opts = dataclasses.replace(opts, has_val=val is not None)
    state = _init_states(models, _static(opts), np.asarray(mu, np.dtype(template.w1.dtype)), n_var)
    times: list = []
    if resume is not None:
        state, times = read_checkpoint(resume, state, opts, template)
    hp = Hyper.of(opts, state.x.dtype)
    block = check_positive_int("block", block)
    members = state.done.shape[0]
    if mesh is None:
        run = lambda s, n: _run_ensemble_chunk(
            s, template, data, val, _static(opts), hp, n, n_var, block
        )
        full = lambda s: s
    else:
        if opts.method == "lm" and any(d.platform == "cpu" for d in mesh.devices.flat):
            # Measured here (jax 0.10.2, forced host devices): a sharded LM chunk whose
            # devices each vmap several members' Cholesky solves never returns, while the same
            # chunk with one member per lax.map step runs; so on CPU meshes LM members run one
            # after another within each device's share (the devices still run in parallel).
            block = 1
        state, run, full = _sharded_runner(
            state, template, data, val, _static(opts), hp, n_var, mesh, block
        )
    n_rec = lambda s: int(np.max(np.asarray(s.epoch) + np.asarray(s.done)))

    def describe(s):
        best = float(np.min(np.asarray(s.best_val)[:members]))
        live = int(np.sum(~np.asarray(s.done)[:members]))
        return f"epoch {n_rec(s) - 1}/{opts.epochs}  best {best:.6g}  running {live}/{members}"

    save = None
    if checkpoint is not None:
        # written unpadded, so a sharded run and an unsharded one can resume each other's
        save = lambda s, t: write_checkpoint(checkpoint, full(s), t, opts, template)
    state = drive(
        run, state, n_recorded=n_rec, chunk=chunk, times=times, progress=progress,
        describe=describe, save=save, every=every,
    )  # fmt: skip
    sharded_state = None if mesh is None else state
    state = full(state)
    stop = np.asarray(state.stop)
    best_val = np.asarray(state.best_val)
    n = n_rec(state)
    mask = np.arange(n)[None, :] < (np.asarray(state.epoch) + np.asarray(state.done))[:, None]
    cut = lambda a: np.where(mask, np.asarray(a)[:, :n], np.nan)
    hist = {"loss": cut(state.loss), "time": times[:n]}
    if opts.has_val:
        hist["val_loss"] = cut(state.val_loss)
    if opts.method == "lm":
        hist["mu"] = cut(state.mu_hist)
    best_models, final_models = _unravel_members(template, state.best_x, state.x)
    best = int(np.argmin(np.where(np.isfinite(best_val), best_val, np.inf)))
    return EnsembleResult(
        models=best_models,
        final_models=final_models,
        history=hist,
        stop_reasons=[STOP_REASONS[int(c)] for c in stop],
        best_val=best_val,
        best_epoch=np.asarray(state.best_epoch),
        variant=np.repeat(np.arange(n_var), k),
        init=np.tile(np.arange(k), n_var),
        diverged=stop == STOP_REASONS.index("non-finite loss"),
        best=best,
        best_model=jax.tree_util.tree_map(lambda a: a[best], best_models),
        sharded_state=sharded_state,
        _states=state,
        _opts=opts,
        _times=times,
    )
