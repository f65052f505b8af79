"""Small helpers shared by the tests."""

import equinox as eqx
import jax
import numpy as np


def tree_allclose(x, y, *, rtol=1e-7, atol=1e-9) -> bool:
    """True when two PyTrees have the same structure and allclose leaves."""
    return bool(eqx.tree_equal(x, y, typematch=False, rtol=rtol, atol=atol))


def central_difference(f, x, eps=1e-6):
    """Central finite-difference gradient of a scalar function of a flat float64 array."""
    x = np.asarray(x, dtype=np.float64)
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = eps
        g.flat[i] = (float(f(x + e)) - float(f(x - e))) / (2 * eps)
    return g


def flat(tree):
    """Concatenate the inexact-array leaves of a PyTree into one flat NumPy array."""
    leaves = jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_inexact_array))
    return np.concatenate([np.ravel(np.asarray(leaf)) for leaf in leaves])


def load_example(name: str):
    """Import `examples/<name>.py` as a module (the examples are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def first_order_plant(q, seed, y0=-2.0, noise=0.01, **names):
    """A nonlinear first-order plant started away from rest (at `y0`), with sensor noise, as an
    IOData record (dt = 0.1); `names` go to IOData (`input_names`, `output_names`)."""
    import jaxdrn

    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-2, 2, size=q // 10 + 1), 10)[:q]
    y = np.zeros(q)
    y[0] = y0
    for t in range(q - 1):
        y[t + 1] = 0.85 * y[t] + 0.4 * np.tanh(1.5 * u[t])
    return jaxdrn.IOData(u, y + noise * rng.normal(size=q), 0.1, **names)
