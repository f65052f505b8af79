"""The engine for ensembles: K members (x V data variants) trained in one vmapped call.

The ensemble's state is the `TrainState` of `jaxdrn._engine` with a leading member axis (member
index `v * K + k` for data variant v and initial point k), advanced by the same chunk runner
under `vmap`: one compiled call per chunk for all members. Members that are done (stopped, or
diverged with a non-finite loss, which also masks them out of the choice of the best member)
are frozen by the loop's `done` flag while the others train on. Because every leaf of the state
has the member axis first, `mesh=` shards it over devices (see `jaxdrn._sharding`): the members
are padded to a multiple of the device count, split evenly, and each device runs its own
members block by block.
"""

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from ._compile import quick_jit
from ._engine import TrainOutcome, TrainState, init_state, run_chunk
from ._grad import blocked_vmap
from ._loop import (
    check_progress,
    checkpoint_saver,
    data_check,
    drive,
    history_of,
    prepare_checkpoint,
)
from ._options import Checkpoint, Stopping
from ._plan import Plan, make_plan, settings
from ._problem import AbstractProblem, check_problem
from ._rtrl_lanes import default_workers, in_workers, kernel_threads
from ._rtrl_lanes import native_threads as thread_count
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
from ._stop import StopReason, stop_reason
from ._validate import check_positive_int


def _ensemble_chunk(state, problem, data, val, plan, hp, n, n_variants, block, threads=1):
    # `threads`: the native lane kernel's, static (a new count traces anew)
    split = lambda a: a.reshape((n_variants, -1) + a.shape[1:])
    s = jax.tree_util.tree_map(split, state)
    one = lambda st, d, v: run_chunk(st, problem, d, v, plan, hp, n)
    # K initial points share a dataset; large K runs block by block (see blocked_vmap)
    inner = lambda st, d, v: blocked_vmap(lambda m: one(m, d, v), st.x.shape[0], block)(st)
    outer = jax.vmap(inner, in_axes=(0, 0, 0 if val is not None else None))
    with kernel_threads(threads):
        s = outer(s, data, val)
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), s)


# With XLA:CPU's faster-compiling emitters, as `fit`'s chunk (`jaxdrn._compile.quick_jit`):
# `identify` compiles this chunk about nine times a call (every candidate's configuration and
# phase). Measured 2026-12-22 (2 cores): on a 750-sample record its compiles took 7.4 -> 4.2 s
# of a 25 s `identify` call (the computing itself: 1.7 s); K = 4096 training ran as fast within
# the machine's drift (Adam float32 104.6 against 99.1 M network-steps/s, LM K = 1024 float64
# 2.96 against 3.04; the losses equal to 10 digits).
_run_ensemble_chunk = quick_jit(_ensemble_chunk)


def _sharded_chunk(
    state, variant, problem, data, val, plan, hp, n, mesh, block, n_variants, threads=1
):  # fmt: skip
    # Members of every variant lie mixed on the devices, so each member picks its dataset by its
    # variant index (a local gather: the data is replicated). Without variants nothing is picked
    # and the data stays shared, as in `_ensemble_chunk`.
    if n_variants == 1:
        pick = lambda t, v: None if t is None else jax.tree_util.tree_map(lambda a: a[0], t)
    else:
        pick = lambda t, v: None if t is None else jax.tree_util.tree_map(lambda a: a[v], t)
    one = lambda st, v: run_chunk(st, problem, pick(data, v), pick(val, v), plan, hp, n)
    # shard_map, not a plain jit of the vmap: vmap turns the epochs' while_loop condition into
    # "any member of the batch still running", which across devices is a collective in every
    # epoch. Under shard_map each device runs its own members' loop, with
    # `block`'s lax.map over blocks of its own share, and no device waits for another.
    local = lambda st, v: blocked_vmap(one, v.shape[0], block)(st, v)
    spec = member_sharding(mesh).spec
    # check_vma=False: the body is ordinary single-device code (its scans start from replicated
    # zeros), and nothing in it communicates, so there is no varying/invariant typing to check.
    shard = jax.shard_map(local, mesh=mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)
    with kernel_threads(threads):  # each device's share: its own native kernel threads
        s = shard(state, variant)
    return constrain_members(s, mesh)


_run_sharded_chunk = eqx.filter_jit(_sharded_chunk)


def _sharded_runner(state, problem, data, val, plan, hp, n_var, mesh, block, threads=1):
    """Shard the state (padded with copies of the last member) and bind the sharded runner.

    **Returns:**

    (sharded state, n -> state runner, state -> first M members replicated).
    """
    m = state.done.shape[0]
    variant = np.repeat(np.arange(n_var, dtype=np.int32), m // n_var)
    state, variant = place_state(state, mesh), shard_members(variant, mesh)
    # Everything else replicated and global, as jit over a multi-process mesh wants its inputs.
    problem, data, val = put((problem, data, val), replicated(mesh))
    run = lambda s, n: _run_sharded_chunk(
        s, variant, problem, data, val, plan, hp, np.asarray(n), mesh, block, n_var, threads
    )
    return state, run, lambda s: gather_members(s, m, mesh)


@eqx.filter_jit
def _init_states(x0s, plan, mu, n_variants):
    state = jax.vmap(lambda x: init_state(x, plan, mu))(x0s)
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([a] * n_variants), state)


@dataclasses.dataclass
class EnsembleOutcome:
    """What `train_ensemble` returns, per member (index `v * K + k`).

    **Attributes:**

    - `x_best`, `x_final`: best and last parameters, shape (M, P).
    - `history`: dict of arrays (M, epochs + 1), NaN after a member stopped, and "time", one
        list for all.
    - `stop_reasons`: list of `StopReason` entries.
    - `best_val`: each member's selection criterion (best validation loss, or training loss
        without validation).
    - `best_epoch`: each member's epoch of `x_best`.
    - `variant`, `init`: each member's data-variant and initial-point index.
    - `diverged`: members stopped by a non-finite loss.
    - `best`: the index of the best member (diverged members excluded unless all diverged).
    - `sharded_state`: with a mesh, the final `TrainState` as it lies on the devices (padded
        members included); else None.
    - `state`: the final `TrainState` (gathered, unpadded).
    - `plan`, `times`: the static settings and cumulative chunk times (for `member`).
    """

    x_best: jax.Array
    x_final: jax.Array
    history: dict
    stop_reasons: list
    best_val: np.ndarray
    best_epoch: np.ndarray
    variant: np.ndarray
    init: np.ndarray
    diverged: np.ndarray
    best: int
    sharded_state: object
    state: TrainState = dataclasses.field(repr=False)
    plan: Plan = dataclasses.field(repr=False)
    times: list = dataclasses.field(repr=False)

    def member(self, i: int) -> TrainOutcome:
        """The `TrainOutcome` of member `i`, as `train` would have returned it.

        **Arguments:**

        - `i`: member index.

        **Returns:**

        A `TrainOutcome`.
        """
        n = int(self.state.done.shape[0])
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"`i` must be an integer member index; got {i!r}.")
        if not -n <= i < n:
            raise IndexError(
                f"`i` = {i} is out of range for an ensemble of {n} members (0..{n - 1})."
            )
        s = jax.tree_util.tree_map(lambda a: a[i], self.state)
        return TrainOutcome(
            x_best=s.best_x, x_final=s.x, history=history_of(s, self.plan, self.times),
            stop_reason=self.stop_reasons[i], epochs=int(s.epoch),
            best_epoch=int(s.best_epoch), state=s,
        )  # fmt: skip


def _n_variants(data, variants: bool, name: str) -> int:
    if not variants:
        return 1
    leaves = jax.tree_util.tree_leaves(data)
    if not leaves or any(jnp.ndim(a) == 0 for a in leaves):
        raise ValueError(f"with `variants=True`, every leaf of `{name}` needs a variant axis.")
    return int(jnp.shape(leaves[0])[0])


def _auto_block(problem, plan, k: int, dtype, mesh) -> int:
    """`train_ensemble`'s block when none is given: 64 members for Levenberg-Marquardt, up to
    4096 in one block for first-order epochs on one device that run the native lane kernel, and
    256 otherwise."""
    # Measured (Q = 1000, m = 10, float64, 2 cores, 2026-12-22):
    # - LM: every trial of an epoch waits for the block's slowest member (the vmapped while
    #   loop), so larger blocks take more trials. With the one-step scan's Gauss-Newton terms,
    #   K = 4096, 3 epochs: blocks of 32 / 64 / 128 / 256 took 10.1 / 9.7 / 9.0 / 19.6 s;
    #   K = 1024: 0.63 / 0.63 / 0.62 / 1.12 s an epoch. With the native kernel's terms (lanes
    #   of 16 members, J^T J in register tiles), K = 1024: blocks of 16 / 32 / 64 / 256 / 1024
    #   took 0.43 / 0.37 / 0.34 / 0.37 / 0.47 s an epoch. 64 either way.
    # - The native kernel blocks its members in L1 itself (16 float64 lanes, 32 float32), so
    #   fewer, larger calls only cut the serial work between them: K = 4096 Adam: 109 -> 87 ms
    #   an epoch with one block (37.5 -> 47.1 M network-steps/s, CPU/wall 1.49 -> 1.92).
    # First-order results are bit for bit those of any other block; LM's agree to rounding
    # (batched matrix products of another batch size), which its accept/reject steps can grow.
    # Meshes keep 256 within each device's share.
    if mesh is None and plan.kind == "lm":
        return 64
    if mesh is None and problem.native_lanes(dtype):
        return max(256, min(k, 4096))
    return 256


def train_ensemble(
    problem: AbstractProblem,
    x0s,
    data,
    *,
    optimiser,
    stopping: Stopping,
    validation=None,
    checkpoint: Checkpoint | None = None,
    progress: bool | Callable = False,
    chunk: int | None = None,
    variants: bool = False,
    block: int | None = None,
    mesh=None,
    native_threads: int | None = None,
) -> EnsembleOutcome:
    """Train K initial points (x V data variants) at once; each member as `train` would.

    **Arguments:**

    - `problem`: an `AbstractProblem` (shared by all members).
    - `x0s`: the K initial flat parameter vectors, shape (K, P).
    - `data`: the training data PyTree; with `variants=True`, every leaf has a leading axis of V
        variants, and every initial point is trained on every variant (K * V members).
    - `validation`: validation data PyTree (with `variants=True`, also with the V axis) or None.
    - `variants`: whether `data` and `validation` hold V variants on their leading axis.
    - `block`: members vmapped together; larger ensembles run block after block. None: 64 for
        Levenberg-Marquardt, up to 4096 for first-order epochs that run the native lane kernel,
        else 256 (`_auto_block`).
    - `mesh`: None, `"auto"` or a `jax.sharding.Mesh` (see `jaxdrn.fit_ensemble`).
    - `native_threads`: threads of each native lane kernel call (see `jaxdrn.fit_ensemble`).
    - the other options: as for `train`.

    **Returns:**

    An `EnsembleOutcome`.
    """
    check_problem(problem)
    mesh = resolve_mesh(mesh)
    check_progress(progress)
    path, every, resume, chunk = prepare_checkpoint(checkpoint, chunk)
    if block is not None:
        block = check_positive_int("block", block)
    chosen = None if native_threads is None else thread_count(native_threads)  # names it
    n_var = _n_variants(data, variants, "data")
    if not variants:  # one shared variant: the same code path as V variants
        data = jax.tree_util.tree_map(lambda a: a[None], data)
        validation = None if validation is None else jax.tree_util.tree_map(
            lambda a: a[None], validation)  # fmt: skip
    has_val = validation is not None
    plan, hp, mu = make_plan(optimiser, stopping, has_val, x0s.dtype)
    state = _init_states(x0s, plan, mu, n_var)
    opts = settings(optimiser, stopping, has_val)
    times: list = []
    fp, same_data = data_check(checkpoint, data, validation)
    if resume is not None:
        state, times = _io.read_checkpoint(
            resume, state, opts, problem.fingerprint(), data=fp, check_data=same_data
        )
    k = x0s.shape[0]
    members = state.done.shape[0]
    if block is None:
        block = _auto_block(problem, plan, k, x0s.dtype, mesh)
    if mesh is None:
        # The native lane kernel splits each call over the cores itself; the XLA lane pass runs
        # one call on one core, so first-order epochs without validation data run one part of
        # the members per core, each from its own host thread (parts of at least two blocks).
        # Never both: host parts run the kernel on one thread each.
        threads = thread_count() if chosen is None else chosen
        split = plan.kind != "lm" and not has_val and n_var == 1 and problem.parallel_members()
        split = split and not problem.native_lanes(x0s.dtype)
        threads = 1 if split else threads
        whole = lambda s, n: _run_ensemble_chunk(s, problem, data, validation, plan, hp, n,
                                                 n_var, block, threads)  # fmt: skip
        run, full = whole, lambda s: s
        if split:
            run = lambda s, n: in_workers(lambda p: whole(p, n), s, default_workers(),
                                          min_part=2 * block)  # fmt: skip
    else:
        if plan.kind == "lm" and any(d.platform == "cpu" for d in mesh.devices.flat):
            # Measured here (jax 0.10.2, forced host devices): a sharded LM chunk whose
            # devices each vmap several members' Cholesky solves never returns, while the same
            # chunk with one member per lax.map step runs; so on CPU meshes LM members run one
            # after another within each device's share (the devices still run in parallel).
            block = 1
        # the devices run at once: the cores shared among their kernels
        threads = max(1, thread_count() // mesh.devices.size) if chosen is None else chosen
        state, run, full = _sharded_runner(
            state, problem, data, validation, plan, hp, n_var, mesh, block, threads
        )
    n_rec = lambda s: int(np.max(np.asarray(s.epoch) + np.asarray(s.done)))

    def summary(s, seconds):
        best = float(np.min(np.asarray(s.best_val)[:members]))
        live = int(np.sum(~np.asarray(s.done)[:members]))
        e = n_rec(s) - 1
        text = f"epoch {e}/{stopping.epochs}  best {best:.6g}  running {live}/{members}"
        out = {"epoch": e, "epochs": int(stopping.epochs), "best": best, "running": live}
        return {**out, "members": members, "time": seconds, "text": f"{text}  {seconds:.2f}s"}

    # written unpadded, so a sharded run and an unsharded one can resume each other's
    save = checkpoint_saver(path, problem, opts, full, data=fp)
    state = drive(
        run, state, n_recorded=n_rec, chunk=chunk, times=times, progress=progress,
        summary=summary, save=save, every=every, epochs=int(stopping.epochs),
    )  # fmt: skip
    sharded_state = None if mesh is None else state
    state = full(state)
    stop = np.asarray(state.stop)
    best_val = np.asarray(state.best_val)
    n = n_rec(state)
    mask = np.arange(n)[None, :] < (np.asarray(state.epoch) + np.asarray(state.done))[:, None]
    cut = lambda a: np.where(mask, np.asarray(a)[:, :n], np.nan)
    hist = {"loss": cut(state.loss), "time": times[:n]}
    if has_val:
        hist["val_loss"] = cut(state.val_loss)
    if plan.kind == "lm":
        hist["mu"] = cut(state.mu_hist)
    return EnsembleOutcome(
        x_best=state.best_x, x_final=state.x, history=hist,
        stop_reasons=[stop_reason(c) for c in stop], best_val=best_val,
        best_epoch=np.asarray(state.best_epoch), variant=np.repeat(np.arange(n_var), k),
        init=np.tile(np.arange(k), n_var), diverged=stop == int(StopReason.non_finite._value),
        best=int(np.argmin(np.where(np.isfinite(best_val), best_val, np.inf))),
        sharded_state=sharded_state, state=state, plan=plan, times=times,
    )  # fmt: skip
