"""RTRL for an ensemble of same-configuration single-output DRNs, the member axis last.

`vmap` of the one-network scan (`jaxdrn._rtrl.rtrl_scan`) puts the member axis first, so every
step is a batch of tiny (P,)-vector ops that XLA:CPU cannot vectorise across members. Here the
members of a chunk are the last (lane) axis of every array and eq. (14) is written out in closed
form with the explicit derivatives of eqs. (9)-(11), delta = w2 (1 - y^2):
de c/dw1 = delta (x) z_in, de c/dw3 = delta (x) z_fb, de c/db1 = delta, de c/dw2 = y,
de c/db2 = 1 and de c/dc(t-k) = sum_j delta_j w3[j, k]. Every step is then a few elementwise
loops over (P, chunk) arrays that stay in cache; `lax.map` runs the chunks one after another.

The same pass gives three results (`want`): F and its gradient (eq. 13), the Gauss-Newton terms
J^T W J and J^T W r of Levenberg-Marquardt, or F alone (LM's trial points). For J^T W J the
sensitivity rows of one loop iteration are stacked and multiplied in one matrix product per
iteration, instead of one (P, P) outer product per step; the (Q, P) Jacobian never exists.

Where the time goes (m = 10, chunks of 128, one core of the 2-core benchmark machine; measured
by `kernel_parts` in benchmarks/limits.py, CPU time on a shared machine): of 58 ns per
network-step in float64, the rollout alone (the same loop without sensitivities) takes 29, of
which its ten tanh take 17 (XLA's tanh was the fastest of the forms tried: 1.7 ns an element,
against 6 for 1 - 2 / (exp(2n) + 1)); eq. (14)'s update and eq. (13) take the other 29 ns,
streaming five (P, 128) passes (2440 B) at about 80 GB/s, some 77 % of an in-loop streaming
update's rate. In float32: 28 ns, of which rollout 11.5 (tanh 6), update 16.6. So with the
rollout and the update in separate fused loops, as XLA makes them, one core can do no better
than tanh plus streaming, about 40 ns (25 M network-steps/s) in float64 and 19 ns (54 M/s) in
float32. The fixed cost of XLA:CPU's 17 kernels a loop iteration (two steps) is included in
those times: about 0.021 us a kernel, some 1.4 ns a network-step (quiet run of `kernel_parts`;
one reduction for c and eq. (14)'s coefficients instead of three, two kernels fewer, made the
pass 1-2 % faster). Tried
and slower (measured, not kept): sums over the hidden units written as adds (XLA then
recomputed the tanh inside every (P, B) loop: 2.5x slower); a period form that reads each
(P, B) array once per p steps (eq. 14's coefficients are scalars per member, so s(t0 + j) is a
combination of the slots handed in and the explicit terms; but XLA:CPU recomputed the scalar
recursions per row, then ran three times as many small kernels: 0.3x); two or more rings per
loop iteration (`unroll`: 0.7x); chunks of 32, 64 or 256 lanes.

One compiled call of the XLA pass runs on one core: to use several, `in_workers` splits the
members into parts dispatched from host threads, one per core. `groups` > 1 (independent loops
in one program) is kept for experiments; XLA:CPU ran them one after another (jax 0.10.2).

On a CPU, every `want` runs by default in a native kernel instead
(`jaxdrn._native`, lanes.cc: an XLA FFI custom call built on first use), the XLA pass being its
reference and fallback. There a block of 16 members (float64; 32 in float32: four AVX2
registers) runs all Q steps with its whole state (outputs, the h x P ring, the gradient) in L1,
so eq. (14)'s update no longer streams through memory: it costs its loads, stores and FMAs, and
the rollout its tanh (the kernel's own, an expm1 by an economised Taylor series and one
division, within 5 ulp; XLA's is within 7). F and the gradient agree with this pass to rounding
(about 1e-15 relative in float64, tests/test_native.py). Measured side by side on the shared
2-core machine (one core, K = 256-1024, Q = 1000, CPU ns per network-step, under load): 45-50
against 58-83 in float64, 19-21 against 27-41 in float32. Not kept there: a tile of 8 steps per
pass over the sensitivity rows (each row's recursion in registers: 52 against 48 ns, compiled 4x
longer), one register per block (latency-bound rollout: 32 against 26 ns), blocks as 512-bit GCC
vectors on AVX2 (partly scalarised: 4.4x slower), one division for two tanh (2x slower as
compiled), the coefficients copied to local arrays (kept on the stack: 63 against 41 ns),
Horner's rule for tanh's polynomial (43-45 against 41-44 ns: its longer chain), a float32
reciprocal estimate and Newton step instead of the division (rollout 10.5-11.3 against 8.8-9.2
ns), two steps per pass over the rows for delays (1, 2) (40.0 against 40.1 ns: the update is not
bound by its loads and stores). Counted by callgrind (instructions of `run_block`, K = 16, Q =
400, m = 10): 331 a network-step in float64 (rollout alone 167), 155 in float32 (72); the ring
slots by phase counters instead of a modulo per delay and step (integer divisions), the input
copied before its rows (no reload per register) and one polynomial term fewer in tanh
(Chebyshev-economised) made it 324 (165) and 154 (73), timed within the noise of the shared
machine (115 against 116 CPU ns a step, float64, under load 9). Also not kept: 6 or 8 registers
a block (float64 127-131 against 115-117 ns: the state no longer fits L1).

For `want="gn"` (an ensemble's Levenberg-Marquardt epochs) the kernel keeps 16 steps of
sensitivity rows, times sqrt(w), and adds them to J^T W J's upper triangle in register tiles of
3 x 4 entries (3 + 4 loads feed 12 FMAs; the (P, P) accumulator is loaded and stored once per 16
steps instead of once per step). Measured (2 cores, Q = 1000, m = 10, 2026-12-22, medians of 5):
float64 K = 256 / 1024 / 4096 8.1 / 8.4 / 7.8 M network-steps/s against 2.6 for the vmapped
one-step scan (blocks of 64), float32 16.2 / 16.9 / 15.9 against 3.6-4.0. Tiles of 4 x 3 ran
the same, 2 x 6 at 0.4x; 8 or 32 steps a flush within 10 %. Loading one column register at a
time (12 sums + 3 rows + 1 column: the 16 AVX2 registers, no spills) instead of all four made
the tiles 1.2-1.6x faster (three alternated runs, K = 1024, 2 threads: 8.3 / 9.3 / 10.8 against
6.9 / 6.8 / 8.1 M network-steps/s, a noisy machine); a step-major layout of the kept rows
changed nothing.

The kernel uses the cores itself: one call splits its member blocks over `native_threads()`
threads (default one per core the process may use), so the callers (`ensemble_loss_and_grad`,
`fit_ensemble`) make one call where the XLA pass needs `in_workers`' host threads, and never
both at once. The count is an attribute of the compiled custom call, so every compiled function
that runs the kernel takes it as a static argument (`kernel_threads` hands it to the lane hooks
while they are traced).
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from . import _native
from ._drn import DRN
from ._loss import RawSeq, SeqData
from ._validate import check_positive_int

WANTS = ("grad", "gn", "loss")
# Threads the native kernel splits one call's member blocks over; None: `JAXDRN_NATIVE_THREADS`
# if set, else one per core the process may use (see `native_threads`).
NATIVE_THREADS: int | None = None
# The thread count a compiled function that is being traced hands to the lane passes in it
# (`kernel_threads`); None outside such a function.
_TRACE_THREADS: contextvars.ContextVar = contextvars.ContextVar("jaxdrn_kernel_threads",
                                                                default=None)  # fmt: skip


def supported(models: DRN) -> bool:
    """Whether the lane layout handles this configuration (one output; any inputs and delays)."""
    return models.n_out == 1


def default_groups() -> int:
    """CPU cores the process may use on a CPU backend (1 elsewhere)."""
    if jax.default_backend() != "cpu":
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, int(cores or 1))


def native_threads(threads: int | None = None) -> int:
    """The threads one native kernel call splits its member blocks over.

    **Arguments:**

    - `threads`: an explicit count; None: `NATIVE_THREADS` if set, else the environment
        variable `JAXDRN_NATIVE_THREADS` if set, else one per CPU core the process may use
        (`len(os.sched_getaffinity(0))`, `default_groups`).

    **Returns:**

    A positive int; an error naming its source for anything else.
    """
    name = "native_threads"
    if threads is None and NATIVE_THREADS is not None:
        threads, name = NATIVE_THREADS, "NATIVE_THREADS"
    if threads is None:
        text = os.environ.get("JAXDRN_NATIVE_THREADS", "").strip()
        if not text:
            return default_groups()
        if not text.isdigit():
            raise ValueError(f"JAXDRN_NATIVE_THREADS must be a positive integer; got {text!r}.")
        threads, name = int(text), "JAXDRN_NATIVE_THREADS"
    return check_positive_int(name, threads)


def kernel_split(workers: int | None, threads: int | None) -> tuple[int, int]:
    """(host parts, native kernel threads per part) for the native lane kernel.

    **Arguments:**

    - `workers`: host parts asked for (None: one part).
    - `threads`: kernel threads asked for (None: `native_threads()`, divided by the parts).

    **Returns:**

    The two counts; ValueError where more than one part with more than one kernel thread each
    would run more threads than the process has cores.
    """
    parts = 1 if workers is None else workers
    if threads is None:
        threads = max(1, native_threads() // parts) if parts > 1 else native_threads()
    cores = default_groups()
    if parts > 1 and threads > 1 and parts * threads > cores:
        raise ValueError(
            f"`workers` = {parts} host parts with `native_threads` = {threads} kernel threads "
            f"each would run {parts * threads} threads on {cores} cores; give one of them."
        )
    return parts, threads


@contextlib.contextmanager
def kernel_threads(threads: int):
    """While a compiled function is traced: the lane passes in it call the kernel with `threads`.

    The function must take `threads` as a static argument (so a new count compiles anew rather
    than reusing a trace made with the old one), and enter this context in its body.
    """
    token = _TRACE_THREADS.set(int(threads))
    try:
        yield
    finally:
        _TRACE_THREADS.reset(token)


def default_workers() -> int:
    """Host threads that dispatch parts of an ensemble at once: one per CPU core on a CPU, else 1.

    For the XLA lane pass; the native kernel splits one call over its own threads instead
    (`native_threads`).

    XLA:CPU runs one compiled call's loop on one thread, and it did not run independent loops of
    one program on different cores (measured with jax 0.10.2: `groups` > 1 kept to one thread),
    but calls dispatched from different host threads run on different cores. On a GPU one call
    with all members in its lanes is the right layout.
    """
    return default_groups()


_POOL: dict = {}
_POOL_LOCK = threading.Lock()


def _pool(n: int) -> ThreadPoolExecutor:
    with _POOL_LOCK:
        if n not in _POOL:
            _POOL[n] = ThreadPoolExecutor(n, thread_name_prefix="jaxdrn-worker")
        return _POOL[n]


def in_workers(fn, tree, workers: int, *, min_part: int = 1):
    """`fn(tree)` computed as `fn` of `workers` equal parts of the leading (member) axis.

    Each part is dispatched and waited for in its own host thread (JAX releases the GIL while a
    compiled call runs), and the results are concatenated on the leading axis. The members are
    padded with copies of the last one to a multiple of `workers`, so all parts have one shape
    (one compilation); the copies are cut off again. Inside a trace (traced leaves), with one
    worker, or with fewer than `min_part` members per part, `fn(tree)` runs as one call.

    Only for programs of fused elementwise loops and reductions, like the lane gradient pass:
    a Levenberg-Marquardt chunk of `fit_ensemble` split in two this way hung with every thread
    asleep (measured, jax 0.10.2), most likely because the parts' calls run on XLA:CPU's
    intra-op pool and an operation that waits for that pool (a large dot, batched Cholesky
    solves) then waits for a thread that never frees.

    **Arguments:**

    - `fn`: a function of a PyTree whose leaves share a leading member axis, returning such a
        PyTree; members must not interact (each result row depends on its own member only).
    - `tree`: the members.
    - `workers`: the number of parts (host threads).
    - `min_part`: the fewest members worth a part of their own.

    **Returns:**

    What `fn(tree)` returns.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    k = int(leaves[0].shape[0])
    w = min(int(workers), k // max(int(min_part), 1))
    if w <= 1 or any(isinstance(a, jax.core.Tracer) for a in leaves):
        return fn(tree)
    size = -(-k // w)
    futures = [
        _pool(w).submit(lambda p: jax.block_until_ready(fn(p)), p) for p in _parts(tree, w, size)
    ]
    return _joined([f.result() for f in futures], k)


@eqx.filter_jit
def _parts(tree, w: int, size: int):
    """`tree` padded with copies of its last member to w * size members, in w parts (one call)."""
    k = jax.tree_util.tree_leaves(tree)[0].shape[0]
    pad = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], w * size - k, axis=0)])
    tree = jax.tree_util.tree_map(pad, tree) if w * size > k else tree
    return [
        jax.tree_util.tree_map(lambda a, i=i: a[i * size : (i + 1) * size], tree) for i in range(w)
    ]


@eqx.filter_jit
def _joined(outs, k: int):
    """The parts' results concatenated on the leading axis, cut to the first k (one call)."""
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a)[:k], *outs)


def _reader(template: DRN, seq: RawSeq | SeqData, dtype):
    """What one step reads: (initial input history, per-step arrays, read(phist, xs_t)).

    `read` returns (new input history, z_in(t) (di,), normalised target (), weight ()). A
    `RawSeq` is delayed and scaled step by step (nothing of length Q is built); a `SeqData` is
    read as prepared, with its per-sample weights (zero on padding).
    """
    if isinstance(seq, SeqData):
        read = lambda phist, xs: ((), xs[0].astype(dtype), xs[1][0], xs[2][0])
        return (), (seq.z_in, seq.yn.astype(dtype), seq.w.astype(dtype)), read
    wgt = _target_weight(template)

    def read(phist, xs):
        pt = template._scale_in(xs[0].astype(dtype))  # (n_in,), shared by all members
        z_in = jnp.concatenate([pt if d == 0 else phist[d - 1] for d in template.input_delays])
        hist = (pt,) + phist[:-1] if phist else ()
        return hist, z_in, template._unscale_out(xs[1].astype(dtype))[0], wgt

    return tuple(seq.p0[k] for k in range(seq.p0.shape[0])), (seq.u, seq.y), read


def native_choice(template: DRN, dtype, native: bool | None = None) -> bool:
    """Whether the lane pass of this configuration runs the native kernel (every `want`).

    **Arguments:**

    - `template`: a DRN of the configuration.
    - `dtype`: the parameters' dtype.
    - `native`: None: where usable, as `JAXDRN_NATIVE` says (`jaxdrn._native.usable`); False:
        never; True: always (RuntimeError where it cannot run).

    **Returns:**

    The choice. It is made when a computation is traced, so a jitted function keeps it.
    """
    if native is False:
        return False
    fits = len(template.feedback_delays) > 0
    if native is None:
        return _native.usable(dtype, fits)
    if not (fits and _native.library() is not None):
        raise RuntimeError("`native=True` but the native lane kernel cannot run this case.")
    return True


def _streams(template: DRN, seq: RawSeq | SeqData, dtype):
    """What the native kernel reads of one experiment: (z_in (Q, di), yn (Q,), w (Q,), c0 (h,)).

    The same quantities `_reader` hands the XLA pass step by step, built for all Q at once
    (O(Q di) memory, the size of the data itself).
    """
    if isinstance(seq, SeqData):
        return seq.z_in.astype(dtype), seq.yn[:, 0], seq.w[:, 0], seq.c0[:, 0]
    z_in = template.delayed_inputs(template.normalise_input(seq.u.astype(dtype)), seq.p0)
    yn = template.normalise_output(seq.y.astype(dtype))[:, 0]
    return z_in, yn, jnp.full((z_in.shape[0],), _target_weight(template), dtype), seq.c0[:, 0]


def _target_weight(template: DRN) -> float:
    """The weight of a squared normalised error: eq. (12) counts it in physical units."""
    out_sc = template.output_scaling
    return 1.0 if out_sc is None else float(out_sc[1][0]) ** 2


def _chunk_pass(template: DRN, xc, seqs: list, unroll: int, want: str):
    """One chunk of B members, flat weights xc (P, B): F (B,) and, by `want`, the derivatives.

    **Returns:** `(F,)`, `(F, dF/dx (P, B))` or `(F, J^T W J (B, P, P), J^T W r (P, B))`.
    """
    m, di, df = template.hidden, template.w1.shape[1], template.w3.shape[1]
    dtype = xc.dtype
    # rows of x in ravel_pytree order: w1 (m, di), w3 (m, df), b1, w2, b2 (row-major)
    o1, o3, ob = m * di, m * (di + df), m * (di + df + 1)
    w1 = xc[:o1].reshape(m, di, -1)
    w3 = xc[o1:o3].reshape(m, df, -1)
    b1, w2, b2 = xc[o3:ob], xc[ob : ob + m], xc[ob + m]
    b = xc.shape[1]
    p = xc.shape[0]
    h = template.max_feedback_delay
    delays = template.feedback_delays
    sens = want != "loss"

    # The sensitivities dc(t-k)/dx live in a ring of h slots, s(t) in slot t mod h. Rotating a
    # tuple history instead makes XLA copy every (P, B) slot each step (the while loop's carry
    # positions change); with the ring, each slot is overwritten in place by the step that
    # reads it last. So one loop iteration runs `period` steps (a multiple of h) with the slot
    # roles fixed at trace time.
    period = h * unroll

    def step(carry, xs_t, phase, read):
        """One time step; returns the new carry and (s(t), w(t)): a row of J and its weight."""
        phist, chist, slots, acc = carry
        phist, z_in, yn, wgt = read(phist, xs_t)
        z_fb = [chist[d - 1] for d in delays]  # (B,) each
        n = b1 + sum(w1[:, i] * z_in[i] for i in range(di))  # eq. (11)
        n = n + sum(w3[:, k] * z_fb[k] for k in range(df))
        y = jnp.tanh(n)  # eq. (10)
        delta = w2 * (1.0 - y * y)  # (m, B)
        if sens:
            # c of eq. (9) and eq. (14)'s coefficients de c/dc(t - d_k) = sum_j delta_j w3[j, k]
            # as one reduction: one kernel a step instead of 1 + df (measured 1-2 % faster)
            red = jnp.sum(jnp.stack([w2 * y] + [delta * w3[:, k] for k in range(df)]), axis=1)
            c, coef = red[0] + b2, [red[1 + k] for k in range(df)]
        else:
            c = jnp.sum(w2 * y, axis=0) + b2  # eq. (9)
        r = c - yn
        new = (phist, (c,) + chist[:-1])
        if not sens:
            return new + (slots, (acc[0] + wgt * r * r,)), (None, None)
        ex = jnp.concatenate(
            [
                (delta[:, None] * z_in[None, :, None]).reshape(m * di, b),
                (delta[:, None] * jnp.stack(z_fb)[None]).reshape(m * df, b),
                delta,
                y,
                jnp.ones((1, b), dtype),
            ]
        )
        s = ex
        for k, d in enumerate(delays):  # eq. (14)
            s = s + coef[k] * slots[(phase - d) % h]
        slots = slots[:phase] + (s,) + slots[phase + 1 :]  # s(t - h) is no longer needed
        wr = wgt * r
        if want == "grad":
            acc = (acc[0] + wr * r, acc[1] + (2.0 * wr) * s)  # eq. (13)
        else:  # J^T W r here; J^T W J per block of steps in `flush`
            acc = (acc[0] + wr * r, acc[1], acc[2] + wr * s)
        return new + (slots, acc), (s, wgt)

    def flush(acc, rows, weights):
        """Add sum_t w s(t) s(t)^T over a block of steps to J^T W J, as one matrix product."""
        if want != "gn" or not rows:
            return acc
        # members as the batch of one matrix product per block: (B, T, P)^T (B, T, P); on a
        # GPU a batched GEMM, on a CPU no faster than the per-member outer products (measured)
        blk = jnp.stack(rows).transpose(2, 0, 1)  # (B, T, P)
        wblk = blk * jnp.reshape(jnp.stack([jnp.asarray(w, dtype) for w in weights]), (1, -1, 1))
        return (acc[0], acc[1] + jnp.einsum("btp,btq->bpq", blk, wblk), acc[2])

    def run(carry, xs, phases, read):
        rows, weights = [], []
        for j, ph in enumerate(phases):
            xs_j = jax.tree_util.tree_map(lambda a, j=j: a[j], xs)
            carry, (s, w) = step(carry, xs_j, ph, read)
            rows.append(s)
            weights.append(w)
        phist, chist, slots, acc = carry
        return phist, chist, slots, flush(acc, rows if sens else [], weights)

    def one(seq):
        p0, xs, read = _reader(template, seq, dtype)
        q = xs[0].shape[0]
        n_iter = q // period

        def body(i, carry):
            blk = lambda a: jax.lax.dynamic_slice_in_dim(a, i * period, period)
            return run(carry, jax.tree_util.tree_map(blk, xs), [j % h for j in range(period)], read)

        c0 = tuple(jnp.broadcast_to(seq.c0[k, 0], (b,)) for k in range(h))
        # slot (-k) mod h holds s(-k) = 0: the initial conditions do not depend on x
        s0 = tuple(jnp.zeros((p, b), dtype) for _ in range(h)) if sens else ()
        zeros = jnp.zeros((b,), dtype), jnp.zeros((b, p, p), dtype), jnp.zeros((p, b), dtype)
        acc = {"loss": zeros[:1], "grad": (zeros[0], zeros[2]), "gn": zeros}[want]
        carry = (p0, c0, s0, acc)
        if n_iter:  # an experiment shorter than one period has only the tail below
            carry = jax.lax.fori_loop(0, n_iter, body, carry)
        t0 = n_iter * period  # the last q mod period steps (period | t0)
        tail = jax.tree_util.tree_map(lambda a: a[t0:], xs)
        carry = run(carry, tail, [t % h for t in range(t0, q)], read)
        return carry[3]

    parts = [one(seq) for seq in seqs]
    return tuple(sum(a) for a in zip(*parts, strict=True))


def lanes_pass(
    template: DRN, xs, seqs: list[RawSeq], *, want: str, chunk: int, unroll: int = 1, groups=1,
    native: bool | None = None, native_threads: int | None = None, reverse: bool = False,
):  # fmt: skip
    """F (and its derivatives) for K flat parameter vectors of one configuration, in lanes.

    **Arguments:**
    - `template`: a DRN of the configuration (gives the layout, delays and scaling).
    - `xs`: flat parameters (K, P) in the order of `ravel_pytree(template)`.
    - `seqs`: the experiments (`jaxdrn._loss.raw_sequences`); F is summed over them.
    - `want`: `"grad"` (F, dF/dx), `"gn"` (F, J^T W J, J^T W r; dF/dx = 2 J^T W r) or `"loss"`.
    - `chunk`: members per chunk (the lane width of every step's arrays). K need not be a
      multiple: the last chunk is padded with copies of the last member and cut off again.
    - `unroll`: rings of h = max feedback delay time steps per loop iteration (also the block
      of rows per J^T W J product).
    - `groups`: independent loops the chunks are split into, in one program; `None` for one
      per CPU core (`default_groups`). XLA:CPU ran such loops one after another (measured), so
      1 is the default; `in_workers` is what uses several cores.
    - `native`: run the native CPU kernel (`jaxdrn._native`) instead of the XLA pass. None
      (default): where it is usable (`JAXDRN_NATIVE` decides, see `jaxdrn._native`); False:
      the XLA pass; True: the kernel or an error. `chunk`, `unroll` and `groups` apply to the
      XLA pass only.
    - `native_threads`: threads the kernel splits its member blocks over (default: the count
      of the enclosing `kernel_threads`, else `native_threads()`: one per core). Fixed when the
      pass is traced.
    - `reverse`: with `want="grad"` in the native kernel, dF/dx by reverse mode (the adjoint
      recursion with a tape of the rollout, `jaxdrn._native.lanes_call`) instead of eq. (14):
      the same F, the gradient to rounding, faster, memory growing with the record. The XLA pass
      computes the same numbers by eq. (14).

    **Returns:** `(F (K,),)`, `(F, grads (K, P))` or `(F, JtJ (K, P, P), Jtr (K, P))`.
    """
    if want not in WANTS:
        raise ValueError(f"`want` must be one of {WANTS}; got {want!r}.")
    if reverse and want != "grad":
        raise ValueError(f"`reverse` applies to want='grad' only; got want={want!r}.")
    if native_choice(template, xs.dtype, native):
        streams = [_streams(template, s, xs.dtype) for s in seqs]
        return _native.lanes_call(
            xs, streams, hidden=template.hidden, delays=template.feedback_delays, want=want,
            threads=_kernel_thread_count(native_threads), reverse=reverse,
        )  # fmt: skip
    k, p = xs.shape
    b = min(chunk, k)
    n = -(-k // b)
    groups = default_groups() if groups is None else groups
    g = max(1, min(int(groups), n))
    n = -(-n // g) * g  # whole chunks per group
    if n * b > k:  # copies compute what the last member computes, so they cannot fail
        xs = jnp.concatenate([xs, jnp.repeat(xs[-1:], n * b - k, axis=0)])
    lanes = xs.reshape(g, n // g, b, p).transpose(0, 1, 3, 2)  # (groups, chunks, P, B)
    fn = lambda xc: _chunk_pass(template, xc, seqs, unroll, want)
    # one lax.map per group: the loops share no data, so nothing orders one after the other
    outs = [jax.lax.map(fn, lanes[i]) for i in range(g)]
    out = tuple(jnp.concatenate(a) for a in zip(*outs, strict=True))
    f = out[0].reshape(n * b)[:k]
    if want == "loss":
        return (f,)
    if want == "grad":
        return f, out[1].transpose(0, 2, 1).reshape(n * b, p)[:k]
    return f, out[1].reshape(n * b, p, p)[:k], out[2].transpose(0, 2, 1).reshape(n * b, p)[:k]


def _kernel_thread_count(threads: int | None) -> int:
    if threads is not None:
        return native_threads(threads)
    traced = _TRACE_THREADS.get()
    return native_threads() if traced is None else traced


def lanes_loss_and_flat_grad(
    models: DRN, seqs: list[RawSeq], *, chunk: int, unroll: int = 1, groups=1, native=None,
    native_threads: int | None = None, reverse: bool = False,
):  # fmt: skip
    """F and dF/dx for K stacked single-output DRNs on the same data, in lanes (eq. 14, or the
    native kernel's reverse mode with `reverse`).

    **Arguments:**

    - `models`: DRNs stacked on a leading member axis (one configuration, `n_out == 1`).
    - `seqs`: the experiments (`jaxdrn._loss.raw_sequences`); F is summed over them.
    - `chunk`, `unroll`, `groups`, `native`, `native_threads`, `reverse`: as for `lanes_pass`.

    **Returns:**

    (F (K,), flat gradients (K, P) in the order of `ravel_pytree` of one member).
    """
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    xs = jax.vmap(lambda mm: ravel_pytree(mm)[0])(models)  # (K, P)
    return lanes_pass(
        template, xs, seqs, want="grad", chunk=chunk, unroll=unroll, groups=groups, native=native,
        native_threads=native_threads, reverse=reverse,
    )  # fmt: skip


def _experiments(data: SeqData) -> list[SeqData]:
    """The experiments of a stacked `SeqData` (leading experiment axis) as a list."""
    return [jax.tree_util.tree_map(lambda a, i=i: a[i], data) for i in range(data.z_in.shape[0])]


def member_fn(
    template: DRN, want: str, *, chunk: int, unroll: int = 1, groups=1, single=None,
    min_lanes: int = 1, reverse: bool = False,
):  # fmt: skip
    """A one-member function `(x (P,), data) -> results` whose `vmap` runs all members in lanes.

    For a training loop written for one network and vmapped over an ensemble: unbatched it is
    the one-network pass; under `vmap` over x (data shared by the members) the batching rule
    hands the whole batch to `lanes_pass`, so the vmapped loop gets the lane layout without
    knowing about it. With the data batched too (one dataset per batch entry) the entries run
    one after another. Not differentiable (it returns derivatives).

    **Arguments:**
    - `template`: a single-output DRN of the configuration (`supported`).
    - `want`: as for `lanes_pass`.
    - `chunk`, `unroll`, `groups`: as for `lanes_pass` (used under `vmap`).
    - `single`: the function of (x, data) to use unbatched and with per-member data (the same
      results, e.g. the one-network scan of `jaxdrn._rtrl`); default the lane pass on one lane.
      Only the template's configuration and shapes are used, never its values, so neither it
      nor `single` may close over traced arrays.
    - `min_lanes`: batches of fewer members run `single` vmapped instead of the lanes (one
      lane's rollout, 0.12 ms at Q = 1000, m = 10, is slower than the one-network scan's 0.094;
      LM members on a CPU mesh run one at a time).
    - `reverse`: as for `lanes_pass` (used under `vmap`).

    **Returns:** a function of (x, data) with data a `SeqData` with a leading experiment axis;
    it returns `F`, `(F, grad)` or `(F, JtJ, Jtr)` for one member (grad = dF/dx = 2 Jtr).
    """
    if want not in WANTS:
        raise ValueError(f"`want` must be one of {WANTS}; got {want!r}.")
    if not supported(template):
        raise ValueError("the lane layout needs a single-output DRN (`n_out == 1`).")

    def one_lane(x, data):
        out = lanes_pass(template, x[None], _experiments(data), want=want, chunk=1, unroll=unroll)
        out = tuple(a[0] for a in out)
        return out[0] if want == "loss" else out

    single = one_lane if single is None else single
    fn = jax.custom_batching.custom_vmap(single)

    @fn.def_vmap
    def _rule(axis_size, in_batched, x, data):
        x_batched, data_batched = in_batched
        x = x if x_batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
        if any(jax.tree_util.tree_leaves(data_batched)):
            # one dataset per batch entry (e.g. an outer vmap over data variants, with the
            # members in an inner vmap): one entry after another, so that the inner batching
            # level still meets this rule with its data shared
            data = jax.tree_util.tree_map(
                lambda a, bt: a if bt else jnp.broadcast_to(a, (axis_size,) + a.shape),
                data,
                data_batched,
            )
            out = jax.lax.map(lambda xd: fn(*xd), (x, data))
        elif axis_size < min_lanes:
            out = jax.vmap(single, in_axes=(0, None))(x, data)
        else:
            seqs = _experiments(data)
            out = lanes_pass(
                template, x, seqs, want=want, chunk=chunk, unroll=unroll, groups=groups,
                reverse=reverse,
            )  # fmt: skip
            out = out[0] if want == "loss" else out
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return fn
