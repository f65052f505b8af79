"""Tests run in float64 (the library itself never touches JAX's global config).

Most of the suite's time is XLA compiling many small programs once each, not running them. Two
XLA:CPU options change how fast the compiler works and what the programs compute only by rounding
(a DRN gradient and a robot trajectory differed in the last digit), which every tolerance here
allows:
- the backend optimisation level 0: about 15-30 % less CPU time per file;
- the LLVM IR emitters instead of the fusion emitters (`--xla_cpu_use_fusion_emitters=false`, what
  `jaxdrn._compile.quick_jit` uses for `fit`'s training chunk): test_simulate.py and test_faults.py
  together took 115 s instead of 167 s (118 against 197 CPU-s, one process, quiet machine).
Both are set before the first computation initialises the backend; an explicit value of either in
the user's XLA_FLAGS is kept (`XLA_FLAGS=--xla_cpu_use_fusion_emitters=true pytest` tests the
default emitters).
"""

import os

_flags = os.environ.get("XLA_FLAGS", "")
if "--xla_backend_optimization_level" not in _flags:
    _flags += " --xla_backend_optimization_level=0"
if "--xla_cpu_use_fusion_emitters" not in _flags:
    _flags += " --xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = _flags.strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
