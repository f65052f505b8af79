"""How the training programs of `fit` and `fit_ensemble` are compiled: `quick_jit`, with
XLA:CPU's quicker emitters.

`fit`'s first call is mostly compilation, and most of that is XLA:CPU turning each of the training
chunk's 85 fusions into machine code (profiled: per-fusion MLIR pipelines and LLVM). XLA:CPU
emits fusions through MLIR by default ("fusion emitters"), which here costs about twice the CPU
time of its older LLVM IR emitters. `quick_jit` compiles with the older ones
(`xla_cpu_use_fusion_emitters=False`, an option of this one compilation: JAX's global
configuration is never touched).

Measured on the shared 2-core AMD EPYC (jax 0.10.2, load 8-12, fresh processes): compiling the
LM chunk of `fit` (m = 10, Q = 1000, float64) 2.33-2.67 -> 1.28-1.32 CPU-s; a whole first `fit`
call 4.41 -> 2.31 CPU-s (medians of 7, alternated; 3 compilations instead of 6, the others gone
from `jaxdrn._train`). The compiled programs run as fast (same-process repeats, s: LM 20 epochs
0.07-0.12 either way; LM on Q = 100,000, 3 epochs, 1.44 / 1.49 vs 1.43 / 1.23; Adam, 200 epochs,
0.56 / 0.61 vs 0.61 / 0.54). Results agree to rounding, not bit for bit: some small sums round
differently. Float64 LM: bit-identical in the benchmark configuration (also MIMO and with
validation), 2.4e-12 relative in the loss after 6 epochs in tests/test_perf_kernels.py's; float64
Adam 8e-16 relative in the final loss; float32 LM can then take other steps.

`fit_ensemble` / `train_ensemble` compile their chunk the same way (2026-12-22): `identify`
compiles it about nine times a call, 7.4 -> 4.2 s of a 25 s call on a 750-sample record.

Only on the CPU backend. Where the running jaxlib no longer knows the option, the first compile
that meets the error compiles again without it, and so does every later one.
"""

import hashlib
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax

# XLA:CPU compile options of `quick_jit`, read at each call (None or {}: XLA's defaults).
CPU_OPTIONS: dict | None = {"xla_cpu_use_fusion_emitters": False}

_refused: set = set()  # option sets the running jaxlib did not know


def quick_jit(fn: Callable) -> Callable:
    """`eqx.filter_jit(fn)`, compiled on the CPU backend with `CPU_OPTIONS`.

    **Arguments:**

    - `fn`: the function (as `eqx.filter_jit` takes it).

    **Returns:**

    A callable with `fn`'s signature.
    """
    plain = eqx.filter_jit(fn)
    with_options: dict = {}  # one jitted function per option set

    def call(*args, **kwargs):
        key = tuple(sorted((CPU_OPTIONS or {}).items()))
        if not key or key in _refused or jax.default_backend() != "cpu":
            return plain(*args, **kwargs)
        if key not in with_options:
            with_options[key] = eqx.filter_jit(fn, compiler_options=dict(key))
        try:
            return with_options[key](*args, **kwargs)
        except jax.errors.JaxRuntimeError as err:
            if "compile option" not in str(err):
                raise
            _refused.add(key)  # an XLA without these options: compile as it chooses
            return plain(*args, **kwargs)

    call.__wrapped__ = fn
    call.__doc__ = fn.__doc__
    return call


def enable_compile_cache(path=None) -> str | None:
    """Keep XLA's compiled programs on disk (JAX's persistent compilation cache), so that a later
    process compiling the same programs loads them instead.

    An `identify` call on records of a thousand samples is mostly compilation (measured
    2026-12-22, 2 cores: 24 s for a 750-sample record, of which about 2 s computing); the same
    call in a new process with the cache filled took 10 s, and on a record of another length 16
    s (the programs that do not depend on the length are shared). Every program is kept, however
    quick its compilation (most of that time is hundreds of small ones); a call of that kind
    adds about 3 MB. The `jaxdrn` command enables it unless given `--no-compile-cache`. JAX's
    configuration is global: this affects every later compilation of the process.

    **Arguments:**

    - `path`: the folder; default a folder per CPU model, CPU flags and jax version (XLA:CPU
      compiles for the host's instructions, and a home folder may be shared by machines of
      several kinds) under `$JAXDRN_CACHE/xla`, else `$XDG_CACHE_HOME/jaxdrn/xla`, else
      `~/.cache/jaxdrn/xla`.

    **Returns:**

    The folder in use, or None where it could not be created (nothing is changed then). A
    cache folder the process already set (`jax_compilation_cache_dir`) is kept and returned.
    """
    current = jax.config.jax_compilation_cache_dir
    if current:
        return str(current)
    if path is None:
        from ._native import _cache_dir, _cpu  # the native kernel's cache folder and CPU key

        model, flags = _cpu()
        key = hashlib.sha256("\0".join([model, " ".join(sorted(flags)), jax.__version__]).encode())
        path = _cache_dir() / "xla" / key.hexdigest()[:16]
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return str(path)
