"""Benchmark-local references: the data, a plain NumPy DRN, pyrenn's weight layout, and adapters.

The DRN of eqs. (9)–(11) with parameters as a dict ``{"w1": (m, 2), "w3": (m, 2), "b1": (m,),
"w2": (m,), "b2": ()}`` — the field names of issue 3. ``drn_numpy`` is the independent NumPy
implementation that pyrenn's forward pass is checked against. ``jax_rollout`` / ``jax_rtrl`` are
small hand-written JAX versions used only as a yardstick for jaxdrn's own implementation (and as a
stand-in while jaxdrn's model is not there); results from them are labelled "reference".
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

FIELDS = ("w1", "w3", "b1", "w2", "b2")


# ---------------------------------------------------------------- data


def synthetic_data(Q: int = 1000, *, seed: int = 0) -> dict[str, Any]:
    """A SISO record of a stable 2nd-order linear system under random steps (fallback)."""
    rng = np.random.default_rng(seed)
    n_steps = max(Q // 50, 2)
    levels = rng.uniform(-1.0, 1.0, n_steps)
    u = np.repeat(levels, -(-Q // n_steps))[:Q]
    y = np.zeros(Q)
    for t in range(Q):
        y1 = y[t - 1] if t >= 1 else 0.0
        y2 = y[t - 2] if t >= 2 else 0.0
        u1 = u[t - 1] if t >= 1 else 0.0
        y[t] = 1.6 * y1 - 0.68 * y2 + 0.05 * u[t] + 0.03 * u1
    return {"u": u, "y": y, "source": "synthetic 2nd-order linear system, random steps"}


def identification_data(Q: int | None = None, *, seed: int = 0, joint: int = 0) -> dict[str, Any]:
    """The paper's identification data (``jaxdrn.make_dataset()`` defaults, joint 1), else
    synthetic.

    Returns float64 NumPy arrays ``{"u", "y", "u_val", "y_val"}`` and ``"source"``; with ``Q`` the
    records are cut (or tiled) to ``Q`` samples.
    """
    try:
        try:
            from jaxdrn import make_dataset  # type: ignore[attr-defined]

            where = "jaxdrn.make_dataset()"
        except ImportError:  # written but not exported yet
            from jaxdrn._experiment import make_dataset  # type: ignore[import-not-found]

            where = "jaxdrn._experiment.make_dataset()"
        ds = make_dataset()
        out = {
            k: np.asarray(getattr(ds, f), dtype=np.float64)[:, joint]
            for k, f in (("u", "u_train"), ("y", "y_train"), ("u_val", "u_val"), ("y_val", "y_val"))
        }
        out["source"] = f"{where}, joint {joint + 1}"
    except Exception as err:  # noqa: BLE001 - fall back, and say why
        out = synthetic_data(Q or 1000, seed=seed)
        val = synthetic_data(Q or 1000, seed=seed + 1)
        out["u_val"], out["y_val"] = val["u"], val["y"]
        out["source"] += f" (make_dataset unavailable: {type(err).__name__}: {err})"[:300]
    if Q is not None:
        for k in ("u", "y", "u_val", "y_val"):
            out[k] = np.tile(out[k], -(-Q // len(out[k])))[:Q]
    return out


# ---------------------------------------------------------------- NumPy DRN and pyrenn layout


def random_params(m: int, *, seed: int = 0, scale: float = 0.5) -> dict[str, np.ndarray]:
    """Random DRN weights in [-scale, scale] (pyrenn's initialisation for scale 0.5)."""
    rng = np.random.default_rng(seed)
    return {
        "w1": rng.uniform(-scale, scale, (m, 2)),
        "w3": rng.uniform(-scale, scale, (m, 2)),
        "b1": rng.uniform(-scale, scale, m),
        "w2": rng.uniform(-scale, scale, m),
        "b2": np.float64(rng.uniform(-scale, scale)),
    }


def drn_numpy(p: dict[str, np.ndarray], u: np.ndarray) -> np.ndarray:
    """Closed-loop output of eqs. (9)–(11), zero initial conditions, one step at a time."""
    c = np.zeros(len(u))
    for t in range(len(u)):
        p1 = u[t - 1] if t >= 1 else 0.0
        c1 = c[t - 1] if t >= 1 else 0.0
        c2 = c[t - 2] if t >= 2 else 0.0
        n = p["w1"][:, 0] * u[t] + p["w1"][:, 1] * p1 + p["w3"][:, 0] * c1 + p["w3"][:, 1] * c2
        c[t] = p["w2"] @ np.tanh(n + p["b1"]) + p["b2"]  # eqs. (9)-(11)
    return c


def params_to_pyrenn_w(p: dict[str, np.ndarray]) -> np.ndarray:
    """pyrenn's weight vector for ``CreateNN([1, m, 1], dIn=[0, 1], dIntern=[], dOut=[1, 2])``.

    pyrenn orders, layer by layer: input weights IW[1,1,d] for d in dIn, then recurrent weights
    LW[1,2,d] (output -> layer 1) for d in dOut, then b[1]; then LW[2,1,0] and b[2]. Each matrix is
    flattened column-major; all of them here are vectors of length m (or 1).
    """
    return np.concatenate(
        [
            p["w1"][:, 0],
            p["w1"][:, 1],
            p["w3"][:, 0],
            p["w3"][:, 1],
            p["b1"],
            p["w2"],
            np.atleast_1d(p["b2"]),
        ]
    ).astype(np.float64)


def pyrenn_w_to_params(w: np.ndarray, m: int) -> dict[str, np.ndarray]:
    """Inverse of :func:`params_to_pyrenn_w`."""
    w = np.asarray(w, dtype=np.float64)
    s = [w[i * m : (i + 1) * m] for i in range(6)]
    return {
        "w1": np.stack([s[0], s[1]], 1),
        "w3": np.stack([s[2], s[3]], 1),
        "b1": s[4],
        "w2": s[5],
        "b2": np.float64(w[6 * m]),
    }


def pyrenn_layout_from_net(net) -> dict[str, np.ndarray]:
    """Read pyrenn's own matrices (``w2Wb``) by name, independent of the vector order above."""
    import pyrenn

    IW, LW, b = pyrenn.w2Wb(net)
    return {
        "w1": np.concatenate([IW[1, 1, 0], IW[1, 1, 1]], 1),
        "w3": np.concatenate([LW[1, 2, 1], LW[1, 2, 2]], 1),
        "b1": np.asarray(b[1]),
        "w2": np.asarray(LW[2, 1, 0])[0],
        "b2": np.float64(b[2][0]),
    }


# ---------------------------------------------------------------- JAX reference implementation


def jax_params(p: dict[str, np.ndarray]) -> dict[str, jax.Array]:
    return {k: jnp.asarray(v, dtype=jnp.float64) for k, v in p.items()}


def jax_rollout(p, u):
    """Closed-loop rollout of eqs. (9)–(11) with ``lax.scan`` (reference)."""

    def step(carry, ut):
        p1, c1, c2 = carry
        n = p["w1"] @ jnp.stack([ut, p1]) + p["w3"] @ jnp.stack([c1, c2]) + p["b1"]
        c = p["w2"] @ jnp.tanh(n) + p["b2"]
        return (ut, c, c1), c

    z = jnp.zeros((), u.dtype)
    return jax.lax.scan(step, (z, z, z), u)[1]


def jax_rtrl(p, u, y, *, jacobian: bool = False):
    """Eq. (14) forward in time, reference: F, gradient (and outputs c, Jacobian rows dc(t)/dx).

    At each step one reverse pass of the scalar output gives all explicit derivatives
    ∂ᵉc/∂x, ∂ᵉc/∂c(t−1), ∂ᵉc/∂c(t−2) at once; the total sensitivities of c(t−1), c(t−2) are
    carried as flat vectors of length P.
    """
    flat, unravel = ravel_pytree(p)

    def cell(x, ut, p1, c1, c2):
        q = unravel(x)
        n = q["w1"] @ jnp.stack([ut, p1]) + q["w3"] @ jnp.stack([c1, c2]) + q["b1"]
        return q["w2"] @ jnp.tanh(n) + q["b2"]

    def step(carry, inp):
        p1, c1, c2, s1, s2, F, g = carry
        ut, yt = inp
        c, (gx, g1, g2) = jax.value_and_grad(cell, argnums=(0, 3, 4))(flat, ut, p1, c1, c2)
        s = gx + g1 * s1 + g2 * s2  # eq. (14)
        e = c - yt
        return (ut, c, c1, s, s1, F + e * e, g + 2 * e * s), ((c, s) if jacobian else None)

    z = jnp.zeros((), u.dtype)
    zs = jnp.zeros_like(flat)
    (_, _, _, _, _, F, g), rows = jax.lax.scan(step, (z, z, z, zs, zs, z, zs), (u, y))
    return (F, unravel(g), rows) if jacobian else (F, unravel(g))


def rtrl_ensemble(p, u, y, *, chunk: int = 128):
    """Eq. (14) for K networks at once, the ensemble axis last and processed in cache-sized chunks.

    ``p`` holds stacked weights with a leading K axis (as ``vmap`` would take them). Written for
    the benchmark as a yardstick of what XLA:CPU reaches: closed-form explicit derivatives
    (dc/dn = w2 (1 - h^2), ...), elementwise ops only (no batched ``dot_general``), the sensitivity
    arrays laid out (P, chunk) so each step touches a few contiguous, cache-resident arrays.
    Returns F (K,) and the flat gradient (K, P) in the order w1[:,0], w1[:,1], w3[:,0], w3[:,1],
    b1, w2, b2.
    """
    K, m = p["b1"].shape
    chunk = min(chunk, K)
    if K % chunk:
        raise ValueError(f"K = {K} must be a multiple of chunk = {chunk}")
    # (n_chunks, ..., chunk): ensemble axis last inside a chunk.
    lay = lambda a: jnp.moveaxis(a.reshape((K // chunk, chunk) + a.shape[1:]), 1, -1)
    w1, w3, b1, w2, b2 = (lay(p[k]) for k in FIELDS)

    def one_chunk(w):
        w1, w3, b1, w2, b2 = w

        def step(carry, inp):
            p1, c1, c2, s1, s2, F, g = carry
            ut, yt = inp
            h = jnp.tanh(w1[:, 0] * ut + w1[:, 1] * p1 + w3[:, 0] * c1 + w3[:, 1] * c2 + b1)
            c = jnp.sum(w2 * h, 0) + b2
            dn = w2 * (1 - h * h)  # dc/dn_j
            ex = jnp.concatenate(
                [dn * ut, dn * p1, dn * c1, dn * c2, dn, h, jnp.ones_like(c)[None]]
            )
            s = ex + jnp.sum(dn * w3[:, 0], 0) * s1 + jnp.sum(dn * w3[:, 1], 0) * s2  # eq. (14)
            e = c - yt
            return (jnp.full_like(c, ut), c, c1, s, s1, F + e * e, g + 2 * e * s), None

        z = jnp.zeros((chunk,), u.dtype)
        zs = jnp.zeros((6 * m + 1, chunk), u.dtype)
        (_, _, _, _, _, F, g), _ = jax.lax.scan(step, (z, z, z, zs, zs, z, zs), (u, y))
        return F, g

    F, g = jax.lax.map(one_chunk, (w1, w3, b1, w2, b2))
    return F.reshape(K), jnp.moveaxis(g, -1, 1).reshape(K, 6 * m + 1)


def jax_loss(p, u, y):
    e = jax_rollout(p, u) - y
    return e @ e  # eq. (12)


def lm_reference(p, u, y, iterations: int, *, mu0=1e-3, mu_dec=0.1, mu_inc=10.0, mu_max=1e10):
    """``iterations`` Levenberg–Marquardt steps on RTRL Jacobians, trainlm's mu rules (reference).

    Returns the final parameters and the loss after each iteration.
    """
    flat, unravel = ravel_pytree(p)
    n = flat.size

    def iteration(carry, _):
        x, mu = carry
        F, _, (c, J) = jax_rtrl(unravel(x), u, y, jacobian=True)
        e = c - y
        H, g = J.T @ J, J.T @ e

        def trial(state):
            mu, _, _ = state
            dx = jnp.linalg.solve(H + mu * jnp.eye(n), -g)
            return mu, x + dx, jax_loss(unravel(x + dx), u, y)

        def rejected(state):
            mu, _, Fnew = state
            return (Fnew >= F) & (mu < mu_max)

        mu, xn, Fnew = jax.lax.while_loop(
            rejected, lambda s: trial((s[0] * mu_inc, s[1], s[2])), trial((mu, x, F))
        )
        ok = Fnew < F
        return (jnp.where(ok, xn, x), jnp.where(ok, mu * mu_dec, mu)), jnp.where(ok, Fnew, F)

    (x, _), hist = jax.lax.scan(
        iteration, (flat, jnp.asarray(mu0, flat.dtype)), None, length=iterations
    )
    return unravel(x), hist


# ---------------------------------------------------------------- jaxdrn adapters


def jaxdrn_api() -> dict[str, Any]:
    """What jaxdrn exports today among the names the benchmarks use (issue 3)."""
    import jaxdrn

    names = ("DRN", "loss_and_grad", "jacobian", "fit", "fit_ensemble", "make_dataset", "paper_drn",
             "LevenbergMarquardt", "Stopping")  # fmt: skip
    return {n: getattr(jaxdrn, n) for n in names if hasattr(jaxdrn, n)}


def jaxdrn_model(p: dict[str, np.ndarray]):
    """A ``jaxdrn.DRN`` carrying the weights ``p`` (None when jaxdrn has no DRN yet)."""
    api = jaxdrn_api()
    if "DRN" not in api:
        return None
    import equinox as eqx

    m = p["w1"].shape[0]
    model = api["DRN"](m, key=jax.random.key(0))
    for k in FIELDS:
        model = eqx.tree_at(
            lambda mod, k=k: getattr(mod, k),
            model,
            jnp.asarray(p[k], dtype=jnp.float64).reshape(getattr(model, k).shape),
        )
    return model


def model_params(model) -> dict[str, np.ndarray]:
    """The five DRN fields of a jaxdrn model as NumPy arrays."""
    return {k: np.asarray(getattr(model, k), dtype=np.float64) for k in FIELDS}
