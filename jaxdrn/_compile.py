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

from collections.abc import Callable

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
