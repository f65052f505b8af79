"""The native CPU kernel of the lane RTRL pass (lanes.cc), built on first use and cached.

`jaxdrn._rtrl_lanes.lanes_pass` calls it for F and dF/dx (`want="grad"`), F with the
Gauss-Newton terms J^T W J and J^T W r (`want="gn"`) and F alone (`want="loss"`) when it is
usable, and runs its XLA pass otherwise. Usable means: an x86-64 CPU with AVX2 and FMA, the
default JAX backend is the CPU, a C++ compiler (`$CXX`, else `g++`) built lanes.cc against
`jax.ffi.include_dir()` and the library loaded. Any failure is logged at debug
level (logger `jaxdrn.native`) and the XLA pass runs instead.

The environment variable `JAXDRN_NATIVE` chooses: `0` never uses the kernel, `1` always does (an
error when it cannot be built), unset or `auto` uses it where it works.

The library goes to a per-user cache (`$JAXDRN_CACHE`, else `$XDG_CACHE_HOME/jaxdrn`, else
`~/.cache/jaxdrn`) under a name made from the hash of the source, the compiler's version, the
flags, the CPU and jax's version: built once per machine, never stored in the repository.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

log = logging.getLogger("jaxdrn.native")

SOURCE = Path(__file__).with_name("lanes.cc")
# -O3 and the CPU's own instructions; no -ffast-math (no reassociation: the sums keep the XLA
# pass's order, so both agree to rounding); contraction into fused multiply-adds only.
FLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-fno-math-errno", "-std=c++17",
         "-shared", "-fPIC", "-Wno-psabi"]  # fmt: skip
TARGETS = {np.dtype(np.float64): "jaxdrn_lanes_f64", np.dtype(np.float32): "jaxdrn_lanes_f32"}

_LOCK = threading.Lock()
_STATE: dict = {}  # "lib": the loaded library, or "error": why there is none


def mode() -> str:
    """`JAXDRN_NATIVE`: "0" (off), "1" (forced) or "auto" (the default)."""
    value = os.environ.get("JAXDRN_NATIVE", "auto").strip().lower()
    if value not in ("0", "1", "auto", ""):
        raise ValueError(f"JAXDRN_NATIVE must be 0, 1 or auto; got {value!r}.")
    return value or "auto"


def _cpu() -> tuple[str, set]:
    """The CPU's model name and flags (Linux /proc/cpuinfo; empty elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor(), set()
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and not model:
            model = value.strip()
        if key.strip() == "flags" and not flags:
            flags = set(value.split())
    return model, flags


def _cache_dir() -> Path:
    if os.environ.get("JAXDRN_CACHE"):
        return Path(os.environ["JAXDRN_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxdrn"


def _build() -> ctypes.CDLL:
    """Compile lanes.cc (or reuse the cached build), load it and register its FFI targets."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        raise RuntimeError(f"not an x86-64 CPU ({platform.machine()})")
    model, flags = _cpu()
    if not {"avx2", "fma"} <= flags:
        raise RuntimeError("the CPU lacks AVX2 or FMA")
    cxx = shutil.which(os.environ.get("CXX", "g++"))
    if cxx is None:
        raise RuntimeError("no C++ compiler (set CXX)")
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=60)
    key = hashlib.sha256()
    parts = [SOURCE.read_bytes(), version.stdout.encode(), " ".join(FLAGS).encode()]
    parts += [model.encode(), " ".join(sorted(flags)).encode(), jax.__version__.encode()]
    for part in parts:
        key.update(part)
        key.update(b"\0")
    cache = _cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    lib = cache / f"lanes-{key.hexdigest()[:20]}.so"
    if not lib.exists():
        # build beside the target and rename: processes building at once never see half a file
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
        os.close(fd)
        cmd = [cxx, *FLAGS, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            os.unlink(tmp)
            raise RuntimeError(f"compiling {SOURCE.name} failed: {done.stderr[-2000:]}")
        os.replace(tmp, lib)
        log.debug("built %s", lib)
    handle = ctypes.CDLL(str(lib))
    for name in TARGETS.values():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(handle, name)), platform="cpu")
    return handle


def library() -> ctypes.CDLL | None:
    """The loaded kernel library, building it once per process; None (logged) where it fails."""
    with _LOCK:
        if "lib" not in _STATE and "error" not in _STATE:
            try:
                _STATE["lib"] = _build()
            except Exception as err:  # any failure means: run the XLA pass
                _STATE["error"] = f"{type(err).__name__}: {err}"
                log.debug("native lane kernel unavailable, using the XLA pass: %s", _STATE["error"])
        return _STATE.get("lib")


def usable(dtype, configured: bool = True) -> bool:
    """Whether `lanes_pass` runs the native kernel for this dtype (see the module docstring).

    **Arguments:**

    - `dtype`: the parameters' dtype (float32 or float64).
    - `configured`: whether the network configuration is one the kernel handles.

    **Returns:**

    True to run the kernel; False for the XLA pass. With `JAXDRN_NATIVE=1`, a case the kernel
    cannot run raises RuntimeError instead.
    """
    chosen = mode()
    if chosen == "0":
        return False
    why = None
    if np.dtype(dtype) not in TARGETS:
        why = f"dtype {np.dtype(dtype)}"
    elif not configured:
        why = "a configuration without feedback"
    elif jax.default_backend() != "cpu":
        why = f"the {jax.default_backend()} backend"
    elif library() is None:
        why = _STATE["error"]
    if why is None:
        return True
    if chosen == "1":
        raise RuntimeError(f"JAXDRN_NATIVE=1 but the native lane kernel cannot run: {why}")
    log.debug("native lane kernel not used (%s)", why)
    return False


def tanh(x, out=None) -> np.ndarray:
    """The kernel's tanh of a float32 or float64 NumPy array (for measuring its error and
    speed; `out`: a contiguous array of x's shape and dtype to write into)."""
    lib = library()
    if lib is None:
        raise RuntimeError(f"the native lane kernel is unavailable: {_STATE['error']}")
    x = np.ascontiguousarray(x)
    y = np.empty_like(x) if out is None else out
    if y.shape != x.shape or y.dtype != x.dtype or not y.flags.c_contiguous:
        raise ValueError("`out` must be a contiguous array of x's shape and dtype.")
    fn = {np.dtype(np.float64): lib.jaxdrn_tanh_f64, np.dtype(np.float32): lib.jaxdrn_tanh_f32}
    fn[x.dtype](x.ctypes.data_as(ctypes.c_void_p), y.ctypes.data_as(ctypes.c_void_p),
                ctypes.c_int64(x.size))  # fmt: skip
    return y


# Lanes of one kernel block (four AVX2 registers: lanes.cc's block_lanes).
BLOCK_LANES = {np.dtype(np.float64): 16, np.dtype(np.float32): 32}


def reverse_tape_bytes(steps: int, hidden: int, delays: int, dtype) -> int:
    """Bytes of the reverse-mode tape of one kernel block: y_1..y_m, c and dc/dc(t - d_k) of
    every step (each kernel thread holds one while its call runs).

    **Arguments:**

    - `steps`: time steps of all experiments together.
    - `hidden`: hidden units m.
    - `delays`: the number of feedback delays.
    - `dtype`: float32 or float64.

    **Returns:** the bytes, an int.
    """
    dtype = np.dtype(dtype)
    return int(steps) * (int(hidden) + 1 + int(delays)) * BLOCK_LANES[dtype] * dtype.itemsize


def lanes_call(
    xs, streams, *, hidden: int, delays, want: str, threads: int = 1, reverse: bool = False
):
    """F (and dF/dx, or the Gauss-Newton terms) of K members by the native kernel.

    **Arguments:**

    - `xs`: flat parameters (K, P), ravel_pytree order of one member.
    - `streams`: per experiment (z_in (Q, di), normalised targets (Q,), weights (Q,), c0 (h,)),
        with c0[k] = c(-1 - k).
    - `hidden`: hidden units m.
    - `delays`: the feedback delays (each in 1..h).
    - `want`: `"grad"`, `"gn"` or `"loss"`.
    - `threads`: threads the kernel splits its member blocks over.
    - `reverse`: with `want="grad"`, compute dF/dx by reverse mode (the adjoint recursion,
        lanes.cc's `run_block_reverse`: the same F bit for bit and the gradient to rounding,
        faster, with a tape of `reverse_tape_bytes` per kernel thread) instead of eq. (14).

    **Returns:** `(F (K,),)`, `(F, dF/dx (K, P))` or `(F, J^T W J (K, P, P), J^T W r (K, P))`.
    """
    dtype = xs.dtype
    k, p = xs.shape
    zin = jnp.concatenate([s[0] for s in streams]).astype(dtype)
    yn = jnp.concatenate([s[1] for s in streams]).astype(dtype)
    wt = jnp.concatenate([s[2] for s in streams]).astype(dtype)
    c0 = jnp.stack([s[3] for s in streams]).astype(dtype)
    off = np.cumsum([0] + [s[0].shape[0] for s in streams]).astype(np.int64)
    code = {"loss": 0, "grad": 1, "gn": 2}[want]
    if reverse:
        if want != "grad":
            raise ValueError(f"`reverse` applies to want='grad' only; got want={want!r}.")
        code = 3
    shapes = [(k,), (k, p) if code else (1,), (k, p, p) if code == 2 else (1,)]
    out = tuple(jax.ShapeDtypeStruct(s, dtype) for s in shapes)
    call = jax.ffi.ffi_call(TARGETS[np.dtype(dtype)], out, vmap_method="sequential")
    f, g, jtj = call(xs, zin, yn, wt, c0, jnp.asarray(off), m=np.int64(hidden),
                     delays=np.asarray(delays, np.int64), want=np.int64(code),
                     threads=np.int64(threads))  # fmt: skip
    if want == "loss":
        return (f,)
    # the kernel sums 2 w r s (eq. 13); J^T W r is half of it, exactly (a power of two)
    return (f, g) if want == "grad" else (f, jtj, 0.5 * g)
