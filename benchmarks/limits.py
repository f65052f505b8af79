"""Limits: each headline kernel's throughput next to the machine's peak, and the bound that applies.

Measured in one run, m = 10 (the paper's SISO DRN, P = 61), float64 unless stated:
- the machine's peaks: a matmul (FLOP/s, float64 and float32, all cores) and an in-loop
  streaming update `y += a x` on cache-sized arrays (the bandwidth the lane kernel's per-step
  loops can get), both compiled by XLA in this process;
- `ensemble_loss_and_grad` at K = 4096, Q = 1000 (float64 and float32), in the same run: the
  default (the native kernel, one call whose member blocks its own threads split over the
  cores), the host-thread split it replaced (one part per core, each dispatched from its own
  host thread, one kernel thread each), one call on one thread (the baseline of both), and
  the XLA lane pass (one call; one part per core, its default); network-steps/s by wall time
  (median and best) and per CPU-second, the CPU/wall ratio, and the CPU seconds of each OS
  thread that worked (equal shares: the work ran on two cores; on a loaded machine the wall
  speed-up is not shown);
- where the lane gradient's time goes (`kernel_parts`): the rollout alone, eq. (14)'s update
  (the difference), the tanh alone, the loop's kernels per iteration and their fixed cost;
- the ensemble gradient by reverse mode over the lanes (written out: a forward scan storing the
  states, the adjoint's backward scan) against lane RTRL, K = 1024, with its error against RTRL;
- the training engine's per-epoch work under `vmap` for K = 4096: the per-member RTRL (what
  `fit_ensemble` vmaps today) against the lane hook `jaxdrn._rtrl_lanes.member_fn`, for the
  gradient (first-order) and the Gauss-Newton terms (LM);
- `fit_ensemble` time per epoch from K = 1 to 4096 (LM and Adam);
- one LM iteration of `fit` against pyrenn's `train_LM`, side by side; the first `fit` call in a
  fresh process (compilation included); the iteration in its parts (`peers.lm_breakdown`), with
  the Gauss-Newton pass by blocks (now) and by the one-step scan (before) in the same process;
- LM on long records: time per epoch and the compiled temporaries of the Gauss-Newton pass for
  Q = 1e3 .. 1e5 (J^T J is accumulated, the Q x P Jacobian never exists).

FLOPs and cache bytes per network-step are counted by hand from the kernel (XLA's cost analysis
counts a while loop's body once, not per iteration); the counts are in `per_step()`.

Run: ``python benchmarks/limits.py [--quick]``; writes ``benchmarks/results/limits.json``.
"""

from __future__ import annotations

import os
import statistics
import time

import _common as C
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import jaxdrn
from jaxdrn import DRN, _native
from jaxdrn._loss import as_dataset, raw_sequences
from jaxdrn._rtrl import gauss_newton, rtrl_loss_and_flat_grad
from jaxdrn._rtrl_lanes import (
    default_workers,
    lanes_pass,
    member_fn,
    native_choice,
    native_threads,
)

NAME = "limits"
M = 10
# variants of the ensemble gradient (keys of results["ensemble_gradient"][dtype])
ONE_THREAD = "workers=1, native_threads=1"
HOST_THREADS = "host threads (before): workers=cores, native_threads=1"
# gradient="bptt": the native kernel's reverse mode (where the kernel runs)
BPTT = "gradient='bptt' (the kernel's reverse mode)"
BPTT_ONE = "gradient='bptt', native_threads=1"
LM_ROUNDS = 5  # side-by-side LM rounds against pyrenn behind the verdict (median)


def _count_word(n: int) -> str:
    """A small count as a word (as the report has written it), else digits."""
    return {3: "three", 4: "four", 5: "five", 6: "six", 7: "seven"}.get(n, str(n))


def _signals(q: int, dtype):
    t = np.arange(q)
    u = np.sin(0.05 * t) + 0.3 * np.sin(0.011 * t)
    y = 0.5 * np.cos(0.03 * t) + 0.1 * u
    return jnp.asarray(u[:, None], dtype), jnp.asarray(y[:, None], dtype)


def thread_cpu() -> dict:
    """CPU seconds so far of each OS thread of this process (Linux /proc; empty elsewhere)."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return out
    for t in tasks:
        try:
            with open(f"/proc/self/task/{t}/stat") as fh:
                stat = fh.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        out[t] = (int(fields[11]) + int(fields[12])) / tick  # utime + stime
    return out


def _busy_threads(before: dict, after: dict) -> list:
    """CPU seconds per thread between two `thread_cpu` samples (threads above 10 ms)."""
    used = [after[t] - before.get(t, 0.0) for t in after]
    return sorted((round(u, 3) for u in used if u > 0.01), reverse=True)


def timed(fns: dict, repeats: int) -> dict:
    """Wall and CPU seconds per call of each fn, interleaved (so load changes hit all alike),
    and the CPU seconds of each busy OS thread in the last call."""
    rec = {k: ([], [], []) for k in fns}
    for f in fns.values():
        C.block(f())
    for _ in range(repeats):
        for k, f in fns.items():
            th = thread_cpu()
            t0, c0 = time.perf_counter(), time.process_time()
            C.block(f())
            rec[k][0].append(time.perf_counter() - t0)
            rec[k][1].append(time.process_time() - c0)
            rec[k][2].append(_busy_threads(th, thread_cpu()))
    out = {}
    for k, (w, c, th) in rec.items():
        out[k] = {
            "wall_s": statistics.median(w),
            "wall_min_s": min(w),
            "cpu_s": statistics.median(c),
            "cpu_over_wall": statistics.median(c) / statistics.median(w),
            "thread_cpu_s": th[-1],
        }
    return out


# ---------------------------------------------------------------- peaks


def peaks(quick: bool) -> dict:
    """Matmul FLOP/s (float64, float32) and in-loop streaming bandwidth on cache-sized arrays."""
    n = 512 if quick else 1536
    out = {}
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)), dt)
        an = np.asarray(a)
        f = jax.jit(lambda x: x @ x)
        # XLA:CPU's dot and NumPy's BLAS (OpenBLAS in the NumPy wheels), both on all cores: the
        # faster is the peak. XLA's dot alone understated it (one run, 2026-12-22: 65.8 and 134.8
        # against 84.5 and 181.6 GFLOP/s, float64 and float32), so the kernels' "% of peak" read
        # too high.
        t = timed({"xla": lambda a=a, f=f: f(a), "blas": lambda an=an: an @ an}, 3 if quick else 7)
        for src, v in t.items():
            out[f"matmul_{src}_gflops_{name}"] = 2 * n**3 / v["wall_min_s"] / 1e9
        src = max(t, key=lambda k: out[f"matmul_{k}_gflops_{name}"])
        out[f"matmul_source_{name}"] = {"xla": "XLA:CPU dot", "blas": "NumPy BLAS"}[src]
        out[f"matmul_gflops_{name}"] = out[f"matmul_{src}_gflops_{name}"]
        out[f"matmul_cpu_over_wall_{name}"] = t[src]["cpu_over_wall"]
        # per CPU-second: what one core delivers, robust to other processes on the machine
        out[f"matmul_gflops_per_cpu_s_{name}"] = 2 * n**3 / t[src]["cpu_s"] / 1e9
        # the lane kernel's pattern: a few (P, B) arrays updated in place, step after step
        p, b, steps = 61, 128, 2000
        x0 = jnp.ones((p, b), dt)

        def stream(x, y, steps=steps):
            body = lambda i, c: (c[0], c[0] * 1.0001 + c[1] * 0.999)
            return jax.lax.fori_loop(0, steps, body, (x, y))[1]

        g = jax.jit(stream)
        t = timed({"s": lambda g=g, x0=x0: g(x0, x0)}, 3 if quick else 7)["s"]
        # per step: read x and y, write y
        moved = 3 * p * b * x0.dtype.itemsize * steps
        out[f"stream_gbs_{name}"] = moved / t["wall_min_s"] / 1e9
        out[f"stream_gbs_per_cpu_s_{name}"] = moved / t["cpu_s"] / 1e9
    out["matrix_n"] = n
    out["cpu_simd"] = cpu_simd()
    return out


def cpu_simd() -> str:
    """The widest x86 vector extension the CPU reports ("avx512f", "avx2", ...; "" elsewhere)."""
    try:
        with open("/proc/cpuinfo") as fh:
            flags = next((ln.split(":", 1)[1].split() for ln in fh if ln.startswith("flags")), [])
    except OSError:
        return ""
    return next((x for x in ("avx512f", "avx2", "avx", "sse2") if x in flags), "")


def _matmul_source_text(pk: dict) -> str:
    """Which matrix product gave the peak, and the other's figure (older results: XLA only)."""
    if "matmul_source_float64" not in pk:
        return "; XLA:CPU's dot"
    parts = []
    for name in ("float64", "float32"):
        other = "xla" if pk[f"matmul_source_{name}"] == "NumPy BLAS" else "blas"
        label = {"xla": "XLA:CPU's dot", "blas": "NumPy's BLAS"}[other]
        parts.append(
            f"{name} by {pk[f'matmul_source_{name}']}, {label} "
            f"{pk[f'matmul_{other}_gflops_{name}']:.1f}"
        )
    return ", the faster of two products, n = " + str(pk.get("matrix_n")) + ": " + "; ".join(parts)


def _simd_text(pk: dict) -> str:
    """A sentence on what one core can do per cycle (older results carry no SIMD field)."""
    simd = pk.get("cpu_simd")
    if not simd:
        return ""
    lanes = {"avx512f": 8, "avx2": 4, "avx": 4, "sse2": 2}.get(simd, 1)
    fma = 2 * 2 * lanes  # two FMA pipes, two FLOP each, float64 lanes
    return (
        f" The CPU reports {simd} (widest vector extension): at most {fma} float64 FLOP a cycle "
        f"per core ({2 * fma} float32) with two FMA units, so the matmul per CPU-second "
        f"corresponds to {_peak(pk, 'matmul_gflops', 'float64') / fma:.2f} G such cycles a "
        "second."
    )


def per_step(m: int = M, di: int = 2, df: int = 2) -> dict:
    """FLOPs and cache bytes per network-step of the lane kernels, counted from the code."""
    p = m * (di + df + 2) + 1
    forward = 2 * m * (di + df) + m + 2 * m + 3 + 3 * m  # eq. (11), (9), r and F, delta
    sens = m * (di + df) + 2 * m * df + 2 * p * df  # explicit part and eq. (14)
    grad = forward + sens + 2 * p  # eq. (13)
    gn = forward + sens + 2 * p + 2 * p * p  # J^T W r and J^T W J (full, one product per block)
    # per step the fused loops read the two ring slots and the accumulator, write a slot and it
    passes = 5
    return {
        "P": p,
        "flops_grad": grad,
        "flops_gn": gn,
        "flops_loss": forward,
        "tanh": m,
        "bytes_grad_float64": passes * p * 8,
        "bytes_grad_float32": passes * p * 4,
    }


# ---------------------------------------------------------------- ensemble gradient


def _gradient_case(k: int, q: int, dt, repeats: int) -> dict:
    models = jaxdrn.init_ensemble(jax.random.split(jax.random.key(0), k), M, dtype=dt)
    u, y = _signals(q, dt)
    # called eagerly, as a user calls it: inside jit the members run as one call
    api = jaxdrn.ensemble_loss_and_grad
    parts = default_workers()
    fns = {
        ONE_THREAD: lambda: api(models, u, y, workers=1, native_threads=1),
        # one call, the kernel's threads over the cores (where the kernel runs)
        "default": lambda: api(models, u, y),
        # what the default was before: host threads, one part per core, one kernel thread each
        HOST_THREADS: lambda: api(models, u, y, workers=parts, native_threads=1),
        # the XLA lane pass, the baseline of the native kernel, in the same run
        "xla, workers=1": lambda: api(models, u, y, workers=1, native=False),
        "xla, default": lambda: api(models, u, y, native=False),
    }
    template = DRN(M, key=jax.random.key(0), dtype=dt)
    if native_choice(template, dt):  # BPTT in lanes is the kernel's reverse mode only
        fns[BPTT_ONE] = lambda: api(models, u, y, gradient="bptt", native_threads=1)
        fns[BPTT] = lambda: api(models, u, y, gradient="bptt")
    t = timed(fns, repeats)
    for v in t.values():
        v["msteps_per_s"] = k * q / v["wall_s"] / 1e6
        v["msteps_per_s_best"] = k * q / v["wall_min_s"] / 1e6
        v["msteps_per_cpu_s"] = k * q / v["cpu_s"] / 1e6
    return t


def ensemble_gradient(k: int, q: int, repeats: int) -> dict:
    """ensemble_loss_and_grad at K, Q: one call (workers=1) against one part per core."""
    out = {"K": k, "Q": q, "workers_default": default_workers(), "native_threads": native_threads()}
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        out[name] = _gradient_case(k, q, dt, repeats)
        template = DRN(M, key=jax.random.key(0), dtype=dt)
        out[f"native_{name}"] = native_choice(template, dt)  # what "default" ran
    return out


def _adjoint_chunk(xc, u, y, m: int):
    """F and dF/dx of B members (flat weights xc (P, B), the paper's DRN: input delays (0, 1),
    feedback delays (1, 2), no scaling) by reverse mode written out: a forward scan storing
    y(t) and c(t), then a backward scan of the adjoint g(t) = dF/dc(t) (eqs. 9-12 reversed)."""
    dt = xc.dtype
    o1, o3, ob = 2 * m, 4 * m, 5 * m
    w1, w3 = xc[:o1].reshape(m, 2, -1), xc[o1:o3].reshape(m, 2, -1)
    b1, w2, b2 = xc[o3:ob], xc[ob : ob + m], xc[ob + m]
    u1 = jnp.concatenate([jnp.zeros(1, dt), u[:-1]])

    def fwd(carry, xs_t):
        c1, c2 = carry
        ut, u1t = xs_t
        yv = jnp.tanh(b1 + w1[:, 0] * ut + w1[:, 1] * u1t + w3[:, 0] * c1 + w3[:, 1] * c2)
        c = jnp.sum(w2 * yv, axis=0) + b2
        return (c, c1), (yv, c, c1, c2)

    z = jnp.zeros((xc.shape[1],), dt)
    _, (ys, cs, c1s, c2s) = jax.lax.scan(fwd, (z, z), (u, u1), unroll=2)
    r = cs - y[:, None]

    def bwd(carry, xs_t):
        d1, d2, acc = carry  # delta(t + 1), delta(t + 2): dF/dn of the later steps
        yv, rt, ut, u1t, c1, c2 = xs_t
        g = 2.0 * rt + jnp.sum(w3[:, 0] * d1, axis=0) + jnp.sum(w3[:, 1] * d2, axis=0)
        dl = g * w2 * (1.0 - yv * yv)
        new = (dl * ut, dl * u1t, dl * c1, dl * c2, dl, g * yv)
        return (dl, d1, tuple(a + b for a, b in zip(acc, new + (g,), strict=True))), None

    zm = jnp.zeros((m,) + z.shape, dt)
    init = (zm, zm, (zm,) * 6 + (z,))
    xs = (ys, r, u, u1, c1s, c2s)
    (_, _, acc), _ = jax.lax.scan(bwd, init, xs, reverse=True, unroll=2)
    gw1 = jnp.stack(acc[:2], 1).reshape(2 * m, -1)
    gw3 = jnp.stack(acc[2:4], 1).reshape(2 * m, -1)
    return jnp.sum(r * r, axis=0), jnp.concatenate([gw1, gw3, acc[4], acc[5], acc[6][None]])


def _lane_case(k: int, q: int, dt, seed: int):
    """K members (seed), the test signals, and what the lane pass takes: template, xs, seqs."""
    models = jaxdrn.init_ensemble(jax.random.split(jax.random.key(seed), k), M, dtype=dt)
    u, y = _signals(q, dt)
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    xs = jax.vmap(lambda mm: ravel_pytree(mm)[0])(models)
    return u, y, template, xs, raw_sequences(template, u, y)


def _reverse_case(k: int, q: int, dt, repeats: int, chunk: int) -> dict:
    u, y, template, xs, seqs = _lane_case(k, q, dt, 0)
    rtrl = jax.jit(lambda x: lanes_pass(template, x, seqs, want="grad", chunk=chunk, native=False))

    def adjoint(x):
        lanes = x.reshape(-1, chunk, x.shape[1]).transpose(0, 2, 1)
        f, g = jax.lax.map(lambda xc: _adjoint_chunk(xc, u[:, 0], y[:, 0], M), lanes)
        return f.reshape(-1), g.transpose(0, 2, 1).reshape(x.shape)

    rev = jax.jit(adjoint)
    (fr, gr), (fa, ga) = rtrl(xs), rev(xs)
    t = timed({"rtrl_lanes": lambda: rtrl(xs), "reverse_lanes": lambda: rev(xs)}, repeats)
    for v in t.values():
        v["msteps_per_s"] = k * q / v["wall_s"] / 1e6
        v["msteps_per_cpu_s"] = k * q / v["cpu_s"] / 1e6
    temp = rev.lower(xs).compile().memory_analysis().temp_size_in_bytes
    return {
        **t, "reverse_temp_bytes": temp,
        "max_rel_err_grad": float(jnp.max(jnp.abs(ga - gr)) / jnp.max(jnp.abs(gr))),
        "max_rel_err_loss": float(jnp.max(jnp.abs(fa - fr) / jnp.abs(fr))),
    }  # fmt: skip


def reverse_mode_lanes(k: int, q: int, repeats: int, chunk: int = 64) -> dict:
    """The ensemble gradient by reverse mode over the lanes (written out) against lane RTRL.

    Same kind of members and data as `ensemble_gradient` (float64 and float32, one call
    each); the error of the reverse-mode gradient against RTRL, and both throughputs, in one
    run.
    """
    out = {"K": k, "Q": q, "chunk": chunk}
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        out[name] = _reverse_case(k, q, dt, repeats, chunk)
    return out


def _loop_body_thunks(compiled_text: str) -> int:
    """Kernels (fusions and copies) in the largest while-loop body of a compiled HLO text."""
    best = 0
    for comp in compiled_text.split("\n\n"):
        head = comp.split("\n", 1)[0]
        if "->" not in head or head.startswith("ENTRY"):
            continue
        lines = comp.split("\n")[1:]
        kernels = sum(1 for ln in lines if " fusion(" in ln or " copy(" in ln)
        if kernels > best and any("get-tuple-element" in ln for ln in lines):
            best = kernels
    return best


def _per_element_ns(fn, shape, dt, steps: int, repeats: int) -> float:
    """CPU ns per element of `fn` applied in an XLA loop to a (shape) array, `steps` times."""
    x0 = jnp.asarray(np.random.default_rng(0).normal(size=shape), dt)
    g = jax.jit(lambda x: jax.lax.fori_loop(0, steps, lambda i, v: fn(v) * 0.999 + 0.01, x))
    # x0 an argument, not a closed-over constant (XLA folded the whole loop at compile time)
    t = timed({"f": lambda: g(x0)}, repeats)["f"]
    return t["cpu_s"] / steps / int(np.prod(shape)) * 1e9


def _parts_case(k: int, q: int, dt, repeats: int, chunk: int) -> dict:
    _, _, template, xs, seqs = _lane_case(k, q, dt, 3)
    fns = {
        w: jax.jit(lambda x, w=w: lanes_pass(template, x, seqs, want=w, chunk=chunk, native=False))
        for w in ("grad", "loss")
    }
    t = timed({w: (lambda f=f: f(xs)) for w, f in fns.items()}, repeats)
    ns = {w: v["cpu_s"] / (k * q) * 1e9 for w, v in t.items()}
    kernels = _loop_body_thunks(fns["grad"].lower(xs).compile().as_text())
    steps_per_iter = template.max_feedback_delay  # the ring of jaxdrn._rtrl_lanes: h steps
    shape = (M, chunk)
    tanh_ns = _per_element_ns(jnp.tanh, shape, dt, 4000, repeats) * M
    # one small kernel per loop iteration: with nearly no work, its time is the fixed cost
    kernel_us = _per_element_ns(lambda v: v * 1.0001 + 0.5, shape, dt, 4000, repeats)
    kernel_us *= M * chunk / 1e3
    return {
        "grad_ns_per_step": ns["grad"],
        "loss_ns_per_step": ns["loss"],
        "sensitivity_ns_per_step": ns["grad"] - ns["loss"],
        "tanh_ns_per_step": tanh_ns,
        "kernel_fixed_us": kernel_us,
        "loop_kernels_per_iteration": kernels,
        "steps_per_iteration": steps_per_iter,
        "dispatch_ns_per_step": kernel_us * 1e3 * kernels / steps_per_iter / chunk,
        "grad_msteps_per_cpu_s": 1e3 / ns["grad"],
    }


def _ulp_error(y, x) -> float:
    """Max error of tanh values y at x in units in the last place (extended-precision tanh)."""
    ref = np.tanh(x.astype(np.longdouble))
    ulp = np.spacing(np.abs(ref).astype(x.dtype)).astype(np.longdouble)
    return float(np.max(np.abs(np.asarray(y).astype(np.longdouble) - ref) / ulp))


def _native_parts_case(k: int, q: int, dt, repeats: int) -> dict | None:
    """The native kernel's gradient against its rollout alone, one call (one core), and its
    tanh alone (CPU ns per element over a large array); its tanh's error next to XLA's."""
    _, _, template, xs, seqs = _lane_case(k, q, dt, 3)
    if not native_choice(template, xs.dtype):
        return None
    fns = {
        w: jax.jit(lambda x, w=w: lanes_pass(template, x, seqs, want=w, chunk=128, native=True))
        for w in ("grad", "loss")
    }
    fns["reverse"] = jax.jit(
        lambda x: lanes_pass(template, x, seqs, want="grad", chunk=128, native=True, reverse=True)
    )
    t = timed({w: (lambda f=f: f(xs)) for w, f in fns.items()}, repeats)
    ns = {w: v["cpu_s"] / (k * q) * 1e9 for w, v in t.items()}
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1, 1, 10**6), rng.uniform(-25, 25, 10**6)]).astype(dt)
    # the time on a cache-sized array into one output, many calls (a large array measured
    # memory and page faults; a small one the call's own cost)
    xs_small = x[:: x.size // 32768].copy()
    buf = np.empty_like(xs_small)
    reps = 100
    many = lambda: [_native.tanh(xs_small, out=buf) for _ in range(reps)]
    tt = timed({"tanh": many}, repeats)["tanh"]
    return {
        "grad_ns_per_step": ns["grad"],
        "loss_ns_per_step": ns["loss"],
        "sensitivity_ns_per_step": ns["grad"] - ns["loss"],
        "tanh_ns_per_step": tt["cpu_s"] / (reps * xs_small.size) * 1e9 * M,
        "grad_msteps_per_cpu_s": 1e3 / ns["grad"],
        "reverse_ns_per_step": ns["reverse"],
        "backward_ns_per_step": ns["reverse"] - ns["loss"],
        "reverse_msteps_per_cpu_s": 1e3 / ns["reverse"],
        "tanh_max_ulp": _ulp_error(_native.tanh(x), x),
        "xla_tanh_max_ulp": _ulp_error(jax.jit(jnp.tanh)(x), x),
    }


def kernel_parts(k: int, q: int, repeats: int, chunk: int = 128) -> dict:
    """Where the lane gradient's time goes, per network-step, one core (one compiled call).

    The XLA lane pass (`native=False`) and, where it is built, the native kernel
    (`jaxdrn._native`, `native_float64` / `native_float32`).
    The gradient pass against the same pass without sensitivities (`want="loss"`: the rollout
    of eqs. 9-11 and F alone), so their difference is eq. (14)'s update and eq. (13); the tanh
    alone (the forward's ten per network-step, in an XLA loop over (m, chunk) arrays); and
    the fixed cost of one loop iteration of a single small fused kernel (a multiply-add on
    (m, chunk), its work included: an upper bound), times the kernels the gradient loop runs
    per iteration (counted in its compiled HLO), spread over the chunk's lanes.
    """
    out = {"K": k, "Q": q, "chunk": chunk}
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        out[name] = _parts_case(k, q, dt, repeats, chunk)
        native = _native_parts_case(k, q, dt, repeats)
        if native is not None:
            out[f"native_{name}"] = native
    return out


def engine_epoch(k: int, q: int, repeats: int) -> dict:
    """One epoch's derivatives as the engine computes them (vmap over members), K members.

    `per_member`: vmap of the one-network RTRL (`fit_ensemble` today, in blocks of 256 as
    `blocked_vmap` runs them); `lanes`: vmap of `member_fn` (the batching rule runs lanes).
    """
    models = jaxdrn.init_ensemble(jax.random.split(jax.random.key(1), k), M)
    u, y = _signals(q, jnp.float64)
    template = jax.tree_util.tree_map(lambda a: a[0], models)
    unravel = ravel_pytree(template)[1]
    xs = jax.vmap(lambda mm: ravel_pytree(mm)[0])(models)
    data = as_dataset(template, u, y)
    blocks = lambda fn: jax.jit(lambda x: jax.lax.map(jax.vmap(fn), x.reshape(-1, min(k, 256), 61)))
    fns = {
        "grad_per_member": blocks(lambda x: rtrl_loss_and_flat_grad(unravel(x), data)),
        "grad_lanes": jax.jit(jax.vmap(lambda x: member_fn(template, "grad", chunk=128)(x, data))),
        "gn_per_member": blocks(lambda x: gauss_newton(unravel(x), data)),
        "gn_lanes": jax.jit(
            jax.vmap(lambda x: member_fn(template, "gn", chunk=64, unroll=8)(x, data))
        ),
    }
    t = timed({n: (lambda f=f: f(xs)) for n, f in fns.items()}, repeats)
    for v in t.values():
        v["msteps_per_s"] = k * q / v["wall_s"] / 1e6
        v["msteps_per_cpu_s"] = k * q / v["cpu_s"] / 1e6
    return {"K": k, "Q": q, **t}


def fit_ensemble_scaling(
    ks, q: int, epochs: int, methods=("lm", "adam"), dtype=jnp.float64, repeats: int = 3,
    gradient: str = "rtrl",
) -> list[dict]:  # fmt: skip
    """fit_ensemble time per epoch against K (LM and Adam), compile excluded: the median of
    `repeats` calls (one call was seen 2x off on a machine whose speed drifts)."""
    u, y = _signals(q, dtype)
    rows = []
    for k in ks:
        models = jaxdrn.init_ensemble(jax.random.split(jax.random.key(2), k), M, dtype=dtype)
        for method in methods:
            kw = dict(method=method, epochs=epochs, learning_rate=1e-2, gradient=gradient)
            C.block(jaxdrn.fit_ensemble(models, u, y, **kw).models)  # compile
            walls, cpus = [], []
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                res = jaxdrn.fit_ensemble(models, u, y, **kw)
                C.block(res.models)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            wall, cpu = statistics.median(walls), statistics.median(cpus)
            done = int(np.nanmax(np.sum(np.isfinite(res.history["loss"]), axis=1)))
            per = wall / max(done, 1)
            rows.append(
                {
                    "K": k,
                    "dtype": np.dtype(dtype).name,
                    "method": method,
                    "gradient": gradient,
                    "epochs": done,
                    "s_per_epoch": per,
                    "msteps_per_s": k * q / per / 1e6,
                    "msteps_per_cpu_s": k * q * max(done, 1) / cpu / 1e6,
                }
            )
            print(rows[-1], flush=True)
    return rows


# ---------------------------------------------------------------- single network


def lm_vs_pyrenn(quick: bool) -> dict:
    """One LM iteration of fit against pyrenn's train_LM, and the first fit call (fresh process)."""
    import _reference as R
    import peers

    q = 200 if quick else 1000
    iterations = 3 if quick else 20
    data = R.identification_data(q)
    u, y = data["u"], data["y"]
    p = R.random_params(M, seed=0)
    out = {"Q": q, "iterations": iterations, "data": data["source"]}
    out["jaxdrn"] = peers.time_jaxdrn_lm(p, u, y, iterations, repeats=3 if quick else 5)
    out["first_fit_fresh_process"] = peers.time_jaxdrn_lm_fresh(p, u, y, iterations)
    try:
        import pyrenn  # noqa: F401
    except ImportError:
        out["pyrenn"] = {"skipped": "pyrenn not installed (pip install pyrenn)"}
        return out
    out["pyrenn"] = peers.time_pyrenn(p, u, y, iterations)
    out["pyrenn_over_jaxdrn"] = out["pyrenn"]["per_iteration_s"] / out["jaxdrn"]["per_iteration_s"]
    # the iteration in its parts, the Gauss-Newton pass by blocks (default) and by the one-step
    # scan (before), right after pyrenn: both ratios from the same minute
    out["breakdown"] = br = peers.lm_breakdown(p, u, y, iterations, 3 if quick else 7)
    pr = out["pyrenn"]["per_iteration_s"] * 1e3
    for name, v in br["variants"].items():
        out[f"pyrenn_over_{name}"] = pr / v["fit_ms_per_iteration"]
    if not quick:
        # one round swings by +-20 % with what else the machine does at that moment (pyrenn
        # more than jaxdrn): more rounds, pyrenn and jaxdrn in turn, and their median (five:
        # with three, single rounds of 92-141x left the median near the 100x line)
        out["rounds"] = peers.lm_side_by_side(iterations, 7, rounds=LM_ROUNDS)
    return out


def long_records(qs, epochs: int) -> list[dict]:
    """LM time per epoch and the Gauss-Newton pass's compiled temporaries against Q."""
    model = jaxdrn.DRN(M, key=jax.random.key(3))
    rows = []
    for q in qs:
        u, y = _signals(q, jnp.float64)
        data = as_dataset(model, u, y)
        _, rec = C.compile_stats(lambda mm, d: gauss_newton(mm, d), model, data)
        # the lane pass streams the raw record (delayed and scaled step by step)
        x = ravel_pytree(model)[0][None]
        lane = lambda x, u, y: lanes_pass(
            model, x, raw_sequences(model, u, y), want="gn", chunk=1, native=False
        )
        _, rec_lane = C.compile_stats(lane, x, u, y)
        lm = jaxdrn.LevenbergMarquardt()
        jaxdrn.fit(model, u, y, optimiser=lm, stopping=jaxdrn.Stopping(epochs=epochs))  # compile
        t0 = time.perf_counter()
        res = jaxdrn.fit(model, u, y, optimiser=lm, stopping=jaxdrn.Stopping(epochs=epochs))
        wall = time.perf_counter() - t0
        rows.append(
            {
                "Q": q,
                "epochs": res.epochs,
                "s_per_epoch": wall / max(res.epochs, 1),
                "gn_temp_bytes": rec.get("temp_bytes"),
                "gn_argument_bytes": rec.get("argument_bytes"),
                "gn_lanes_raw_temp_bytes": rec_lane.get("temp_bytes"),
                "jacobian_bytes_if_materialised": q * 61 * 8,
            }
        )
        print(rows[-1], flush=True)
    return rows


# ---------------------------------------------------------------- run and report


def run(quick: bool = False) -> dict:
    k = 256 if quick else 4096
    q = 200 if quick else 1000
    reps = 3 if quick else 5
    res: dict = {"quick": quick, "m": M, "load_average_start": os.getloadavg()}
    res["peaks"] = peaks(quick)
    print(res["peaks"], flush=True)
    res["per_step"] = per_step()
    res["ensemble_gradient"] = ensemble_gradient(k, q, reps)
    print(res["ensemble_gradient"], flush=True)
    # Q = 1000 and a few chunks even in a quick run: the difference of two CPU times is
    # only meaningful for calls of tens of milliseconds
    res["kernel_parts"] = kernel_parts(256 if quick else 1024, 1000, max(reps, 5))
    print(res["kernel_parts"], flush=True)
    res["reverse_mode"] = reverse_mode_lanes(k // 4, q, reps)
    print(res["reverse_mode"], flush=True)
    res["engine_epoch"] = engine_epoch(k, q, 3)
    print(res["engine_epoch"], flush=True)
    ks = (1, 16, 256) if quick else (1, 16, 256, 1024, 4096)
    ep, rep = (2, 1) if quick else (3, 3)
    res["fit_ensemble_scaling"] = fit_ensemble_scaling(ks, q, ep, repeats=rep)
    # float32 at the largest K only (the targets' size)
    res["fit_ensemble_scaling"] += fit_ensemble_scaling(
        ks[-1:], q, ep, dtype=jnp.float32, repeats=rep
    )
    # first-order epochs with gradient="bptt" (the kernel's reverse mode), the largest K
    for dt in (jnp.float64, jnp.float32):
        res["fit_ensemble_scaling"] += fit_ensemble_scaling(
            ks[-1:], q, ep, methods=("adam",), dtype=dt, repeats=rep, gradient="bptt"
        )
    res["lm_vs_pyrenn"] = lm_vs_pyrenn(quick)
    print({kk: v for kk, v in res["lm_vs_pyrenn"].items()}, flush=True)
    qs = (1000, 10_000) if quick else (1000, 10_000, 100_000)
    res["long_records"] = long_records(qs, 2)
    res["load_average_end"] = os.getloadavg()
    res["summary"] = summary(res)
    return res


def summary(res: dict) -> dict:
    """Headline figures (what RESULTS.md shows)."""
    s = {}
    eg = res["ensemble_gradient"]
    for name in ("float64", "float32"):
        one = eg[name].get(ONE_THREAD) or eg[name]["workers=1"]  # (the key of older runs)
        s[f"grad_{name}_msteps_per_s"] = eg[name]["default"]["msteps_per_s"]
        s[f"grad_{name}_msteps_per_s_best"] = eg[name]["default"].get("msteps_per_s_best")
        s[f"grad_{name}_msteps_per_s_workers1"] = one["msteps_per_s"]
        s[f"grad_{name}_workers_speedup"] = one["wall_s"] / eg[name]["default"]["wall_s"]
        if HOST_THREADS in eg[name]:
            s[f"grad_{name}_over_host_threads"] = (
                eg[name][HOST_THREADS]["wall_s"] / eg[name]["default"]["wall_s"]
            )
        s[f"grad_{name}_msteps_per_cpu_s"] = eg[name]["default"]["msteps_per_cpu_s"]
        if BPTT in eg[name]:
            s[f"grad_{name}_bptt_msteps_per_s"] = eg[name][BPTT]["msteps_per_s"]
            s[f"grad_{name}_bptt_over_rtrl"] = (
                eg[name]["default"]["wall_s"] / eg[name][BPTT]["wall_s"]
            )
        if "xla, default" in eg[name]:
            s[f"grad_{name}_xla_msteps_per_s"] = eg[name]["xla, default"]["msteps_per_s"]
            s[f"grad_{name}_native_over_xla"] = (
                eg[name]["xla, default"]["wall_s"] / eg[name]["default"]["wall_s"]
            )
    lm = res["lm_vs_pyrenn"]
    if "pyrenn_over_jaxdrn" in lm:
        s["lm_iteration_pyrenn_over_jaxdrn"] = lm["pyrenn_over_jaxdrn"]
    if "rounds" in lm:
        per_round = [r["pyrenn_over_blocked"] for r in lm["rounds"]["rounds"]]
        s["lm_iteration_pyrenn_over_jaxdrn_median_of_rounds"] = statistics.median(per_round)
        s["lm_iteration_pyrenn_over_jaxdrn_rounds"] = per_round
    for name in ("blocked", "step_scan"):
        if f"pyrenn_over_{name}" in lm:
            s[f"lm_iteration_pyrenn_over_{name}"] = lm[f"pyrenn_over_{name}"]
    s["first_fit_s"] = lm["first_fit_fresh_process"].get("first_call_s")
    return s


def _peak(pk: dict, key: str, name: str) -> float:
    """A peak per CPU-second (older results: derived from the wall figure and CPU/wall)."""
    got = pk.get(f"{key}_per_cpu_s_{name}")
    if got is None:
        ratio = pk.get(f"matmul_cpu_over_wall_{name}", 1.0) if key == "matmul_gflops" else 1.0
        got = pk[f"{key}_{name}"] / ratio
    if key == "stream_gbs" and got > 1.5 * pk[f"{key}_{name}"]:
        # the stream loop runs on one thread, so per CPU-second it cannot move much more than
        # per wall second; more is a failed CPU-time sample (seen: 3302 against 141 GB/s in
        # float64), and the wall figure stands
        got = pk[f"{key}_{name}"]
    return got


_GN_BOUND = (
    "J^T W J, one (P x L)(L x P) matrix product per block of up to 1024 steps that XLA:CPU runs "
    "on one core (about a third of the pass, measured apart), and the latency of the two "
    "per-step loops (the rollout, eq. 14's recursion: a few small fused ops a step)"
)
_SCAN_BOUND = "per-step op dispatch: ~10 small fused loops a step, the (P, P) update among them"


def lane_bounds(res: dict, name: str) -> dict | None:
    """The lane gradient's parts as shares, and the bound that tanh and streaming set."""
    kp = res.get("kernel_parts", {}).get(name)
    if kp is None:
        return None
    by = res["per_step"][f"bytes_grad_{name}"]
    stream = _peak(res["peaks"], "stream_gbs", name)
    sens_gbs = by / kp["sensitivity_ns_per_step"]
    # one core can do no better than the tanh of the rollout plus streaming eq. (14)'s arrays
    floor_ns = kp["tanh_ns_per_step"] + by / stream
    return {
        "loss_share": kp["loss_ns_per_step"] / kp["grad_ns_per_step"],
        "tanh_share": kp["tanh_ns_per_step"] / kp["grad_ns_per_step"],
        "dispatch_share": kp["dispatch_ns_per_step"] / kp["grad_ns_per_step"],
        "sens_gbs": sens_gbs,
        "sens_of_stream": sens_gbs / stream,
        "floor_ns": floor_ns,
        "bound_msteps_per_core": 1e3 / floor_ns,
    }


def _roof_rows(res: dict) -> list[tuple]:
    """Per CPU-second: kernel, M steps, GFLOP, % of matmul, GB, % of stream, bound."""
    pk, ps = res["peaks"], res["per_step"]
    rows = []
    eg = res["ensemble_gradient"]
    for name in ("float64", "float32"):
        native = bool(eg.get(f"native_{name}"))
        # the default ran the native kernel where it was built; the XLA lane pass beside it
        variants = [("default", native)] + ([("xla, default", False)] if native else [])
        for key, is_native in variants:
            if key not in eg[name]:
                continue
            r = eg[name][key]
            sps = r["msteps_per_cpu_s"] * 1e6
            fl = sps * ps["flops_grad"] / 1e9
            by = sps * ps[f"bytes_grad_{name}"] / 1e9
            parts = lane_bounds(res, name)
            nat = (res.get("kernel_parts") or {}).get(f"native_{name}")
            if is_native:
                bound = "native kernel: the rollout (tanh) and eq. (14)'s update from L1" + (
                    f" ({nat['loss_ns_per_step'] / nat['grad_ns_per_step']:.0%} / "
                    f"{nat['sensitivity_ns_per_step'] / nat['grad_ns_per_step']:.0%} of the "
                    "time; FLOPs counted without its tanh, see the native table)"
                    if nat
                    else ""
                )
                by = None
            elif parts is None:
                bound = (
                    "per-element cost of XLA:CPU's loop fusions (tanh included): below both "
                    "the FLOP and the stream peak; one core per part of the members"
                )
            else:
                bound = (
                    f"two halves: the rollout ({parts['loss_share']:.0%} of the time; its tanh "
                    f"alone {parts['tanh_share']:.0%}) and eq. (14)'s update, which streams its "
                    f"(P, 128) arrays at {parts['sens_gbs']:.0f} GB/s, "
                    f"{parts['sens_of_stream']:.0%} of the in-loop stream peak; tanh + stream "
                    f"bound {parts['bound_msteps_per_core']:.1f} M steps/CPU-s"
                )
            label = f"ensemble gradient, {name}, K = {eg['K']}"
            rows.append(
                (
                    label + (", XLA lane pass" if key != "default" else ""),
                    r["msteps_per_cpu_s"],
                    fl,
                    100 * fl / _peak(pk, "matmul_gflops", name),
                    by,
                    None if by is None else 100 * by / _peak(pk, "stream_gbs", name),
                    bound,
                )
            )
    br = res["lm_vs_pyrenn"].get("breakdown")
    q = res["lm_vs_pyrenn"]["Q"]
    for name, label, bound in (
        ("blocked", "Gauss-Newton pass, one network (fit's LM), by blocks", _GN_BOUND),
        ("step_scan", "Gauss-Newton pass, one network, one-step scan (before)", _SCAN_BOUND),
    ):
        if br is None:
            break
        ms = br["variants"][name]["gn_pass_ms"]  # one thread: per wall second = per CPU-second
        fl = ps["flops_gn"] * q / ms / 1e6
        peak = _peak(pk, "matmul_gflops", "float64")
        rows.append((label, q / ms / 1e3, fl, 100 * fl / peak, None, None, bound))
    ee = res["engine_epoch"]
    for key, label, fl_key in (
        ("grad_lanes", "gradient, lane hook under vmap (engine)", "flops_grad"),
        ("grad_per_member", "gradient, vmapped per member (fit_ensemble before)", "flops_grad"),
        ("gn_lanes", "Gauss-Newton terms (LM), lane hook under vmap (fit_ensemble)", "flops_gn"),
        ("gn_per_member", "Gauss-Newton terms (LM), vmapped per member (before)", "flops_gn"),
    ):
        sps = ee[key]["msteps_per_cpu_s"] * 1e6
        fl = sps * ps[fl_key] / 1e9
        bound = {
            "grad_lanes": "as the ensemble gradient (same kernel)",
            "grad_per_member": "per-step op dispatch on (P,)-vectors",
            "gn_lanes": (
                "native kernel: J^T J's upper triangle in 3 x 4 register tiles (FMAs, rows "
                f"from L1/L2): {_gn_tile_flops(ps)} of the {ps['flops_gn']} FLOP counted "
                "here are executed, so the FLOP rate it runs at is "
                f"{_gn_tile_flops(ps) / ps['flops_gn']:.0%} of this row's"
                if eg.get("native_float64")
                else "tiny batched matrix products (CPU)"
            ),
            "gn_per_member": "FLOPs of J^T J (2 P^2 per step), far from peak",
        }[key]
        peak = _peak(pk, "matmul_gflops", "float64")
        rows.append((label, ee[key]["msteps_per_cpu_s"], fl, 100 * fl / peak, None, None, bound))
    return rows


def headline(res: dict) -> list[dict]:
    """Headline rows: the ensemble gradient on both cores, LM against pyrenn, the first fit."""
    s = res["summary"]
    f64, f32 = s["grad_float64_msteps_per_s"], s["grad_float32_msteps_per_s"]
    ratio = s["lm_iteration_pyrenn_over_jaxdrn"]
    lm = res["lm_vs_pyrenn"]
    rounds = s.get("lm_iteration_pyrenn_over_jaxdrn_rounds")
    # the verdict takes the median of the rounds where there are any (one round is noisy)
    lm_verdict = statistics.median(rounds) >= 100 if rounds else ratio >= 100
    b64, b32 = s.get("grad_float64_bptt_msteps_per_s"), s.get("grad_float32_bptt_msteps_per_s")
    bptt = b64 is not None and b32 is not None
    return [
        {
            "target": "K = 4096 ensemble gradient, one ordinary process, both cores: "
            "≥ 50 M network-steps/s float64, ≥ 100 M/s float32",
            "measured": (
                f"`gradient='bptt'` (the native kernel's reverse mode): {b64:.1f} / {b32:.1f} "
                f"M/s ({s['grad_float64_bptt_over_rtrl']:.2f}× / "
                f"{s['grad_float32_bptt_over_rtrl']:.2f}× the RTRL lanes); RTRL (the default): "
                if bptt
                else ""
            )
            + f"{f64:.1f} / {f32:.1f} M/s "
            f"({s['grad_float64_workers_speedup']:.2f}× / "
            f"{s['grad_float32_workers_speedup']:.2f}× over one thread"
            + (
                f"; {s['grad_float64_over_host_threads']:.2f}× / "
                f"{s['grad_float32_over_host_threads']:.2f}× over the host-thread split of "
                "before"
                if "grad_float64_over_host_threads" in s
                else ""
            )
            + ")",
            "verdict": (f64 >= 50 and f32 >= 100) or (bptt and b64 >= 50 and b32 >= 100),
        },
        *_fit_ensemble_headline(res),
        {
            "target": "one LM iteration vs pyrenn, side by side in one run: ≥ 100× faster",
            "measured": f"{ratio:.1f}× ({lm['jaxdrn']['per_iteration_s'] * 1e3:.2f} ms vs "
            f"{lm['pyrenn']['per_iteration_s'] * 1e3:.1f} ms)"
            + (
                f"; {s['lm_iteration_pyrenn_over_step_scan']:.1f}× with the one-step "
                "Gauss-Newton scan of before"
                if "lm_iteration_pyrenn_over_step_scan" in s
                else ""
            )
            + (
                f"; {_count_word(len(rounds))} more rounds: median "
                f"{statistics.median(rounds):.1f}× "
                f"({min(rounds):.1f}–{max(rounds):.1f}×)"
                if rounds
                else ""
            ),
            "verdict": lm_verdict,
        },
        {
            "target": "first `fit` call (LM, m = 10, Q = 1000, fresh process): ≤ 2 s",
            "measured": f"{s['first_fit_s']:.2f} s",
            "verdict": s["first_fit_s"] <= 2.0,
        },
    ]


def _fit_ensemble_headline(res: dict) -> list[dict]:
    """The fit_ensemble target (LM and first-order at the largest K), results that have it."""
    rows = res.get("fit_ensemble_scaling") or []
    k = max((r["K"] for r in rows), default=None)
    get = lambda method, dt, grad="rtrl": next(
        (r["msteps_per_s"] for r in rows if r["K"] == k and r["method"] == method
         and r.get("dtype", "float64") == dt and r.get("gradient", "rtrl") == grad),
        None,
    )  # fmt: skip
    lm, adam, bptt = [[get(m, d, g) for d in ("float64", "float32")]
                      for m, g in (("lm", "rtrl"), ("adam", "rtrl"), ("adam", "bptt"))]  # fmt: skip
    if k != 4096 or None in lm + adam or None in bptt:
        return []
    met = lambda v: v[0] >= 50 and v[1] >= 100
    return [
        {
            "target": "K = 4096 `fit_ensemble`, LM and first-order, both cores: ≥ 50 M "
            "network-steps/s float64, ≥ 100 M/s float32",
            "measured": f"first-order (Adam) with `gradient='bptt'` {bptt[0]:.1f} / "
            f"{bptt[1]:.1f} M/s, with RTRL (the default) {adam[0]:.1f} / {adam[1]:.1f}; LM "
            f"{lm[0]:.2f} / {lm[1]:.2f} (J^T J alone would need "
            f"{2 * res['per_step']['P'] ** 2 * 50e6 / 1e9:.0f} GFLOP/s in float64, above the "
            f"{res['peaks']['matmul_gflops_float64']:.0f} GFLOP/s peak)",
            "verdict": met(lm) and (met(adam) or met(bptt)),
        }
    ]


def _breakdown_table(lm: dict) -> list[str]:
    """One LM iteration in its parts, Gauss-Newton pass by blocks and by the one-step scan."""
    br, f = lm["breakdown"], lambda v: "—" if v is None else f"{v:.3f}"
    v = br["variants"]
    pr = lm.get("pyrenn", {}).get("per_iteration_s")
    rows = [
        ("fit, per iteration", "fit_ms_per_iteration"),
        ("compiled epochs alone (no host)", "chunk_ms_per_iteration"),
        ("  the same, rolling out again in every pass (before)", "chunk_no_reuse_ms_per_iteration"),
        ("Gauss-Newton pass (F, J^T J, J^T r), each compiled alone", "gn_pass_ms"),
        ("  the same given the accepted trial's rollout (fit)", "gn_pass_given_rollout_ms"),
        ("  its share per iteration (n + 1 passes, 1 rollout per n)", "gn_share_ms"),
        ("trial loss (one closed-loop rollout)", "trial_loss_ms"),
        ("damped Cholesky solve", "solve_ms"),
        ("trial steps per iteration", "trials_per_iteration"),
        ("  trials per iteration x (loss + solve)", "trials_ms"),
        ("other (checks, loops, update) = epochs - GN - trials", "other_ms"),
        ("host (fit - compiled epochs)", "host_ms"),
    ]
    out = [
        "",
        f"One LM iteration in its parts ({br['iterations']} iterations, ms, medians of "
        f"{br['repeats']}; the same process, the Gauss-Newton pass by blocks of "
        f"{br['gn_block']} steps (now) and by the one-step scan (before, `GN_BLOCK = 0`); "
        "final losses " + ("equal" if br["same_final_loss"] else "**differ**") + ")",
        "",
        "| part | blocks (now) | one-step scan (before) |",
        "|---|---|---|",
    ]
    out += [f"| {t} | {f(v['blocked'].get(k))} | {f(v['step_scan'].get(k))} |" for t, k in rows]
    if pr:
        out.append(
            f"| pyrenn over jaxdrn (pyrenn {pr * 1e3:.1f} ms) | "
            f"{lm['pyrenn_over_blocked']:.1f}x | {lm['pyrenn_over_step_scan']:.1f}x |"
        )
    return out


def _gn_tile_flops(ps: dict) -> int:
    """FLOP a network-step of the native kernel's Gauss-Newton pass: the gradient's 589 (for
    m = 10, eqs. 9-14) plus two per entry of the 3 x 4 register tiles that cover J^T J's upper
    triangle (lanes.cc, `gn_tiles`), diagonal tiles' lower entries included."""
    p = ps["P"]
    tiles = sum(1 for i in range(0, p, 3) for j in range(0, p, 4) if j + 3 >= i)
    return 2 * 12 * tiles + ps["flops_grad"]


def _lm_bound_text(res: dict) -> str:
    """What 50 M network-steps/s of Levenberg-Marquardt would take in FLOP/s (J^T J alone)."""
    p, pk = res["per_step"]["P"], res["peaks"]
    need = 2 * p * p * 50e6 / 1e9
    return (
        f"J^T J alone is {2 * p * p} FLOP a network-step, so 50 M steps/s of LM would need "
        f"{need:.0f} GFLOP/s, above this machine's matmul peak "
        f"({pk['matmul_gflops_float64']:.0f} GFLOP/s float64, both cores; {need / 2:.0f} with "
        "only its symmetric half): no LM that forms J^T J each epoch (as trainlm does) reaches "
        "that target here."
    )


def _gn_share_text(res: dict) -> str:
    """The Gauss-Newton pass's share of a K = 4096 LM epoch (float64), from the same run."""
    ee = res["engine_epoch"]
    row = next(
        (
            r
            for r in res["fit_ensemble_scaling"]
            if r["K"] == ee["K"] and r["method"] == "lm" and r.get("dtype", "float64") == "float64"
        ),
        None,
    )
    gn_s = ee["gn_lanes"]["wall_s"]
    if row is None:
        return f"{gn_s:.2f} s for K = {ee['K']} in one call"
    return (
        f"{gn_s:.2f} s for K = {ee['K']} in one call, {gn_s / row['s_per_epoch']:.0%} of the "
        f"{row['s_per_epoch']:.2f} s epoch"
    )


def _gradient_target_text(res: dict) -> str:
    """What the issue's ensemble-gradient targets take in FLOP/s against this run's peaks."""
    pk, ps = res["peaks"], res["per_step"]
    parts, above = [], []
    for name, target in (("float64", 50e6), ("float32", 100e6)):
        peak = pk.get(f"matmul_gflops_{name}")
        if not peak:
            continue
        bare = ps["flops_grad"] * target / 1e9
        full = _native_flops(ps, name) * target / 1e9
        parts.append(
            f"{target / 1e6:.0f} M steps/s in {name} needs {bare:.1f} GFLOP/s for the "
            f"gradient's {ps['flops_grad']} FLOP a step (eqs. 9-14) alone "
            f"({100 * bare / peak:.0f} % of the matmul peak, {peak:.1f}) and {full:.1f} with its "
            f"10 tanh as the native kernel computes them ({100 * full / peak:.0f} %)"
        )
        if full > peak:
            above.append(name)
    if not parts:
        return ""
    verdict = (
        f" In {' and '.join(above)} that is above the peak: no code reaches it on this machine."
        if above
        else " Both lie below the peak, but a recurrence whose every step waits for the previous "
        "one's tanh, with as many stores as FMAs in its update, runs at a fraction of a dense "
        "product's rate: the kernel's own rate per CPU-second (the native table) is the bound "
        "that applies."
    )
    return " What the targets ask of this machine: " + "; ".join(parts) + "." + verdict


def _threads_ratio_text(eg: dict) -> str:
    """The default against the host-thread split and the XLA pass, same run (wall medians)."""
    parts = []
    for name in ("float64", "float32"):
        v = eg.get(name, {})
        if HOST_THREADS not in v or "xla, default" not in v or not eg.get(f"native_{name}"):
            continue
        d = v["default"]["wall_s"]
        parts.append(
            f"{name} {v[HOST_THREADS]['wall_s'] / d:.2f}x the host-thread split and "
            f"{v['xla, default']['wall_s'] / d:.2f}x the XLA pass"
        )
    return (" The default, same run: " + "; ".join(parts) + ".") if parts else ""


def _parts_table(res: dict) -> list[str]:
    """Where the lane gradient's time goes (`kernel_parts`), per network-step on one core."""
    kp = res.get("kernel_parts")
    if not kp:
        return []
    f = lambda v, d=1: "—" if v is None else f"{v:.{d}f}"
    out = [
        "",
        f"Where the lane gradient's time goes (K = {kp['K']}, Q = {kp['Q']}, one compiled call, "
        f"chunks of {kp['chunk']} lanes; CPU ns per network-step): the pass without "
        "sensitivities (the rollout and F) against the full pass, so their difference is eq. "
        "(14)'s update and eq. (13); the m = 10 tanh of a step timed alone in an XLA loop; the "
        "kernels (fusions, copies) of one loop iteration of h = 2 steps, and a bound on their "
        "fixed cost (one small fused kernel per iteration, work included). The floor is tanh "
        "plus streaming the update's bytes at the in-loop stream peak.",
        "",
        "| dtype | gradient | rollout alone | update (difference) | tanh | update GB/s (% of "
        "stream) | kernels per iteration | fixed cost ≤ ns/step | floor (M steps/CPU-s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ("float64", "float32"):
        v, b = kp[name], lane_bounds(res, name)
        out.append(
            f"| {name} | {f(v['grad_ns_per_step'])} | {f(v['loss_ns_per_step'])} | "
            f"{f(v['sensitivity_ns_per_step'])} | {f(v['tanh_ns_per_step'])} | "
            f"{f(b['sens_gbs'], 0)} ({b['sens_of_stream']:.0%}) | "
            f"{v['loop_kernels_per_iteration']} | {f(v['dispatch_ns_per_step'])} | "
            f"{f(b['floor_ns'])} ns ({f(b['bound_msteps_per_core'])}) |"
        )
    return out


# FLOP of the native kernel's tanh (float64: clamp, reduction, Estrin degree 11, 2^n, one
# division; float32: degree 5), counted from jaxdrn/_native/lanes.cc
NATIVE_TANH_FLOP = {"float64": 39, "float32": 29}


def _native_flops(ps: dict, name: str) -> int:
    """FLOP of one native-kernel gradient step: eqs. (9)-(14) and its m = 10 tanh."""
    return ps["flops_grad"] + ps["tanh"] * NATIVE_TANH_FLOP[name]


def _native_table(res: dict) -> list[str]:
    """The native kernel's parts and its roofline (results that have it)."""
    kp, eg = res.get("kernel_parts") or {}, res["ensemble_gradient"]
    names = [n for n in ("float64", "float32") if f"native_{n}" in kp]
    if not names:
        return []
    f = lambda v, d=1: "—" if v is None else f"{v:.{d}f}"
    pk, ps = res["peaks"], res["per_step"]
    out = [
        "",
        "The native kernel (`jaxdrn._native`, C++ built on first use; the default where it "
        "builds): a block of 16 members (float64; 32 in float32) in four AVX2 registers runs "
        "all Q steps with its state in L1, the XLA pass's arithmetic term for term. Its parts "
        f"(K = {kp['K']}, Q = {kp['Q']}, one call, one core, CPU ns per network-step), FLOP "
        f"per step ({ps['flops_grad']} + 10 tanh of its own) against the matmul peak per "
        "CPU-second, and its tanh's largest error against XLA:CPU's on the same 2e6 points:",
        "",
        "| dtype | gradient | rollout alone | update | 10 tanh over an array | GFLOP/CPU-s "
        "(% of matmul) | update's L1 GB/s | M steps/CPU-s | XLA lane pass, same run | "
        "tanh error (XLA's), ulp | reverse mode (its backward) | reverse M steps/CPU-s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        v, x = kp[f"native_{name}"], kp[name]
        fl = _native_flops(ps, name) / v["grad_ns_per_step"]
        out.append(
            f"| {name} | {f(v['grad_ns_per_step'])} | {f(v['loss_ns_per_step'])} | "
            f"{f(v['sensitivity_ns_per_step'])} | {f(v['tanh_ns_per_step'])} | {f(fl)} "
            f"({100 * fl / _peak(pk, 'matmul_gflops', name):.0f} %) | "
            f"{f(ps[f'bytes_grad_{name}'] / v['sensitivity_ns_per_step'], 0)} | "
            f"{f(v['grad_msteps_per_cpu_s'])} | {f(x['grad_msteps_per_cpu_s'])} | "
            f"{f(v['tanh_max_ulp'], 2)} ({f(v['xla_tanh_max_ulp'], 2)}) | "
            f"{f(v.get('reverse_ns_per_step'))} ({f(v.get('backward_ns_per_step'))}) | "
            f"{f(v.get('reverse_msteps_per_cpu_s'))} |"
        )
    ratio = [
        f"{n} {eg[n]['xla, default']['wall_s'] / eg[n]['default']['wall_s']:.2f}x"
        for n in ("float64", "float32")
        if "xla, default" in eg[n] and eg.get(f"native_{n}")
    ]
    out += [
        "",
        "Which bound applies: the rollout half is the tanh's (~40 FLOP per element, a chain "
        "that each step's feedback waits for: the four registers of a block hide its latency; "
        "its polynomial's FMAs count, its division not: measured 2026-12-22, float64, one "
        "thread, a 6-term polynomial ran 12 % faster and no division no faster, both only "
        "timed, being wrong), the update half is L1-bound (per sensitivity row and register "
        "three loads, two stores and four FMA: as many store as FMA cycles; the same "
        f"{ps['bytes_grad_float64']} B a step in float64 as the XLA pass's streams, here from "
        "L1), and nothing of the state leaves the cache. Ensemble gradient, native over the XLA "
        "lane pass, each on its default (the kernel's threads; host threads), same run: "
        + ("; ".join(ratio) if ratio else "—")
        + "."
        + _gradient_target_text(res),
        "",
        "The reverse mode (`gradient='bptt'`, lanes.cc's `run_block_reverse`): the same "
        "rollout, keeping y_j(t), c(t) and dc(t)/dc(t - d_k) of every step on a tape (1.7 MB a "
        "block at Q = 1000, float64; it grows with the record), then the adjoint recursion "
        "backwards, each gradient row summed over 16 steps in a register: one FMA and no store "
        "per row and step where eq. (14) has four FMAs and two stores, so its backward costs "
        "less than eq. (14)'s update (the table's last columns) and the rollout's tanh is most "
        "of what is left.",
    ]
    return out


def markdown(res: dict) -> str:
    """The "limits" section of RESULTS.md."""
    pk, ps = res["peaks"], res["per_step"]
    f = lambda v, d=1: "—" if v is None else f"{v:.{d}f}"
    out = [
        "Each headline kernel next to this machine's peaks, measured in the same run (m = 10, "
        f"P = {ps['P']}). Peaks: matmul {f(pk['matmul_gflops_float64'])} GFLOP/s float64, "
        f"{f(pk['matmul_gflops_float32'])} float32 (all cores{_matmul_source_text(pk)}); "
        "streaming update of cache-sized "
        f"(P, 128) arrays in an XLA loop {f(pk['stream_gbs_float64'])} GB/s per loop (by wall "
        f"time; per CPU-second {f(_peak(pk, 'matmul_gflops', 'float64'))} GFLOP float64, "
        f"{f(_peak(pk, 'matmul_gflops', 'float32'))} float32)." + _simd_text(pk) + " Per "
        f"network-step: gradient {ps['flops_grad']} FLOP and {ps['bytes_grad_float64']} B of "
        f"cache traffic (float64), Gauss-Newton {ps['flops_gn']} FLOP. Load average at start "
        f"{f(res['load_average_start'][0], 2)} on {os.cpu_count()} cores"
        + f", {f(res['load_average_end'][0], 2)} at the end, which the run's own threads raise"
        + (
            " (the machine was shared: ratios within the run are the figures to trust)."
            if res["load_average_start"][0] > 1.5
            else " (a quiet machine at the start)."
        ),
        "",
        "Per CPU-second (one core's work, robust to the other processes; the default gradient "
        "splits its members over the cores (the native kernel's threads; host threads for the "
        "XLA pass), so on a quiet machine its wall throughput is up to "
        f"{res['ensemble_gradient'].get('workers_default', 1)}x this):",
        "",
        "| kernel | M network-steps | GFLOP | % of matmul | GB | % of stream | bound |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in _roof_rows(res):
        out.append(
            f"| {r[0]} | {f(r[1])} | {f(r[2])} | {f(r[3])} | {f(r[4])} | {f(r[5])} | {r[6]} |"
        )
    out += _parts_table(res)
    out += _native_table(res)
    eg = res["ensemble_gradient"]
    out += [
        "",
        f"Ensemble gradient (K = {eg['K']}, Q = {eg['Q']}), medians of the same interleaved "
        "calls: one call on one thread (`workers=1, native_threads=1`); the default, one call "
        f"whose native kernel splits its member blocks over {eg.get('native_threads', '?')} "
        "threads of its own; the host-thread split it replaced (one part per core, each "
        "dispatched from its own host thread, one kernel thread each); the XLA lane pass in one "
        "call and split over host threads (its default). The busy OS threads' CPU seconds in "
        "the last call show whether host parts ran on two cores; the kernel's own threads end "
        "with its call and are not listed (CPU/wall shows them)." + _threads_ratio_text(eg),
        "",
    ]
    out += [
        "| dtype | variant | M steps/s (wall) | best | M steps/CPU-s | CPU/wall | "
        "CPU s per busy thread |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in ("float64", "float32"):
        for g, v in eg[name].items():
            th = ", ".join(f"{c:.2f}" for c in v.get("thread_cpu_s", [])) or "—"
            out.append(
                f"| {name} | {g} | {f(v['msteps_per_s'])} | {f(v.get('msteps_per_s_best'))} | "
                f"{f(v['msteps_per_cpu_s'])} | {f(v['cpu_over_wall'], 2)} | {th} |"
            )
    rm = res.get("reverse_mode")
    if rm:
        sp = lambda n, v: rm[n][v]["msteps_per_cpu_s"]
        slower = all(sp(n, "reverse_lanes") < sp(n, "rtrl_lanes") for n in ("float64", "float32"))
        verdict = (
            "Fewer FLOPs do not make it faster: its forward scan is the same tanh-bound rollout "
            "as RTRL's first half (see the table of parts above), and it adds a backward loop of "
            "small fused steps and stores and reloads the states; so the XLA lane pass stays "
            "RTRL's (the native kernel's own reverse mode, one loop with its state in registers "
            "and L1, is faster: the native table above)."
            if slower
            else "Reverse mode was faster here in at least one dtype (the library still uses "
            "the RTRL lanes, whose memory does not grow with Q)."
        )
        out += [
            "",
            f"Reverse mode over the lanes (K = {rm['K']}, chunks of {rm['chunk']}, one call "
            "each, written out: a forward scan storing y(t) and c(t), then the adjoint's "
            "backward scan; about 300 FLOP a step against RTRL's "
            f"{res['per_step']['flops_grad']}), M steps/CPU-s: "
            + "; ".join(
                f"{n} {f(rm[n]['reverse_lanes']['msteps_per_cpu_s'])} against lane RTRL's "
                f"{f(rm[n]['rtrl_lanes']['msteps_per_cpu_s'])} (gradient equal to "
                f"{rm[n]['max_rel_err_grad']:.1e} relative)"
                for n in ("float64", "float32")
            )
            + f"; temporaries {C.fmt_bytes(rm['float64']['reverse_temp_bytes'])} (float64), "
            "growing with Q. " + verdict,
        ]
    out += [
        "",
        f"fit_ensemble time per epoch against K (Q = {eg['Q']}; one call's wall time over its "
        "epochs, fixed costs included, the median of three calls):",
        "",
    ]
    out += [
        "| K | dtype | method | s/epoch | M steps/s | M steps/CPU-s |",
        "|---|---|---|---|---|---|",
    ]
    for r in res["fit_ensemble_scaling"]:
        grad = r.get("gradient", "rtrl")
        out.append(
            f"| {r['K']} | {r.get('dtype', 'float64')} | {r['method']}"
            f"{'' if grad == 'rtrl' else f' ({grad})'} | "
            f"{f(r['s_per_epoch'], 3)} | {f(r['msteps_per_s'], 2)} "
            f"| {f(r.get('msteps_per_cpu_s'), 2)} |"
        )
    out += [
        "",
        "Where it saturates: first-order training runs the members in lanes (the vmap hook of "
        "`jaxdrn._rtrl_lanes.member_fn`). Where the native kernel runs, `fit_ensemble` puts up "
        "to 4096 members in one block, so an epoch is one kernel call split over the cores "
        "(blocks of 256 before 2026-12-22: one call each, and the serial work between them held "
        "K = 4096 Adam at 37.5 M steps/s on this machine); its throughput climbs with K while "
        "the call's fixed cost is spread over more lanes and every core gets blocks of lanes, "
        "up to the kernel's rate above. LM runs in blocks of 64 members and levels off from "
        "K = 256: its Gauss-Newton terms run in the native kernel (J^T W J in register tiles; "
        "the lane hook row of the roofline table, "
        f"{_gn_share_text(res)}), and the rest of an epoch is trainlm's trial steps, each a "
        "Cholesky solve per member and a rollout of the block, repeated until the block's "
        "slowest member accepts (the vmapped while loop), which is why larger blocks are not "
        "faster (K = 1024: blocks of 16 / 32 / 64 / 256 / 1024 took 0.43 / 0.37 / 0.34 / 0.37 "
        "/ 0.47 s an epoch, 2026-12-22). Before 2026-12-22 the Gauss-Newton terms were the "
        "vmapped one-step scan's (the row 'vmapped per member (before)'): K = 4096 LM 1.96 M "
        "steps/s float64, 3.08 float32 on this machine. "
        + _lm_bound_text(res)
        + " LM's trial and validation losses run in the native kernel's lanes too, split over "
        "the cores. Where the "
        "XLA lane pass runs instead, first-order epochs without validation data split the "
        "members over host threads, one part per core (parts of at least two blocks, so from "
        "K = 1024 on two cores); LM is never split that way: it hung (see "
        "`jaxdrn._rtrl_lanes.in_workers`).",
    ]
    lm = res["lm_vs_pyrenn"]
    out += ["", f"Single network (Q = {lm['Q']}): one LM iteration and the first fit call", ""]
    jl = lm["jaxdrn"]["per_iteration_s"]
    first = lm["first_fit_fresh_process"].get("first_call_s")
    pr = lm.get("pyrenn", {}).get("per_iteration_s")
    out.append(
        f"jaxdrn {C.fmt_s(jl)} per iteration, pyrenn {C.fmt_s(pr)}"
        + (f" ({f(lm['pyrenn_over_jaxdrn'])}x)" if pr else " (pyrenn not installed)")
        + f"; first fit call in a fresh process {C.fmt_s(first)}."
    )
    if "breakdown" in lm:
        out += _breakdown_table(lm)
    out += [
        "",
        "LM on long records (`fit(method='lm')`; compiled temporaries of the Gauss-Newton pass: "
        "the prepared-data path `fit` uses, one block of at most 1024 steps whatever Q, and the "
        "lane pass on the raw record)",
        "",
        "| Q | s/epoch | GN temp (fit's path) | GN temp (lane pass, raw) | Q x P Jacobian |",
        "|---|---|---|---|---|",
    ]
    for r in res["long_records"]:
        out.append(
            f"| {r['Q']} | {f(r['s_per_epoch'], 3)} | {C.fmt_bytes(r['gn_temp_bytes'])} | "
            f"{C.fmt_bytes(r.get('gn_lanes_raw_temp_bytes'))} | "
            f"{C.fmt_bytes(r['jacobian_bytes_if_materialised'])} |"
        )
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    C.main(NAME, __doc__, run)
