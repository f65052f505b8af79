"""Grey-box identification: cost of the plant's sensitivities, and time to fit 3 and 10 parameters.

One sensitivity pass is the residuals r (N = 2 Q) and their Jacobian J = dr/dx (N x P) of the
servoed robot's free-run simulation (default robot's deterministic part, P servo (kd = 0),
dt = 0.05 s, 10 RK4 substeps), computed four ways, each jitted, median of several calls:

- forward sensitivities (`PhysicsProblem.gauss_newton`: `jax.jvp` of the `lax.scan` rollout,
  vmapped over the P unit tangents; what `fit_physics` uses);
- central finite differences (2 P + 1 simulations, vmapped);
- reverse mode, the whole J (`jax.jacrev`: N cotangents through the reversed scan);
- reverse mode, the gradient only (one `jax.grad` of F: enough for first-order methods, not LM).

Each is reported as a multiple of one plain simulation, and per sample and per parameter. Then
the wall time of `fit_physics` for 3 parameters (payload, armature resistance per joint) and 10
(payload, J2, and per joint R, J_a, B_d, Coulomb friction) from 1000 samples with 1e-3 rad noise,
starting 30 % away: first call (with compilation) and a second call (compiled).

Run: ``python benchmarks/physics.py [--quick]``; writes ``results/physics.json``.
"""

from __future__ import annotations

import time

import _common as C
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxdrn
from jaxdrn._physics_data import prepare_records

DT = 0.05
SETS = {
    3: lambda r: (r.arm.mT, r.motors.R),
    10: lambda r: (r.arm.mT, r.arm.J2, r.motors.R, r.motors.J_a, r.B_d, r.uncertainty.Fc),
}


def _truth():
    det = jaxdrn.deterministic_part(jaxdrn.default_robot())
    # per-joint Coulomb friction, so that 10 parameters are per-joint where it makes sense
    fc = jnp.array([0.3, 0.25])
    return eqx.tree_at(lambda r: r.uncertainty.Fc, det, fc)


def _data(robot, q, noise=1e-3, seed=0):
    u = jaxdrn.make_signal("aprbs", seed, q, dt=DT, amplitude=9.0, hold_min=5, hold_max=20)
    th = jaxdrn.simulate(robot, u, dt=DT, servo=jaxdrn.PDServo()).theta
    return u, th + noise * jax.random.normal(jax.random.PRNGKey(seed + 1), th.shape)


def sensitivity_costs(q: int, repeats: int) -> dict:
    truth = _truth()
    servo = jaxdrn.PDServo()
    u, th = _data(truth, q)
    out = {}
    for p, where in SETS.items():
        problem, _ = jaxdrn.physics_problem(truth, where, dt=DT, servo=servo)
        data = prepare_records(truth, u, th, dt=DT, dtype=jnp.float64)
        out[str(p)] = _costs(problem, data, problem.coordinates(where(truth)), q, repeats)
    return out


def _costs(problem, data, x, q: int, repeats: int) -> dict:
    p = x.shape[0]
    res = lambda z: problem.residuals(z, data)  # noqa: E731
    eps = 1e-6
    steps = jnp.concatenate([jnp.zeros((1, p)), eps * jnp.eye(p), -eps * jnp.eye(p)])
    fns = {
        "simulation": jax.jit(res),
        "forward (fit_physics)": jax.jit(lambda z: problem.gauss_newton(z, data)),
        "finite differences": jax.jit(lambda z: jax.vmap(lambda s: res(z + s))(steps)),
        "reverse, whole J": jax.jit(jax.jacrev(res)),
        "reverse, gradient only": jax.jit(jax.grad(lambda z: problem.loss(z, data))),
    }
    row = {}
    for name, fn in fns.items():
        t = time.perf_counter()
        C.block(fn(x))
        compile_s = time.perf_counter() - t
        timing = C.time_median(lambda fn=fn: fn(x), repeats=repeats, max_seconds=20)
        row[name] = dict(timing, compile_s=compile_s)
    base = row["simulation"]["median_s"]
    for r in row.values():
        r["x_simulation"] = r["median_s"] / base
        r["per_sample_s"] = r["median_s"] / q
        r["per_sample_per_param_s"] = r["median_s"] / (q * p)
    return row


def fit_times(q: int, runs: int) -> dict:
    truth = _truth()
    servo = jaxdrn.PDServo()
    u, th = _data(truth, q)
    out = {}
    for p, where in SETS.items():
        start = tuple(jnp.asarray(v) * 1.3 for v in where(truth))
        guess = eqx.tree_at(where, truth, start)
        walls, res = [], None
        for _ in range(runs):
            t = time.perf_counter()
            res = jaxdrn.fit_physics(guess, u, th, dt=DT, where=where, servo=servo)
            walls.append(time.perf_counter() - t)
        values = np.concatenate([np.ravel(v) for v in res.params])
        stds = np.concatenate([np.ravel(v) for v in res.std])
        true = np.concatenate([np.ravel(v) for v in where(truth)])
        out[str(p)] = {
            "first_call_s": walls[0],
            "compiled_call_s": float(np.median(walls[1:])) if runs > 1 else None,
            "epochs": len(res.history["loss"]) - 1,
            "stop_reason": str(res.stop_reason),
            "max_rel_error": float(np.max(np.abs(values / true - 1))),
            "max_error_in_std": float(np.max(np.abs(values - true) / stds)),
            "names": list(res.names),
        }
    return out


def run(quick: bool) -> dict:
    q = 200 if quick else 1000
    result = {
        "Q": q,
        "note": "machine shared with other jobs while measured; ratios are within one run",
        "sensitivity": sensitivity_costs(q, 2 if quick else 7),
        "fit": fit_times(q, 2 if quick else 3),
    }
    rows = result["sensitivity"]
    result["summary"] = {
        f"P={p} forward J / simulation": rows[p]["forward (fit_physics)"]["x_simulation"]
        for p in rows
    }
    return result


def markdown(result: dict) -> str:
    """RESULTS.md section: sensitivity costs and fit times."""
    lines = [
        f"Q = {result['Q']} samples; {result['note']}.", "",
        "| P | method | median | x simulation | per sample per parameter | compile |",
        "|---|---|---|---|---|---|",
    ]  # fmt: skip
    for p, rows in result["sensitivity"].items():
        for name, r in rows.items():
            lines.append(
                f"| {p} | {name} | {C.fmt_s(r['median_s'])} | {r['x_simulation']:.1f} | "
                f"{C.fmt_s(r['per_sample_per_param_s'])} | {C.fmt_s(r['compile_s'])} |"
            )
    lines += ["", "| P | first call (compile incl.) | compiled call | epochs | max rel. error |",
              "|---|---|---|---|---|"]  # fmt: skip
    for p, r in result["fit"].items():
        lines.append(
            f"| {p} | {C.fmt_s(r['first_call_s'])} | {C.fmt_s(r['compiled_call_s'])} | "
            f"{r['epochs']} | {r['max_rel_error']:.2%} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    C.main("physics", __doc__, run)
