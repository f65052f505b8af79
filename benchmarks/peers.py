"""jaxdrn against the tools a user would pick instead: pyrenn (LM, NumPy) and PyTorch (BPTT, Adam).

Same network (the paper's m = 10 SISO DRN: p(t), p(t-1), c(t-1), c(t-2) -> tanh -> linear), same
data
(the paper's identification record, joint 1, Q = 1000; synthetic fallback), same run, float64.

Measured:
- the check that pyrenn's ``CreateNN([1, m, 1], dIn=[0, 1], dIntern=[], dOut=[1, 2])`` is the DRN of
  eqs. (9)–(11): its weight layout mapped onto w1/w3/b1/w2/b2, its forward output against a plain
  NumPy
  implementation (and jaxdrn's model) with the same weights, its RTRL Jacobian against jaxdrn's;
- Levenberg–Marquardt: pyrenn's ``train_LM`` and jaxdrn's ``fit`` (``LevenbergMarquardt()``) for 50
  iterations, per iteration and end to end including compilation, and one Jacobian (RTRL) each;
- one gradient: jaxdrn (RTRL and BPTT), PyTorch eager BPTT, ``torch.compile`` (of the step cell)
  where it works, and Adam steps per gradient.

Run: ``python benchmarks/peers.py [--quick]``; writes ``benchmarks/results/peers.json``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import statistics
import sys
import time

import _common as C
import _reference as R
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

NAME = "peers"


# ---------------------------------------------------------------- pyrenn


def pyrenn_net(p: dict[str, np.ndarray]):
    """A pyrenn network with the DRN's structure and weights ``p``, its normalisation switched off.

    pyrenn divides inputs and targets by max(|x|, 1) per channel unless ``normP``/``normY`` are
    preset; they are set to 1 so that pyrenn trains exactly the same network on the same numbers.
    """
    import pyrenn

    m = p["w1"].shape[0]
    net = pyrenn.CreateNN([1, m, 1], dIn=[0, 1], dIntern=[], dOut=[1, 2])
    net["w"] = R.params_to_pyrenn_w(p)
    net["normP"] = np.ones(1)
    net["normY"] = np.ones(1)
    return net


def check_pyrenn_is_drn(m: int = 10, Q: int = 200, *, seed: int = 0, u=None, y=None) -> dict:
    """Verify that pyrenn's network is the DRN: layout, forward output, and (if jaxdrn is there) J.

    Returns max abs differences; all should be at rounding level (~1e-15).
    """
    import pyrenn

    p = R.random_params(m, seed=seed)
    if u is None:
        d = R.synthetic_data(Q, seed=seed)
        u, y = d["u"], d["y"]
    net = pyrenn_net(p)
    out: dict = {
        "m": m,
        "Q": int(len(u)),
        "n_weights_pyrenn": int(net["N"]),
        "n_weights_drn": int(sum(np.size(v) for v in p.values())),
    }
    # 1. pyrenn's own matrices, read by name through w2Wb, equal the weights we put in.
    lay = R.pyrenn_layout_from_net(net)
    out["layout_max_abs_diff"] = max(float(np.max(np.abs(np.asarray(lay[k]) - p[k]))) for k in p)
    # 2. pyrenn's forward pass equals the NumPy eqs. (9)-(11).
    c_ref = R.drn_numpy(p, u)
    c_pyrenn = np.asarray(pyrenn.NNOut(u, net))
    out["forward_max_abs_diff_vs_numpy"] = float(np.max(np.abs(c_pyrenn - c_ref)))
    out["output_scale"] = float(np.max(np.abs(c_ref)))
    # 3. jaxdrn's model on the same weights; pyrenn's RTRL Jacobian against jaxdrn's.
    model = R.jaxdrn_model(p)
    if model is not None:
        c_jax = np.asarray(model(jnp.asarray(u)))
        out["forward_max_abs_diff_jaxdrn_vs_numpy"] = float(np.max(np.abs(c_jax - c_ref)))
    data, net2 = pyrenn.prepare_data(u, y, net)
    J_pyrenn, E_pyrenn, _ = pyrenn.RTRL(net2, data)
    # pyrenn's J is d(y - c)/dw in its vector order; jaxdrn's is dc/dx in ravel_pytree(model) order.
    if model is not None and "jacobian" in R.jaxdrn_api():
        J = np.asarray(R.jaxdrn_api()["jacobian"](model, jnp.asarray(u)))
        order = _pyrenn_columns(m, lambda q: ravel_pytree(R.jaxdrn_model(q))[0])
        out["jacobian_compared_with"] = "jaxdrn.jacobian"
    else:
        J = np.asarray(
            R.jax_rtrl(R.jax_params(p), jnp.asarray(u), jnp.asarray(y), jacobian=True)[2][1]
        )
        order = _pyrenn_columns(m, lambda q: ravel_pytree(R.jax_params(q))[0])
        out["jacobian_compared_with"] = "benchmark-local reference RTRL"
    out["jacobian_max_abs_diff"] = float(np.max(np.abs(-J_pyrenn - J[:, order])))
    out["jacobian_scale"] = float(np.max(np.abs(J_pyrenn)))
    out["sse_pyrenn"] = float(E_pyrenn)
    out["sse_numpy"] = float(np.sum((y - c_ref) ** 2))
    out["equal"] = bool(
        out["layout_max_abs_diff"] == 0.0
        and out["forward_max_abs_diff_vs_numpy"] <= 1e-12 * max(1.0, out["output_scale"])
        and out["jacobian_max_abs_diff"] <= 1e-9 * max(1.0, out["jacobian_scale"])
    )
    return out


def _pyrenn_columns(m: int, ravel) -> np.ndarray:
    """Index array: column k of pyrenn's Jacobian is column ``order[k]`` of ``ravel(params)``.

    Found by tagging every weight with a distinct number, not by assuming either layout.
    """
    tagged = {
        k: np.arange(np.size(v), dtype=np.float64).reshape(np.shape(v)) + 1000 * i
        for i, (k, v) in enumerate(R.random_params(m).items())
    }
    pos = {float(v): j for j, v in enumerate(np.asarray(ravel(tagged)))}
    return np.array([pos[float(v)] for v in R.params_to_pyrenn_w(tagged)])


class _Timeout(Exception):
    pass


@contextlib.contextmanager
def _time_limit(seconds: float):
    """pyrenn's train_LM retries a rejected step forever once no step lowers F: bound it."""

    def handler(*_):
        raise _Timeout

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def time_pyrenn(p, u, y, iterations: int, *, limit_s: float = 300) -> dict:
    """pyrenn: ``train_LM`` for ``iterations`` iterations, and one RTRL (Jacobian) call."""
    import pyrenn

    net = pyrenn_net(p)
    data, net = pyrenn.prepare_data(u, y, net)
    t0 = time.perf_counter()
    pyrenn.RTRL(net, data)
    t_jac = time.perf_counter() - t0
    net = pyrenn_net(p)
    t0 = time.perf_counter()
    try:
        with _time_limit(limit_s), contextlib.redirect_stdout(io.StringIO()):
            net = pyrenn.train_LM(u, y, net, k_max=iterations, E_stop=0.0)
        status = "ok"
    except _Timeout:
        status = f"stopped after {limit_s} s"
    total = time.perf_counter() - t0
    hist = np.asarray(net.get("ErrorHistory", []))
    c = np.asarray(pyrenn.NNOut(u, net))
    return {
        "jacobian_s": t_jac,
        "train_s": total,
        "iterations": iterations,
        "per_iteration_s": total / iterations,
        "status": status,
        "sse_first": float(hist[0]) if hist.size else None,
        "sse_final": float(np.sum((y - c) ** 2)),
    }


# ---------------------------------------------------------------- jaxdrn


def time_jaxdrn_lm(p, u, y, iterations: int, repeats: int) -> dict:
    """jaxdrn's ``fit`` with ``LevenbergMarquardt()``: first call (with compilation), later calls,
    per iteration."""
    api = R.jaxdrn_api()
    uj, yj = jnp.asarray(u), jnp.asarray(y)
    if "fit" in api:
        model = R.jaxdrn_model(p)
        kw = dict(optimiser=api["LevenbergMarquardt"](), stopping=api["Stopping"](iterations))
        run = lambda: api["fit"](model, uj, yj, **kw)
        impl = "jaxdrn.fit(optimiser=LevenbergMarquardt(), gradient='rtrl')"
    else:
        f = jax.jit(R.lm_reference, static_argnums=3)
        run = lambda: f(R.jax_params(p), uj, yj, iterations)
        impl = "benchmark-local reference LM (jaxdrn.fit not available yet)"
    t0 = time.perf_counter()
    res = run()
    jax.block_until_ready(res)
    first = time.perf_counter() - t0
    t = C.time_median(run, repeats=repeats, warmup=1)
    if hasattr(res, "history"):
        done = max(int(res.epochs), 1)
        final = float(np.sum((y - np.asarray(res.final_model(uj))) ** 2))
        stop = res.stop_reason
    else:
        done, final, stop = iterations, float(res[1][-1]), "iterations"
    return {
        "impl": impl,
        "first_call_s": first,
        "run": t,
        "iterations_done": int(done),
        "per_iteration_s": t["median_s"] / done,
        "sse_final": final,
        "stop": stop,
    }


def _lm_variant(model, uj, yj, iterations: int, repeats: int) -> dict:
    """The parts of one LM iteration of ``fit`` as the library is set now (see `lm_breakdown`)."""
    from jax.scipy.linalg import cho_solve

    import jaxdrn
    from jaxdrn import _engine
    from jaxdrn._loop import grow_history
    from jaxdrn._plan import make_plan
    from jaxdrn._train import DRNProblem, _ravel, prepare_data

    lm, stop = jaxdrn.LevenbergMarquardt(), jaxdrn.Stopping(iterations)
    data, _ = prepare_data(model, uj, yj, None)
    x0, problem = _ravel(model), DRNProblem(model)
    plan, hp, mu = make_plan(lm, stop, False, x0.dtype)
    state = grow_history(_engine._init_state(x0, plan, mu), iterations + 1)
    n = jnp.asarray(iterations, jnp.int32)
    eye = jnp.eye(x0.shape[0], dtype=x0.dtype)
    _, jtj, jtr = jax.jit(lambda x, d: problem.gauss_newton(x, d))(x0, data)
    # each part `reps` times inside one compiled loop, so that no dispatch is counted; each
    # pass depends on the last (x moves by 1e-300 times all its results), so none is hoisted
    # or left out
    reps = 10

    def looped(part):
        def body(_, x):
            return x + 1e-300 * sum(jnp.sum(a) for a in jax.tree_util.tree_leaves(part(x)))

        return jax.jit(lambda x: jax.lax.fori_loop(0, reps, body, x))

    gn = looped(lambda x: problem.gauss_newton(x, data))
    outputs = jax.jit(lambda x, d: problem.loss_and_outputs(x, d)[1])(x0, data)
    gn_at = looped(lambda x: problem.gauss_newton_at(x, data, outputs))
    loss = looped(lambda x: problem.loss(x, data))
    solve = looped(lambda x: cho_solve((jnp.linalg.cholesky(jtj + 1e-3 * eye), True), jtr + x))
    ms = lambda fn, k=repeats: C.time_median(fn, repeats=k, warmup=1)["median_s"] * 1e3
    run = lambda: jaxdrn.fit(model, uj, yj, optimiser=lm, stopping=stop)
    res = run()
    mus = np.asarray(res.history["mu"])
    trials = np.log(mus[1:] / mus[:-1] / lm.mu_dec) / np.log(lm.mu_inc) + 1
    # fit's chunk (the accepted trial's rollout reused by the next Gauss-Newton pass) and, in
    # the same run, the chunk that rolls out again in every pass (what fit ran before)
    chunk = lambda r=True: _engine._run_chunk(state, problem, data, None, plan, hp, n, reuse=r)
    v = {
        "fit_ms_per_iteration": ms(run) / iterations,
        "chunk_ms_per_iteration": ms(chunk) / iterations,
        "chunk_no_reuse_ms_per_iteration": ms(lambda: chunk(False)) / iterations,
        "gn_pass_ms": ms(lambda: gn(x0)) / reps,
        "gn_pass_given_rollout_ms": ms(lambda: gn_at(x0)) / reps,
        "trial_loss_ms": ms(lambda: loss(x0)) / reps,
        "solve_ms": ms(lambda: solve(x0)) / reps,
        "trials_per_iteration": float(np.mean(np.round(trials))),
        "final_loss": float(res.history["loss"][-1]),
    }
    # n + 1 passes for n iterations, given the rollout, plus the chunk's one initial rollout;
    # where the pass takes no outputs (the one-step scan), n + 1 full passes
    if isinstance(outputs, tuple):
        v["gn_share_ms"] = v["gn_pass_ms"] * (iterations + 1) / iterations
    else:
        v["gn_share_ms"] = (
            v["gn_pass_given_rollout_ms"] * (iterations + 1) + v["trial_loss_ms"]
        ) / iterations
    v["trials_ms"] = v["trials_per_iteration"] * (v["trial_loss_ms"] + v["solve_ms"])
    v["other_ms"] = v["chunk_ms_per_iteration"] - v["gn_share_ms"] - v["trials_ms"]
    v["host_ms"] = v["fit_ms_per_iteration"] - v["chunk_ms_per_iteration"]
    return v


def lm_breakdown(p, u, y, iterations: int, repeats: int) -> dict:
    """One LM iteration of ``fit`` in its parts, with the Gauss-Newton pass by blocks (the
    default) and by the one-step scan (``jaxdrn._rtrl.GN_BLOCK = 0``, what ``fit`` ran before).

    Per variant: ``fit`` per iteration (median of ``repeats`` after one warm-up call); the
    compiled epochs alone (the engine's chunk from the initial state, no host work); and, each
    compiled on its own and run ten times in one compiled loop (no dispatch counted), the
    Gauss-Newton pass (F, J^T J, J^T r), the same pass given the rollout's outputs (what
    ``fit`` runs: the accepted trial point's rollout is reused), one trial loss (a closed-loop
    rollout) and one damped Cholesky solve. The chunk is also timed rolling out again in every
    pass (``chunk_no_reuse_ms_per_iteration``, what ``fit`` ran before), in the same run. The
    trial steps per iteration are read from the fit's mu history (mu rises by mu_inc per
    rejected trial, falls by mu_dec on acceptance). ``other`` is what the chunk costs beyond its
    Gauss-Newton share and the trials (the stopping checks, the loops, the parameter update);
    ``host`` is fit minus the chunks.
    """
    from jaxdrn import _rtrl

    uj, yj = jnp.asarray(u), jnp.asarray(y)
    model = R.jaxdrn_model(p)
    keep = _rtrl.GN_BLOCK
    out = {"iterations": iterations, "repeats": repeats, "gn_block": keep, "variants": {}}
    try:
        for name, block in (("blocked", keep), ("step_scan", 0)):
            _rtrl.GN_BLOCK = block
            jax.clear_caches()  # the switch is read at trace time
            out["variants"][name] = _lm_variant(model, uj, yj, iterations, repeats)
    finally:
        _rtrl.GN_BLOCK = keep
        jax.clear_caches()
    b, s = out["variants"]["blocked"], out["variants"]["step_scan"]
    out["step_scan_over_blocked"] = s["fit_ms_per_iteration"] / b["fit_ms_per_iteration"]
    out["same_final_loss"] = abs(b["final_loss"] - s["final_loss"]) <= 1e-9 * abs(s["final_loss"])
    return out


def lm_side_by_side(iterations: int = 20, repeats: int = 7, rounds: int = 5) -> dict:
    """pyrenn and jaxdrn (both Gauss-Newton variants) per LM iteration, ``rounds`` times in turn.

    The paper's data, Q = 1000, m = 10, float64; the ratio of each round is taken within the
    round (pyrenn then jaxdrn, seconds apart), and the median over rounds is reported.
    """
    data = R.identification_data(1000)
    u, y = data["u"], data["y"]
    p = R.random_params(10, seed=0)
    out: dict = {"Q": 1000, "m": 10, "iterations": iterations, "rounds": []}
    for _ in range(rounds):
        pr = time_pyrenn(p, u, y, iterations)["per_iteration_s"] * 1e3
        br = lm_breakdown(p, u, y, iterations, repeats)
        v = br["variants"]
        out["rounds"].append(
            {
                "load_average": os.getloadavg()[0],
                "pyrenn_ms": pr,
                "breakdown": br,
                "pyrenn_over_blocked": pr / v["blocked"]["fit_ms_per_iteration"],
                "pyrenn_over_step_scan": pr / v["step_scan"]["fit_ms_per_iteration"],
            }
        )
        print(json.dumps(out["rounds"][-1]), flush=True)
    for key in ("pyrenn_over_blocked", "pyrenn_over_step_scan", "pyrenn_ms"):
        out[f"median_{key}"] = statistics.median(r[key] for r in out["rounds"])
    return out


FRESH = """
import json, sys, time
import numpy as np
import _common as C
import _reference as R
import jax.numpy as jnp
import jaxdrn
d = np.load({path!r})
u, y = jnp.asarray(d["u"]), jnp.asarray(d["y"])
model = R.jaxdrn_model({{k: d[k] for k in R.FIELDS}})
t0 = time.perf_counter()
res = jaxdrn.fit(model, u, y, optimiser=jaxdrn.LevenbergMarquardt(),
                 stopping=jaxdrn.Stopping(epochs={iterations}))
jax_done = time.perf_counter() - t0
print(json.dumps({{"first_call_s": jax_done, "epochs": int(res.epochs)}}))
"""


def time_jaxdrn_lm_fresh(p, u, y, iterations: int) -> dict:
    """The first ``fit`` call in a fresh process (model and data built, nothing compiled yet).

    In the benchmark process earlier steps have already compiled some of the small eager ops that
    ``fit`` also uses; a fresh process pays for all of them, as a user's first call does. Run
    twice with JAX's persistent compilation cache in an empty directory: the first run is cold
    (the number that counts), the second shows what a user gets from the cache on later runs.
    """
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = f"{tmp}/data.npz"
        np.savez(path, u=u, y=y, **p)
        code = FRESH.format(path=path, iterations=iterations)
        env = {"JAX_COMPILATION_CACHE_DIR": f"{tmp}/jax_cache"}
        out = C.run_child(code, env=env)
        out["warm_persistent_cache"] = C.run_child(code, env=env)
        return out


def jaxdrn_grad_fns(p, u, y) -> dict:
    """Compiled jaxdrn gradient callables (RTRL, BPTT) and their compile records."""
    api = R.jaxdrn_api()
    uj, yj = jnp.asarray(u), jnp.asarray(y)
    out = {}
    if "loss_and_grad" in api:
        model = R.jaxdrn_model(p)
        for method in ("rtrl", "bptt"):
            fn = lambda mod, a, b, method=method: api["loss_and_grad"](mod, a, b, gradient=method)
            compiled, rec = C.compile_stats(fn, model, uj, yj)
            out[method] = (
                lambda c=compiled, mod=model: c(mod, uj, yj),
                rec,
                "jaxdrn.loss_and_grad",
            )
    else:
        jp = R.jax_params(p)
        for method, fn in (("rtrl", R.jax_rtrl), ("bptt", jax.value_and_grad(R.jax_loss))):
            compiled, rec = C.compile_stats(fn, jp, uj, yj)
            out[method] = (
                lambda c=compiled: c(jp, uj, yj),
                rec,
                "reference (jaxdrn not there yet)",
            )
    return out


# ---------------------------------------------------------------- PyTorch


def torch_drn(p: dict[str, np.ndarray]):
    """The DRN as PyTorch float64 tensors with gradients, and an eager closed-loop forward."""
    import torch

    params = {
        k: torch.tensor(np.asarray(v, dtype=np.float64), requires_grad=True) for k, v in p.items()
    }

    def cell(ut, p1, c1, c2, w1, w3, b1, w2, b2):
        n = w1[:, 0] * ut + w1[:, 1] * p1 + w3[:, 0] * c1 + w3[:, 1] * c2 + b1
        return torch.dot(w2, torch.tanh(n)) + b2  # eqs. (9)-(11)

    def forward(u, cell_fn=cell):
        zero = torch.zeros((), dtype=torch.float64)
        p1 = c1 = c2 = zero
        outs = []
        for t in range(u.shape[0]):
            c = cell_fn(
                u[t],
                p1,
                c1,
                c2,
                params["w1"],
                params["w3"],
                params["b1"],
                params["w2"],
                params["b2"],
            )
            outs.append(c)
            p1, c2, c1 = u[t], c1, c
        return torch.stack(outs)

    return params, cell, forward


def time_torch(p, u, y, *, repeats: int, adam_steps: int, try_compile: bool) -> dict:
    """PyTorch eager BPTT per gradient, Adam steps, and torch.compile of the cell where it works."""
    import torch

    torch.set_default_dtype(torch.float64)
    params, cell, forward = torch_drn(p)
    ut, yt = torch.tensor(u), torch.tensor(y)

    def grad(cell_fn=cell):
        for v in params.values():
            v.grad = None
        loss = torch.sum((forward(ut, cell_fn) - yt) ** 2)  # eq. (12)
        loss.backward()
        return loss.detach()

    out = {"torch": torch.__version__, "threads": torch.get_num_threads()}
    t = C.time_median(grad, repeats=repeats, warmup=1)
    out["eager_grad"] = t
    # check against NumPy: same loss
    out["eager_loss_vs_numpy"] = float(abs(grad().item() - np.sum((R.drn_numpy(p, u) - y) ** 2)))
    opt = torch.optim.Adam(params.values(), lr=1e-2)

    def adam_run():
        for _ in range(adam_steps):
            opt.zero_grad()
            loss = torch.sum((forward(ut) - yt) ** 2)
            loss.backward()
            opt.step()
        return loss.detach()

    t0 = time.perf_counter()
    adam_run()
    out["adam"] = {
        "steps": adam_steps,
        "total_s": time.perf_counter() - t0,
        "per_step_s": (time.perf_counter() - t0) / adam_steps,
    }
    if try_compile:
        import getpass
        import os
        import tempfile

        # Inductor keeps compiled kernels on disk: a warm cache makes the first call much cheaper.
        cache = os.environ.get("TORCHINDUCTOR_CACHE_DIR") or os.path.join(
            tempfile.gettempdir(), f"torchinductor_{getpass.getuser()}"
        )
        out["inductor_cache_existed"] = os.path.isdir(cache)
        try:
            ccell = torch.compile(cell, dynamic=False)
            t0 = time.perf_counter()
            grad(ccell)
            out["compiled_cell_first_call_s"] = time.perf_counter() - t0
            out["compiled_cell_grad"] = C.time_median(
                lambda: grad(ccell), repeats=repeats, warmup=1
            )
        except Exception as err:  # noqa: BLE001 - torch.compile is optional and platform-dependent
            out["compile_error"] = f"{type(err).__name__}: {err}"[:400]
    return out


# ---------------------------------------------------------------- main


def run(quick: bool = False) -> dict:
    m = 10
    Q = 200 if quick else 1000
    iterations = 3 if quick else 50
    repeats = 3 if quick else 7
    data = R.identification_data(Q)
    u, y = data["u"], data["y"]
    p = R.random_params(m, seed=0)
    res: dict = {"quick": quick, "m": m, "Q": Q, "data": data["source"], "iterations": iterations}

    res["pyrenn_is_drn"] = check_pyrenn_is_drn(m, u=u, y=y)
    print("pyrenn == DRN:", res["pyrenn_is_drn"])
    res["pyrenn"] = time_pyrenn(p, u, y, iterations)
    print("pyrenn:", res["pyrenn"])
    res["jaxdrn_lm"] = time_jaxdrn_lm(p, u, y, iterations, repeats=3 if quick else 5)
    res["jaxdrn_lm"]["fresh_process"] = time_jaxdrn_lm_fresh(p, u, y, iterations)
    print("jaxdrn LM:", res["jaxdrn_lm"])

    grads = {}
    for method, (fn, rec, impl) in jaxdrn_grad_fns(p, u, y).items():
        grads[method] = {
            "impl": impl,
            "compile": rec,
            "time": C.time_median(fn, repeats=repeats * 5),
        }
    res["jaxdrn_grad"] = grads
    if "loss_and_grad" in R.jaxdrn_api():  # as a user calls it, without a jit of their own
        model, uj, yj = R.jaxdrn_model(p), jnp.asarray(u), jnp.asarray(y)
        lg = R.jaxdrn_api()["loss_and_grad"]
        res["jaxdrn_grad_direct_call"] = {
            m: C.time_median(
                lambda m=m: lg(model, uj, yj, gradient=m), repeats=repeats * 5, warmup=2
            )
            for m in ("rtrl", "bptt")
        }
    print("jaxdrn grad:", {k: v["time"]["median_s"] for k, v in grads.items()})
    try:
        res["torch"] = time_torch(
            p, u, y, repeats=repeats, adam_steps=3 if quick else 10, try_compile=not quick
        )
    except ImportError as err:
        res["torch"] = {"error": str(err)}
    print("torch:", {k: v for k, v in res["torch"].items() if not isinstance(v, dict)})

    pr, jl = res["pyrenn"], res["jaxdrn_lm"]
    best_grad = min(g["time"]["median_s"] for g in grads.values())
    ratios = {
        "lm_per_iteration_pyrenn_over_jaxdrn": pr["per_iteration_s"] / jl["per_iteration_s"],
        "lm_end_to_end_pyrenn_over_jaxdrn_first_call": pr["train_s"] / jl["first_call_s"],
        "lm_end_to_end_pyrenn_over_jaxdrn_fresh_process": (
            pr["train_s"] / jl["fresh_process"]["first_call_s"]
            if "first_call_s" in jl["fresh_process"]
            else None
        ),
        "jacobian_pyrenn_over_jaxdrn_lm_iteration": pr["jacobian_s"] / jl["per_iteration_s"],
        "grad_rtrl_s": grads["rtrl"]["time"]["median_s"],
        "grad_bptt_s": grads["bptt"]["time"]["median_s"],
    }
    if "eager_grad" in res["torch"]:
        ratios["torch_eager_over_jaxdrn_grad"] = res["torch"]["eager_grad"]["median_s"] / best_grad
        ratios["torch_eager_over_jaxdrn_rtrl_grad"] = (
            res["torch"]["eager_grad"]["median_s"] / grads["rtrl"]["time"]["median_s"]
        )
    if "compiled_cell_grad" in res["torch"]:
        ratios["torch_compiled_cell_over_jaxdrn_grad"] = (
            res["torch"]["compiled_cell_grad"]["median_s"] / best_grad
        )
    res["ratios"] = ratios
    print("ratios:", ratios)
    plot(res)
    return res


def plot(res) -> None:
    """Bars: one LM iteration (pyrenn, jaxdrn) and one gradient (PyTorch, jaxdrn), log scale."""
    fig, (a1, a2) = C.figure(2, (11, 3.8))
    lm = {
        "pyrenn train_LM": res["pyrenn"]["per_iteration_s"],
        "jaxdrn fit(lm)": res["jaxdrn_lm"]["per_iteration_s"],
    }
    a1.barh(list(lm), list(lm.values()), color=["C3", "C0"], label="median per iteration")
    a1.set(xscale="log", xlabel="seconds per LM iteration")
    g = {}
    t = res.get("torch", {})
    if "eager_grad" in t:
        g["PyTorch eager BPTT"] = t["eager_grad"]["median_s"]
    if "compiled_cell_grad" in t:
        g["PyTorch compiled cell"] = t["compiled_cell_grad"]["median_s"]
    for k, v in res["jaxdrn_grad"].items():
        g[f"jaxdrn {k}"] = v["time"]["median_s"]
    a2.barh(
        list(g),
        list(g.values()),
        color=["C3", "C1", "C0", "C2"][: len(g)],
        label="median per gradient",
    )
    a2.set(xscale="log", xlabel="seconds per gradient (F and dF/dx)")
    C.save_figure(
        fig, (a1, a2), NAME, res["quick"], f"Peers, m = {res['m']}, Q = {res['Q']}, float64"
    )


if __name__ == "__main__":
    if "--lm-only" in sys.argv:  # the LM side by side alone, printed (no JSON written)
        print(json.dumps(lm_side_by_side(), indent=1))
    else:
        C.main(NAME, __doc__, run)
