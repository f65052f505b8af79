"""Public entry points for F, its gradient and the dynamic Jacobian (dispatching to RTRL or
BPTT)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from ._bptt import bptt_loss_and_grad
from ._convert import as_experiments
from ._data import IOData
from ._drn import DRN
from ._loss import as_dataset, check_data, check_drn, prepare, raw_sequences, stack
from ._records_in import is_records, model_records, record_windows
from ._rtrl import SENSITIVITIES, rtrl_loss_and_flat_grad, rtrl_scan
from ._rtrl_lanes import (
    default_workers,
    in_workers,
    kernel_split,
    lanes_loss_and_flat_grad,
    native_choice,
    supported,
)
from ._validate import check_choice, check_finite, check_positive_int

GRADIENT_METHODS = ("rtrl", "vjp", "jvp", "bptt")
JACOBIAN = ("rtrl", "vjp", "jvp")  # the forward-in-time ways; reverse mode has no Jacobian here
# RTRL variants by the way they get the per-step derivatives (see jaxdrn._rtrl).
SENSITIVITY = {"rtrl": "structured", "vjp": "vjp", "jvp": "jvp", "bptt": "structured"}
# Members per chunk of the lane layout: (P, chunk) sensitivity arrays that stay in L1/L2 (tuned
# on the 2-core benchmark machine, m = 10).
LANE_CHUNK = 128
# Rings of h time steps per loop iteration (see jaxdrn._rtrl_lanes): one ring already removes the
# per-step copies of the sensitivity history; more made no step faster.
LANE_UNROLL = 1
# Network-steps (members x samples) a host thread's part of an ensemble gets at least.
MIN_PART_STEPS = 1_000_000


def flat_loss_and_grad(model: DRN, data, method: str):
    """F and the flat gradient dF/dx for prepared (stacked) data; used by the trainers.

    **Arguments:**

    - `model`: the DRN.
    - `data`: a `SeqData` with a leading experiment axis.
    - `method`: `"rtrl"` (RTRL, hand-derived explicit derivatives), `"vjp"` (RTRL, explicit
        derivatives by one reverse pass per step), `"jvp"` (RTRL with `jax.jvp` forward tangents)
        or `"bptt"`.

    **Returns:**

    (F, gradient (P,)) over the flat x of `ravel_pytree(model)`.
    """
    if method == "bptt":
        f, g = bptt_loss_and_grad(model, data)
        return f, ravel_pytree(g)[0]
    return rtrl_loss_and_flat_grad(model, data, sensitivity=SENSITIVITY[method])


@eqx.filter_jit
def _loss_and_grad(model, u, y, u_init, y_init, method):
    unravel = ravel_pytree(model)[1]
    if method == "bptt":  # reverse mode stores the rollout anyway: O(Q) memory is inherent
        data = as_dataset(model, u, y, u_init=u_init, y_init=y_init)
        f, g = flat_loss_and_grad(model, data, method)
        return f, unravel(g)
    # RTRL streams the raw data (delayed and scaled per step), one scan per experiment: no
    # O(Q) temporaries, so the compiled gradient's memory does not grow with Q (eq. 14)
    f, g = 0.0, 0.0
    for seq in raw_sequences(model, u, y, u_init=u_init, y_init=y_init):
        fs, gs = rtrl_scan(model, seq, want="grad", sensitivity=SENSITIVITY[method])
        f, g = f + fs, g + gs
    return f, unravel(g)


def block_size(k: int, block: int) -> int:
    """The largest divisor of k that is <= block, or 0 when blocking is not worth doing.

    **Arguments:**

    - `k`: number of members.
    - `block`: wanted block size.

    **Returns:**

    The block size to use (0: one vmap over all k).
    """
    if k <= block:
        return 0
    b = max(d for d in range(1, block + 1) if k % d == 0)
    return b if 4 * b >= block else 0


def blocked_vmap(fn, k: int, block: int):
    """`vmap(fn)` over a leading axis of size k, run as `lax.map` over blocks of vmapped members.

    One vmap over thousands of networks makes every scan step stream the whole batched state
    through memory; blocks of a few hundred keep it in cache (several times faster on a CPU).

    **Arguments:**

    - `fn`: function of one member's arguments (all arguments carry the member axis).
    - `k`: number of members.
    - `block`: wanted block size (see `block_size`).

    **Returns:**

    A function of the batched arguments.
    """
    members = jax.vmap(fn)
    b = block_size(k, block)
    if not b:
        return members

    def run(*args):
        split = lambda a: a.reshape((k // b, b) + a.shape[1:])
        out = jax.lax.map(lambda xs: members(*xs), jax.tree_util.tree_map(split, args))
        return jax.tree_util.tree_map(lambda a: a.reshape((k,) + a.shape[2:]), out)

    return run


@eqx.filter_jit
def _ensemble_loss_and_grad(
    models, u, y, method, block, lanes, unroll, inits=None, native=False, threads=1, reverse=False
):  # fmt: skip
    # `inits`: per experiment (u_init, y_init) (records' initial windows), else zeros;
    # `threads`: the native kernel's (static: a new count compiles anew); `reverse`: the native
    # kernel's reverse mode (gradient="bptt")
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    if lanes:
        if inits is None:
            seqs = raw_sequences(template, u, y)
        else:
            seqs = [s for (ui, yi), a, b in zip(inits, u, y, strict=True)
                    for s in raw_sequences(template, a, b, u_init=ui, y_init=yi)]  # fmt: skip
        f, g = lanes_loss_and_flat_grad(
            models, seqs, chunk=lanes, unroll=unroll, native=native, native_threads=threads,
            reverse=reverse,
        )  # fmt: skip
        return f, jax.vmap(ravel_pytree(template)[1])(g)
    if inits is None:
        data = as_dataset(template, u, y)
    else:
        data = stack([prepare(template, a, b, u_init=ui, y_init=yi)
                      for (ui, yi), a, b in zip(inits, u, y, strict=True)])  # fmt: skip
    unravel = ravel_pytree(template)[1]
    xs = jax.vmap(lambda m: ravel_pytree(m)[0])(models)
    one = lambda x: flat_loss_and_grad(unravel(x), data, method)
    f, g = blocked_vmap(one, xs.shape[0], block)(xs)
    return f, jax.vmap(unravel)(g)


def derivative_choice(gradient, alias: str, alias_value, choices=GRADIENT_METHODS) -> str:
    """The derivative chosen by `gradient=` or by its older name (`method=`, `sensitivity=`).

    **Arguments:**

    - `gradient`: the value of `gradient=` (None: not given).
    - `alias`: the older keyword's name.
    - `alias_value`: its value (None: not given).
    - `choices`: the accepted values.

    **Returns:**

    The choice (default `"rtrl"`); raises TypeError when both keywords are given.
    """
    if alias_value is not None:
        if gradient is not None:
            raise TypeError(f"give `gradient` only; `{alias}` is its older name.")
        return check_choice(alias, alias_value, choices)
    return check_choice("gradient", "rtrl" if gradient is None else gradient, choices)


def ensemble_loss_and_grad(
    models: DRN,
    u,
    y=None,
    *,
    gradient: str | None = None,
    method: str | None = None,
    block: int = 256,
    lanes: bool = True,
    chunk: int = LANE_CHUNK,
    unroll: int = LANE_UNROLL,
    workers: int | None = None,
    native: bool | None = None,
    native_threads: int | None = None,
):
    """F and its gradient for K networks on the same data, blocked for speed (see `blocked_vmap`).

    Equal to `vmap(loss_and_grad)` over the members (to rounding), and much faster for large K on
    a CPU. With `gradient="rtrl"` and single-output networks the members are laid along the last
    (lane) axis and eq. (14) is written out in closed form (`jaxdrn._rtrl_lanes`). With
    `gradient="bptt"`, single-output networks and the native kernel (`native`), the members run
    in the kernel's lanes by reverse mode: the rollout kept on a tape, then the adjoint
    recursion backwards (the same F, the gradient to rounding, faster than eq. 14's lanes on a
    CPU; its memory grows with the record: `jaxdrn._native.reverse_tape_bytes` per kernel
    thread, 1.7 MB at Q = 1000, m = 10, two feedback delays). Otherwise the one-network
    gradient is vmapped in blocks.

    **Arguments:**

    - `models`: DRNs stacked on a leading axis (`jaxdrn.init_ensemble`).
    - `u`, `y`: inputs and targets as for `loss_and_grad`: arrays, or an `IOData` (or a list of
        them) as `u` with `y` left out, each record rolled out from its own initial window.
    - `gradient`: as for `loss_and_grad` (`method` is its older name).
    - `block`: members vmapped together (blocked-vmap path).
    - `lanes`: use the lane layout where it applies (`False`: always the blocked vmap).
    - `chunk`: members per chunk of the lane layout (any K; the last chunk is padded).
    - `unroll`: rings of h = max feedback delay time steps per loop iteration (lane layout).
    - `workers`: lane layout only: parts of the members computed at once, each dispatched from
        its own host thread. Default: for the native kernel 1 (one call, split over the
        kernel's own threads); for the XLA lane pass one per CPU core on a CPU, 1 on a GPU.
        Inside `jit`, or with parts of fewer than about 1e6 network-steps, the members run as
        one call.
    - `native`: lane layout only: run it in the native CPU kernel (`jaxdrn._native`: C++ built
        on first use, the same F and gradient to rounding, faster). None (default): where it
        works, unless the environment variable `JAXDRN_NATIVE=0`; False: the XLA lane pass
        (`gradient="bptt"`: the blocked vmap); True: the kernel or an error.
    - `native_threads`: native kernel only: threads one call splits its member blocks over.
        Default: the cores the process may use (`JAXDRN_NATIVE_THREADS` overrides), divided
        by `workers` when that is given. Host parts times kernel threads may not exceed the
        cores when both are above 1 (ValueError): that would oversubscribe them.

    **Returns:**

    (F of shape (K,), gradients as a DRN with a leading axis K).
    """
    method = derivative_choice(gradient, "method", method)
    check_positive_int("block", block)
    check_positive_int("chunk", chunk)
    check_positive_int("unroll", unroll)
    check_drn(models, batched=True, name="models")
    if workers is not None:
        workers = check_positive_int("workers", workers)
    if native_threads is not None:
        native_threads = check_positive_int("native_threads", native_threads)
    lane_layout = lanes and method in ("rtrl", "bptt") and supported(models)
    # the configuration only (static fields, per-member shapes and dtypes): slicing member 0 out
    # of every array was five dispatches, 1.4 ms a call (1.7 % of a K = 4096 gradient)
    shapes = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype) if eqx.is_array(a) else a, models
    )
    # chosen here, not in the jitted pass, so that JAXDRN_NATIVE counts at every call
    native = lane_layout and native_choice(shapes, shapes.w1.dtype, native)
    # BPTT in lanes is the native kernel's reverse mode; without the kernel it keeps the
    # blocked vmap of the one-network reverse pass
    reverse = method == "bptt" and native
    fast = chunk if lane_layout and (method == "rtrl" or reverse) else 0
    if native:
        workers, threads = kernel_split(workers, native_threads)
    else:
        workers, threads = default_workers() if workers is None else workers, 1
    records = None
    if is_records(u):  # the records' windows are normalised with member 0's scaling
        template = jax.tree_util.tree_map(lambda a: a[0], models)
        records = model_records(template, u, y)
    inits = None
    if records is not None:
        win = record_windows(template, records)
        inits = [(w[0], w[1]) for w in win]
        u, y = [w[2] for w in win], [w[3] for w in win]
    else:
        if y is None:
            raise TypeError("`y` is missing: give `u` and `y` arrays, or an IOData as `u`.")
        u, y = _convert_data(models, u, y)
        check_data(u, y)
    run = lambda mm: _ensemble_loss_and_grad(
        mm, u, y, method, block, fast, unroll, inits, native, threads, reverse
    )
    if not fast:  # only the lane pass is split: see in_workers on programs with parallel ops
        return run(models)
    # a part worth a thread: a full lane chunk and ~1e6 network-steps (tens of ms), against
    # the split's own cost (a few dispatches, ~1 ms)
    steps = sum(a.shape[0] for a in (u if isinstance(u, (list, tuple)) else [u]))
    return in_workers(
        run, models, workers, min_part=max(min(chunk, block), -(-MIN_PART_STEPS // steps))
    )


def _convert_data(model, u, y):
    # array-likes (pandas, array.array, ...) to arrays before the jitted code sees them (it would
    # take them for static arguments), refusing complex/masked data and model-dtype overflow
    dtype = model.w1.dtype
    return as_experiments(u, label="u", dtype=dtype), as_experiments(y, label="y", dtype=dtype)


def loss_and_grad(
    model: DRN, u, y=None, *, gradient: str | None = None, u_init=None, y_init=None, method=None
):
    """F of eq. (12) (closed-loop sum of squared errors) and its gradient, shaped like the model.

    **Arguments:**

    - `model`: the DRN.
    - `u`, `y`: inputs and targets; one array each, or lists/tuples of arrays for several
        experiments (F is then summed over them). Or `u` is an `IOData` or a list of them and
        `y` is left out: each record starts from its initial window (its first h samples, as
        in `predict`) and F sums over the rest of every record.
    - `gradient`: `"rtrl"` (the default: eqs. 13-14 forward in time with hand-derived explicit
        derivatives), `"vjp"` (RTRL, explicit derivatives by one reverse pass per step), `"jvp"`
        (RTRL with `jax.jvp` forward tangents) or `"bptt"` (reverse mode through the scan).
    - `u_init`, `y_init`: initial histories as in `DRN.__call__` (default zeros; not with
        `IOData`, whose windows give them).
    - `method`: the older name of `gradient`.

    **Returns:**

    (F, gradient as a `DRN` whose arrays are dF/d(weight)).
    """
    method = derivative_choice(gradient, "method", method)
    check_drn(model)
    records = model_records(model, u, y)
    if records is not None:
        if u_init is not None or y_init is not None:
            raise TypeError(
                "`u_init`/`y_init` cannot be given with IOData: each record's first samples "
                "are its initial window."
            )
        f, g = 0.0, None
        # F of eq. (12) sums over the records, each from its own window
        for u_init, y_init, ur, yr in record_windows(model, records):
            fr, gr = _loss_and_grad(model, ur, yr, u_init, y_init, method)
            f = f + fr
            g = gr if g is None else jax.tree_util.tree_map(jnp.add, g, gr)
        return f, g
    if y is None:
        raise TypeError("`y` is missing: give `u` and `y` arrays, or an IOData as `u`.")
    u, y = _convert_data(model, u, y)
    check_data(u, y)
    check_finite("u_init", u_init)  # traced inside the jit below, so checked here
    check_finite("y_init", y_init)
    return _loss_and_grad(model, u, y, u_init, y_init, method)


@eqx.filter_jit
def _jacobian(model, u, u_init, y_init, sensitivity):
    y = (
        [jnp.zeros(a.shape[:1] + (model.n_out,)) for a in u]
        if isinstance(u, (list, tuple))
        else None
    )
    if y is None:
        y = jnp.zeros(jnp.shape(u)[:1] + (model.n_out,))
    data = as_dataset(model, u, y, u_init=u_init, y_init=y_init)
    rows = [
        rtrl_scan(model, _index(data, i), want="jac", sensitivity=sensitivity)[1]
        for i in range(data.z_in.shape[0])
    ]
    return rows


def _index(data, i):
    return jax.tree_util.tree_map(lambda a: a[i], data)


def jacobian(
    model: DRN, u, *, gradient: str | None = None, u_init=None, y_init=None, sensitivity=None
):
    """The dynamic Jacobian dc(t)/dx of the closed-loop outputs, by the RTRL pass of eq. (14).

    **Arguments:**

    - `model`: the DRN.
    - `u`: inputs, one array (or a list of arrays: one Jacobian each); or an `IOData` (or a
        list of them: one Jacobian each), whose first h samples are the initial window (not
        given with `u_init`/`y_init`), the rows then being its samples h, h + 1, ...
    - `gradient`: how the explicit derivatives of each step are found, as for `loss_and_grad`:
        `"rtrl"` (the default; hand-derived), `"vjp"` or `"jvp"` (`"bptt"` has no Jacobian).
    - `u_init`, `y_init`: initial histories as in `DRN.__call__`.
    - `sensitivity`: the older name of `gradient`, with `"structured"` for `"rtrl"`.

    **Returns:**

    (Q, P) for one output, (Q, n_out, P) otherwise (a list of those for a list `u`);
    the columns follow `jax.flatten_util.ravel_pytree(model)[0]`.
    """
    if sensitivity is None:
        sensitivity = SENSITIVITY[derivative_choice(gradient, "sensitivity", None, JACOBIAN)]
    else:
        sensitivity = derivative_choice(gradient, "sensitivity", sensitivity, SENSITIVITIES)
    check_drn(model)
    records = model_records(model, u)
    if records is not None:
        if u_init is not None or y_init is not None:
            raise TypeError(
                "`u_init`/`y_init` cannot be given with IOData: each record's first samples "
                "are its initial window."
            )
        rows = [
            _jacobian(model, ur, ui, yi, sensitivity)[0]
            for ui, yi, ur, _ in record_windows(model, records)
        ]
        rows = [r[:, 0, :] for r in rows] if model.n_out == 1 else rows
        return rows[0] if isinstance(u, IOData) else rows
    u, _ = _convert_data(model, u, None)
    check_data(u)
    check_finite("u_init", u_init)
    check_finite("y_init", y_init)
    rows = _jacobian(model, u, u_init, y_init, sensitivity)
    if model.n_out == 1:
        rows = [r[:, 0, :] for r in rows]
    return rows if isinstance(u, (list, tuple)) else rows[0]
