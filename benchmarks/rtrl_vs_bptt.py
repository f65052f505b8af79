"""RTRL against BPTT: time and memory per gradient and per full Jacobian (Q x P), and how they grow.

One axis at a time around m = 10, Q = 1000, K = 1: sequence length Q in {1e2, 1e3, 1e4, 1e5},
hidden size
m in {5, 10, 40, 160}, ensemble size K in {1, 16, 256, 4096} (K networks vmapped over the same
data).

Variants, per gradient of F (eq. 12):
- ``rtrl``: jaxdrn's eq. (14) recursion through the public ``loss_and_grad(gradient="rtrl")`` (the
  hand-derived explicit derivatives; the raw data are streamed, delayed and scaled inside the scan,
  so the compiled gradient builds nothing of length Q);
- ``rtrl_vjp``: the same recursion with the explicit derivatives from one reverse pass per step
  (``gradient="vjp"``); ``rtrl_jvp``: with ``jax.jvp`` tangents (``gradient="jvp"``);
- ``rtrl_ensemble`` (K > 1): jaxdrn's ``ensemble_loss_and_grad(models, u, y)``: members on the last
  (lane) axis, eq. (14) in closed form, chunks of members run by ``lax.map``
  (``jaxdrn._rtrl_lanes``); ``rtrl_ensemble_f32`` the same in float32;
  ``rtrl_ensemble_vmap`` the same call with ``lanes=False`` (the one-network scan vmapped in
  blocks, the path before the lane layout); ``rtrl_ensemble_2dev`` / ``rtrl_ensemble_f32_2dev``:
  in a child process with two host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=2``
  before JAX is imported), the members sharded with a ``NamedSharding`` over a 1-D mesh and each
  device's share run by ``ensemble_loss_and_grad`` under ``jax.shard_map`` (to use both cores);
- ``fwd``: forward mode through the whole rollout, ``jax.jacfwd`` of F on top of ``model(u)``;
- ``rtrl_scan`` (K = 1): jaxdrn's RTRL scan alone (``jaxdrn._rtrl.rtrl_scan``) on data prepared
  beforehand (``jaxdrn._loss.as_dataset``: the delayed-input regressors and weights that fit's
  trainers stack); kept as the diagnosis of the recursion's own memory;
- ``rtrl_blocked`` (K > 128 only): the same, vmapped over blocks of 128 networks that ``lax.map``
  runs one after another (as ``fit_ensemble(block=...)`` does), so each block's state stays in
  cache;
- ``bptt``: jaxdrn's reverse mode through the scan (``gradient="bptt"``, i.e. ``jax.grad``);
- yardsticks, not jaxdrn: ``rtrl_ref`` (a 30-line eq. (14) scan over u, y, ``_reference.jax_rtrl``)
  and ``rtrl_ens_ref`` (closed-form eq. (14) with the ensemble axis last, in chunks of 128,
  ``_reference.rtrl_ensemble``), to tell what XLA:CPU can reach from what jaxdrn reaches.
Per Jacobian dc(t)/dx (Q x P):
- ``rtrl``: ``jaxdrn.jacobian`` (the same eq. (14) pass, rows stored);
- ``jacfwd``: ``jax.jacfwd`` through ``model(u)``;
- ``jacrev``: ``jax.jacrev`` through ``model(u)`` (Q reverse passes, vmapped).

Each case is compiled first (compile seconds and XLA's ``temp_size_in_bytes`` recorded), then timed
(median of repeats, ``block_until_ready``). Peak RSS comes from one fresh process per case along
the Q
axis (and K = 4096). Cases that would blow up are recorded as skipped with the reason.

Run: ``python benchmarks/rtrl_vs_bptt.py [--quick]``; writes ``results/rtrl_vs_bptt.json`` and
``rtrl_vs_bptt.png``.
"""

from __future__ import annotations

import json
import os

import _common as C
import _reference as R
import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

NAME = "rtrl_vs_bptt"
ENSEMBLE_VARIANTS = (
    "rtrl_ensemble",
    "rtrl_ensemble_f32",
    "rtrl_ensemble_vmap",
    "rtrl_ensemble_2dev",
    "rtrl_ensemble_f32_2dev",
)
GRAD_VARIANTS = (
    "rtrl",
    "rtrl_vjp",
    "rtrl_scan",
    "rtrl_blocked",
    *ENSEMBLE_VARIANTS,
    "rtrl_jvp",
    "fwd",
    "bptt",
    "rtrl_ref",
    "rtrl_ens_ref",
)
BLOCK = 128
REFERENCE = ("rtrl_ref", "rtrl_ens_ref")
JAC_VARIANTS = ("rtrl", "jacfwd", "jacrev")
BASE = {"Q": 1000, "m": 10, "K": 1}
AXES = {"Q": (100, 1000, 10_000, 100_000), "m": (5, 10, 40, 160), "K": (1, 16, 256, 4096)}
QUICK_AXES = {"Q": (100, 1000), "m": (5, 10), "K": (1, 16)}
# Memory the result and the stored intermediates may take before a case is skipped.
MAX_BYTES = 3 * 2**30


def make_case(Q: int, m: int, K: int, *, seed: int = 0):
    """Models (stacked on a leading axis when K > 1) and data for one case."""
    import jaxdrn

    d = R.synthetic_data(Q, seed=seed)
    u, y = jnp.asarray(d["u"]), jnp.asarray(d["y"])
    keys = jax.random.split(jax.random.key(seed), K)
    if K == 1:
        models = jaxdrn.DRN(m, key=keys[0])
    else:
        models = eqx.filter_vmap(lambda k: jaxdrn.DRN(m, key=k))(keys)
    return models, u, y


def grad_fn(variant: str):
    """f(model, u, y) -> (F, gradient) for one network."""
    import jaxdrn

    if variant in ("rtrl", "rtrl_vjp", "rtrl_jvp", "bptt"):
        method = {"rtrl": "rtrl", "rtrl_vjp": "vjp", "rtrl_jvp": "jvp", "bptt": "bptt"}[variant]
        return lambda mod, u, y: jaxdrn.loss_and_grad(mod, u, y, gradient=method)
    if variant == "rtrl_ref":
        return lambda mod, u, y: R.jax_rtrl({k: getattr(mod, k) for k in R.FIELDS}, u, y)
    if variant == "fwd":

        def f(mod, u, y):
            x, unravel = ravel_pytree(mod)
            loss = lambda xx: jnp.sum((unravel(xx)(u) - y) ** 2)
            return loss(x), unravel(jax.jacfwd(loss)(x))

        return f
    raise ValueError(variant)


def jac_fn(variant: str):
    """f(model, u) -> Jacobian (Q, P) of the closed-loop outputs for one network."""
    import jaxdrn

    if variant == "rtrl":
        return lambda mod, u: jaxdrn.jacobian(mod, u)

    def f(mod, u):
        x, unravel = ravel_pytree(mod)
        out = lambda xx: unravel(xx)(u)
        return (jax.jacfwd if variant == "jacfwd" else jax.jacrev)(out)(x)

    return f


def skip_reason(kind: str, variant: str, Q: int, m: int, K: int) -> str | None:
    """Why a case is not run (its memory or time would blow up), or None."""
    P = 6 * m + 1
    if kind == "jac" and K * Q * P * 8 > MAX_BYTES / 4:
        return f"Jacobian output alone is K*Q*P*8 = {K * Q * P * 8 / 2**30:.1f} GiB"
    if kind == "jac" and variant == "jacrev" and Q * Q * m * K > 1e8:
        return (
            f"jacrev does Q reverse passes of Q steps: Q^2*m*K = {Q * Q * m * K:.1e} > 1e8 "
            "(measured 0.15 s and 160 MiB temp at Q = 1e3, m = 10; both grow as Q^2 m)"
        )
    if kind == "jac" and variant == "jacrev" and K > 1:
        return "jacrev of an ensemble: measured 8.9 s and 2.5 GiB temp at K = 16, Q = 1000"
    if kind == "jac" and K > 16:
        return "Jacobians of large ensembles are not a use case (LM uses J^T J); skipped for time"
    if kind == "grad" and variant == "fwd" and K * Q * P * m > 5e10:
        return (
            f"forward mode pushes P = {P} tangents through every step: "
            f"K*Q*P*m = {K * Q * P * m:.1e}"
        )
    if kind == "grad" and variant == "rtrl_jvp" and K * Q * P * m > 5e10:
        return f"P = {P} jvp tangents per step: K*Q*P*m = {K * Q * P * m:.1e}"
    if variant == "rtrl_scan" and (K > 1 or m != BASE["m"]):
        return "memory diagnosis: run along the Q axis only"
    if variant.startswith("rtrl_ensemble") and K == 1:
        return "ensemble API: K > 1 only"
    if variant == "rtrl_vjp" and K * Q * m > 2e8:
        return "the vjp variant is timed up to K*Q*m = 2e8 (it is not jaxdrn's default)"
    if variant == "rtrl_blocked" and (K <= BLOCK or K % BLOCK):
        return f"blocks of {BLOCK}: only for K > {BLOCK}"
    if variant == "rtrl_ens_ref" and K == 1 and (Q != BASE["Q"] or m != BASE["m"]):
        return "ensemble yardstick: run along the K axis only"
    return None


def build(kind: str, variant: str, Q: int, m: int, K: int):
    """The compiled function and its arguments for one case."""
    models, u, y = make_case(Q, m, K)
    if variant == "rtrl_ens_ref":  # takes the whole stacked ensemble, no vmap
        stacked = {k: getattr(models, k) if K > 1 else getattr(models, k)[None] for k in R.FIELDS}
        f = lambda p, u, y: R.rtrl_ensemble(p, u, y, chunk=min(K, 128))
        compiled, rec = C.compile_stats(f, stacked, u, y)
        return compiled, (stacked, u, y), rec
    if variant == "rtrl_scan":
        from jaxdrn._loss import as_dataset
        from jaxdrn._rtrl import rtrl_scan

        data = jax.tree.map(lambda a: a[0], as_dataset(models, u, y))
        f = lambda mod, d: rtrl_scan(mod, d, want="grad")
        compiled, rec = C.compile_stats(f, models, data)
        return compiled, (models, data), rec
    if variant in ("rtrl_ensemble", "rtrl_ensemble_f32", "rtrl_ensemble_vmap"):
        import jaxdrn

        if variant.endswith("f32"):
            models, u, y = jax.tree.map(lambda a: a.astype(jnp.float32), (models, u, y))
        lanes = variant != "rtrl_ensemble_vmap"
        f = lambda mods, u, y: jaxdrn.ensemble_loss_and_grad(mods, u, y, lanes=lanes)
        compiled, rec = C.compile_stats(f, models, u, y)
        return compiled, (models, u, y), rec
    if variant == "rtrl_blocked":
        g = jax.vmap(grad_fn("rtrl"), in_axes=(0, None, None))
        blocks = jax.tree.map(lambda a: a.reshape((K // BLOCK, BLOCK) + a.shape[1:]), models)
        f = lambda mods, u, y: jax.tree.map(
            lambda a: a.reshape((K,) + a.shape[2:]), jax.lax.map(lambda b: g(b, u, y), mods)
        )
        compiled, rec = C.compile_stats(f, blocks, u, y)
        return compiled, (blocks, u, y), rec
    f = grad_fn(variant) if kind == "grad" else jac_fn(variant)
    args = (models, u, y) if kind == "grad" else (models, u)
    if K > 1:
        f = jax.vmap(f, in_axes=(0,) + (None,) * (len(args) - 1))
    compiled, rec = C.compile_stats(f, *args)
    return compiled, args, rec


TWO_DEVICES = """
import json, sys
sys.argv = ['x']
import _common as C
import rtrl_vs_bptt as B
import jax, jax.numpy as jnp
import jaxdrn
from jaxdrn._sharding import member_mesh, member_sharding, shard_members
assert len(jax.devices()) == 2, jax.devices()
models, u, y = B.make_case({Q}, {m}, {K})
if {f32}:
    models, u, y = jax.tree.map(lambda a: a.astype(jnp.float32), (models, u, y))
mesh = member_mesh()
models = shard_members(models, mesh)  # NamedSharding over the 1-D mesh "members"
spec = member_sharding(mesh).spec
local = lambda mods: jaxdrn.ensemble_loss_and_grad(mods, u, y)  # one device's share
f = jax.shard_map(local, mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)
compiled, comp = C.compile_stats(f, models)
t = C.time_median(lambda: compiled(models), repeats={repeats}, warmup=1, max_seconds={budget})
print(json.dumps({{**comp, **t, "devices": [str(d) for d in jax.devices()]}}))
"""


def two_device_case(variant, Q, m, K, *, repeats: int, budget_s: float) -> dict:
    """Time the sharded ensemble gradient in a child process with two host devices."""
    code = TWO_DEVICES.format(Q=Q, m=m, K=K, f32="f32" in variant, repeats=repeats, budget=budget_s)
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    return C.run_child(code, env={"XLA_FLAGS": flags})


def time_case(kind, variant, Q, m, K, *, repeats: int, budget_s: float) -> dict:
    rec: dict = {"kind": kind, "variant": variant, "Q": Q, "m": m, "K": K, "P": 6 * m + 1}
    reason = skip_reason(kind, variant, Q, m, K)
    if reason:
        rec["skipped"] = reason
        return rec
    if variant.endswith("_2dev"):
        rec.update(two_device_case(variant, Q, m, K, repeats=repeats, budget_s=budget_s))
        if "median_s" in rec:
            rec["network_steps_per_s"] = K * Q / rec["median_s"]
        return rec
    try:
        compiled, args, comp = build(kind, variant, Q, m, K)
        rec.update(comp)
        if comp.get("temp_bytes", 0) > MAX_BYTES:
            rec["skipped"] = (
                f"compiled, not run: XLA temp {comp['temp_bytes'] / 2**30:.1f} GiB > "
                f"{MAX_BYTES / 2**30:.0f} GiB"
            )
            return rec
        t = C.time_median(lambda: compiled(*args), repeats=repeats, warmup=1, max_seconds=budget_s)
        rec.update(t)
        rec["network_steps_per_s"] = K * Q / t["median_s"]
    except Exception as err:  # noqa: BLE001 - record and go on
        rec["error"] = f"{type(err).__name__}: {err}"[:400]
    return rec


CHILD = """
import json, sys
sys.argv = ['x']
import _common as C
import rtrl_vs_bptt as B
import jax
base = C.current_rss_bytes()
compiled, args, comp = B.build({kind!r}, {variant!r}, {Q}, {m}, {K})
jax.block_until_ready(compiled(*args))
jax.block_until_ready(compiled(*args))
out = {{"baseline_rss": base, "peak_rss": C.peak_rss_bytes(), "temp_bytes": comp.get("temp_bytes")}}
print(json.dumps(out))
"""


def rss_case(kind, variant, Q, m, K) -> dict:
    """Peak RSS of a fresh process that compiles and runs one case (minus its RSS after imports)."""
    if skip_reason(kind, variant, Q, m, K):
        return {"skipped": skip_reason(kind, variant, Q, m, K)}
    out = C.run_child(CHILD.format(kind=kind, variant=variant, Q=Q, m=m, K=K))
    if "peak_rss" in out:
        out["peak_rss_increase"] = out["peak_rss"] - out["baseline_rss"]
    return out


def agreement(Q: int = 300, m: int = 10) -> dict:
    """Max |gradient difference| of each variant against BPTT (and Jacobians against jacfwd)."""
    models, u, y = make_case(Q, m, 1)
    flat = lambda tree: ravel_pytree(
        {k: getattr(tree, k) if hasattr(tree, k) else tree[k] for k in R.FIELDS}
    )[0]
    ref = flat(grad_fn("bptt")(models, u, y)[1])
    out = {
        f"grad_{v}_vs_bptt": float(jnp.max(jnp.abs(flat(grad_fn(v)(models, u, y)[1]) - ref)))
        for v in ("rtrl", "rtrl_vjp", "rtrl_jvp", "fwd", "rtrl_ref")
    }
    out["grad_scale"] = float(jnp.max(jnp.abs(ref)))
    J = jac_fn("jacfwd")(models, u)
    for v in ("rtrl", "jacrev"):
        out[f"jac_{v}_vs_jacfwd"] = float(jnp.max(jnp.abs(jac_fn(v)(models, u) - J)))
    return out


def run(quick: bool = False) -> dict:
    axes = QUICK_AXES if quick else AXES
    repeats = 3 if quick else 5
    budget = 0.5 if quick else 2.0
    check = agreement()
    print("agreement:", check)
    cases = []
    seen = set()
    for axis, values in axes.items():
        for v in values:
            point = dict(BASE, **{axis: v})
            for kind, variants in (("grad", GRAD_VARIANTS), ("jac", JAC_VARIANTS)):
                for variant in variants:
                    key = (kind, variant, point["Q"], point["m"], point["K"])
                    if key in seen:
                        continue
                    seen.add(key)
                    rec = time_case(
                        kind,
                        variant,
                        point["Q"],
                        point["m"],
                        point["K"],
                        repeats=repeats,
                        budget_s=budget,
                    )
                    cases.append(rec)
                    print(
                        json.dumps(
                            {
                                k: rec.get(k)
                                for k in (
                                    "kind",
                                    "variant",
                                    "Q",
                                    "m",
                                    "K",
                                    "median_s",
                                    "compile_s",
                                    "temp_bytes",
                                    "skipped",
                                    "error",
                                )
                            }
                        )
                    )
    rss = []
    rss_points = [(Q, 10, 1) for Q in axes["Q"]] + ([] if quick else [(1000, 10, 4096)])
    for Q, m, K in rss_points:
        for variant in ("rtrl", "bptt") if quick or K > 1 else ("rtrl", "fwd", "bptt"):
            r = rss_case("grad", variant, Q, m, K)
            r.update(kind="grad", variant=variant, Q=Q, m=m, K=K)
            rss.append(r)
            print("rss", json.dumps(r))
    res = {
        "quick": quick,
        "base": BASE,
        "axes": axes,
        "agreement": check,
        "cases": cases,
        "rss": rss,
        "summary": summarize(cases),
    }
    plot(res)
    return res


def _find(cases, **kw):
    for c in cases:
        if all(c.get(k) == v for k, v in kw.items()) and "median_s" in c:
            return c
    return None


def summarize(cases) -> dict:
    """Headline ratios against the issue's targets."""
    s: dict = {}
    r1 = _find(cases, kind="grad", variant="rtrl", Q=1000, m=10, K=1)
    b1 = _find(cases, kind="grad", variant="bptt", Q=1000, m=10, K=1)
    if r1 and b1:
        s["rtrl_over_bptt_K1"] = r1["median_s"] / b1["median_s"]
    r256 = _find(cases, kind="grad", variant="rtrl", Q=1000, m=10, K=256)
    b256 = _find(cases, kind="grad", variant="bptt", Q=1000, m=10, K=256)
    if r256 and b256:
        s["rtrl_over_bptt_K256"] = r256["median_s"] / b256["median_s"]
    for variant in ("rtrl", "rtrl_scan", "rtrl_ref", "bptt", "fwd"):
        a = _find(cases, kind="grad", variant=variant, Q=1000, m=10, K=1)
        b = _find(cases, kind="grad", variant=variant, Q=100_000, m=10, K=1)
        if a and b and a.get("temp_bytes") and b.get("temp_bytes") is not None:
            s[f"{variant}_temp_bytes_Q1e3"] = a["temp_bytes"]
            s[f"{variant}_temp_bytes_Q1e5"] = b["temp_bytes"]
            s[f"{variant}_temp_growth_Q1e3_to_1e5"] = b["temp_bytes"] / a["temp_bytes"]
    r4096 = _find(cases, kind="grad", variant="rtrl", Q=1000, m=10, K=4096)
    if r4096:
        s["rtrl_throughput_K4096"] = r4096["network_steps_per_s"]
    for v in ("rtrl_blocked", *ENSEMBLE_VARIANTS, "rtrl_ens_ref"):
        c = _find(cases, kind="grad", variant=v, Q=1000, m=10, K=4096)
        if c:
            s[f"{v}_throughput_K4096"] = c["network_steps_per_s"]
    b4096 = _find(cases, kind="grad", variant="bptt", Q=1000, m=10, K=4096)
    if b4096:
        s["bptt_throughput_K4096"] = b4096["network_steps_per_s"]
    jr = _find(cases, kind="jac", variant="rtrl", Q=1000, m=10, K=1)
    for v in ("jacfwd", "jacrev"):
        o = _find(cases, kind="jac", variant=v, Q=1000, m=10, K=1)
        if jr and o:
            s[f"jacobian_{v}_over_rtrl"] = o["median_s"] / jr["median_s"]
    return s


def _curve(ax, cases, kind, variant, axis, value, style, label):
    """Plot `value` against `axis` for the cases of one variant on that axis through BASE."""
    fixed = {k: v for k, v in BASE.items() if k != axis}
    pts = sorted(
        (c[axis], c[value])
        for c in cases
        if c["kind"] == kind
        and c["variant"] == variant
        and all(c[k] == v for k, v in fixed.items())
        and c.get(value)
    )
    if pts:
        ax.loglog(*zip(*pts, strict=True), style, label=label)


def plot(res) -> None:
    cases = res["cases"]
    fig, axs = C.figure(4, (18, 4))
    for v in GRAD_VARIANTS:
        _curve(axs[0], cases, "grad", v, "Q", "median_s", "o-", f"grad {v}")
        _curve(axs[1], cases, "grad", v, "Q", "temp_bytes", "o-", v)
        _curve(axs[2], cases, "grad", v, "m", "median_s", "o-", v)
        _curve(axs[3], cases, "grad", v, "K", "network_steps_per_s", "o-", v)
    for v in JAC_VARIANTS:
        _curve(axs[0], cases, "jac", v, "Q", "median_s", "s--", f"jac {v}")
    axs[0].set(xlabel="Q (samples)", ylabel="time per call (s)", title="m = 10, K = 1")
    axs[1].set(xlabel="Q (samples)", ylabel="XLA temp bytes", title="gradient: temporary memory")
    axs[2].set(xlabel="hidden size m", ylabel="time per gradient (s)", title="Q = 1000, K = 1")
    axs[3].axhline(20e6, color="gray", ls=":", label="target 20 M/s")
    axs[3].set(xlabel="ensemble size K", ylabel="network-steps / s", title="gradient throughput")
    title = f"RTRL vs BPTT (float64, {C.environment()['cpu_cores']} cores)"
    C.save_figure(fig, axs, NAME, res["quick"], title)


if __name__ == "__main__":
    C.main(NAME, __doc__, run)
