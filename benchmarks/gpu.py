"""The headline kernels on a GPU, where one is present (the same code paths as on the CPU).

Measured, float64 and float32, m = 10, Q = 1000:
- `ensemble_loss_and_grad` at K = 4096 (the lane kernel; on a GPU all members in one chunk,
  `chunk=K`, since the lane axis is what a GPU parallelises), network-steps/s;
- the lane hook under `vmap` for the Gauss-Newton terms (LM) at K = 4096;
- `fit_ensemble` (Adam and LM) time per epoch at K = 4096;
- one `fit` LM iteration (K = 1; latency-bound on any device).

Without a GPU the script records why it skipped and exits cleanly (the tests never need one).
The card's name comes from `jax.devices("gpu")[0].device_kind`.

Run: ``python benchmarks/gpu.py [--quick]``; writes ``benchmarks/results/gpu.json``.
"""

from __future__ import annotations

import time

import _common as C
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

import jaxdrn
from jaxdrn._loss import as_dataset
from jaxdrn._rtrl_lanes import member_fn

NAME = "gpu"
M = 10


def gpu_devices() -> list:
    """The GPUs JAX sees (empty when there are none or no GPU backend is installed)."""
    try:
        return jax.devices("gpu")
    except RuntimeError:
        return []


def _signals(q: int, dtype):
    t = np.arange(q)
    u = np.sin(0.05 * t) + 0.3 * np.sin(0.011 * t)
    return jnp.asarray(u[:, None], dtype), jnp.asarray((0.5 * np.cos(0.03 * t))[:, None], dtype)


def _throughput(fn, steps: int, repeats: int) -> dict:
    t = C.time_median(fn, repeats=repeats)
    return {**t, "msteps_per_s": steps / t["median_s"] / 1e6}


def run(quick: bool = False) -> dict:
    gpus = gpu_devices()
    res: dict = {"quick": quick, "m": M}
    if not gpus:
        res["skipped"] = "no GPU available to JAX in this process (jax.devices('gpu') is empty)"
        res["summary"] = {"status": res["skipped"]}
        print(res["skipped"])
        return res
    dev = gpus[0]
    res["card"] = dev.device_kind
    res["device"] = str(dev)
    k, q = (256, 200) if quick else (4096, 1000)
    reps = 3 if quick else 5
    res["K"], res["Q"] = k, q
    with jax.default_device(dev):
        for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
            models = jaxdrn.init_ensemble(jax.random.split(jax.random.key(0), k), M, dtype=dt)
            u, y = _signals(q, dt)
            grad = jax.jit(lambda mm, u=u, y=y: jaxdrn.ensemble_loss_and_grad(mm, u, y, chunk=k))
            res[f"ensemble_grad_{name}"] = _throughput(lambda g=grad, mm=models: g(mm), k * q, reps)
            template = jax.tree_util.tree_map(lambda a: a[0], models)
            xs = jax.vmap(lambda mm: ravel_pytree(mm)[0])(models)
            data = as_dataset(template, u, y)
            gn = jax.jit(jax.vmap(lambda x, t=template, d=data: member_fn(t, "gn", chunk=k)(x, d)))
            res[f"gauss_newton_{name}"] = _throughput(lambda g=gn, x=xs: g(x), k * q, reps)
            print(name, res[f"ensemble_grad_{name}"]["msteps_per_s"], flush=True)
        models = jaxdrn.init_ensemble(jax.random.split(jax.random.key(1), k), M)
        u, y = _signals(q, jnp.float64)
        for method in ("adam", "lm"):
            # one optimiser object per method, so the timed call reuses the compiled program
            opt = optax.adam(1e-2) if method == "adam" else jaxdrn.LevenbergMarquardt()
            kw = dict(optimiser=opt, stopping=jaxdrn.Stopping(epochs=3))
            C.block(jaxdrn.fit_ensemble(models, u, y, **kw).models)
            t0 = time.perf_counter()
            out = jaxdrn.fit_ensemble(models, u, y, **kw)
            C.block(out.models)
            wall = time.perf_counter() - t0
            done = int(np.nanmax(np.sum(np.isfinite(out.history["loss"]), axis=1)))
            res[f"fit_ensemble_{method}_s_per_epoch"] = wall / max(done, 1)
        model = jaxdrn.DRN(M, key=jax.random.key(2))
        kw = dict(optimiser=jaxdrn.LevenbergMarquardt(), stopping=jaxdrn.Stopping(epochs=10))
        jaxdrn.fit(model, u, y, **kw)
        t = C.time_median(lambda: jaxdrn.fit(model, u, y, **kw).model, repeats=3)
        res["fit_lm_per_iteration_s"] = t["median_s"] / 10
    res["summary"] = {
        "card": res["card"],
        "grad_float64_msteps_per_s": res["ensemble_grad_float64"]["msteps_per_s"],
        "grad_float32_msteps_per_s": res["ensemble_grad_float32"]["msteps_per_s"],
        "gn_float64_msteps_per_s": res["gauss_newton_float64"]["msteps_per_s"],
        "fit_ensemble_adam_s_per_epoch": res["fit_ensemble_adam_s_per_epoch"],
        "fit_ensemble_lm_s_per_epoch": res["fit_ensemble_lm_s_per_epoch"],
        "fit_lm_per_iteration_s": res["fit_lm_per_iteration_s"],
    }
    return res


def markdown(res: dict) -> str:
    """The GPU section of RESULTS.md (or the reason it was skipped)."""
    if "skipped" in res:
        return f"Not run on a GPU: {res['skipped']}.\n"
    s = res["summary"]
    f = lambda v: f"{v:.1f}"
    return (
        f"On {s['card']} (K = {res['K']}, Q = {res['Q']}, m = {res['m']}): ensemble gradient "
        f"{f(s['grad_float64_msteps_per_s'])} M network-steps/s float64, "
        f"{f(s['grad_float32_msteps_per_s'])} float32; Gauss-Newton terms "
        f"{f(s['gn_float64_msteps_per_s'])} M/s float64; fit_ensemble "
        f"{C.fmt_s(s['fit_ensemble_adam_s_per_epoch'])} (Adam) and "
        f"{C.fmt_s(s['fit_ensemble_lm_s_per_epoch'])} (LM) per epoch; one fit LM iteration "
        f"{C.fmt_s(s['fit_lm_per_iteration_s'])}.\n"
    )


if __name__ == "__main__":
    C.main(NAME, __doc__, run)
