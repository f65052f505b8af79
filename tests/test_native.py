"""The native CPU kernel of the lane pass (jaxdrn._native) against the XLA lane pass, finite
differences and its own tanh's error; and the fallback to the XLA pass where it cannot run."""

import logging
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import jaxdrn
from jaxdrn import DRN, _native
from jaxdrn import _rtrl_lanes as lanes
from jaxdrn._bptt import total_sse
from jaxdrn._loss import as_dataset, raw_sequences
from jaxdrn._rtrl_lanes import lanes_pass, member_fn

needs_kernel = pytest.mark.skipif(
    _native.mode() == "0" or _native.library() is None,
    reason="native lane kernel not built here (no compiler, not x86-64 AVX2, or JAXDRN_NATIVE=0)",
)

CONFIGS = [
    dict(input_scaling=(0.2, 1.5), output_scaling=(0.1, 3.0)),  # the paper's delays, scaled
    dict(n_in=2, input_delays=(0, 2), feedback_delays=(1, 3)),  # a delay that is not used
    dict(input_delays=(1,), feedback_delays=(2,)),  # one delay each, no instantaneous input
    dict(feedback_delays=(1, 2, 3)),  # the generic (not unrolled) delay count
]


def _case(cfg, k, hidden=4, seed=0, dtype=jnp.float64, lengths=(37, 11)):
    rng = np.random.default_rng(seed)
    template = DRN(hidden, key=jax.random.PRNGKey(seed), dtype=dtype, **cfg)
    draw = lambda a: jnp.asarray(rng.uniform(-0.8, 0.8, (k,) + a.shape), dtype)
    xs = jax.vmap(lambda mm: ravel_pytree(mm)[0])(jax.tree_util.tree_map(draw, template))
    # two experiments of different lengths (F sums over them), each from its own history
    us = [rng.normal(size=(q, template.n_in)).astype(dtype) for q in lengths]
    ys = [np.tanh(np.cumsum(u[:, :1], 0) * 0.3)[:, 0].astype(dtype) for u in us]
    return template, xs, us, ys


def _run(template, xs, seqs, want, native, reverse=False):
    fn = jax.jit(
        lambda x: lanes_pass(template, x, seqs, want=want, chunk=4, native=native, reverse=reverse)
    )
    return fn(xs)


@needs_kernel
@pytest.mark.parametrize("cfg", CONFIGS)
def test_native_equals_xla_lane_pass_float64(cfg):
    # K = 11: one full block of members and a padded one (16 lanes a block in float64)
    template, xs, us, ys = _case(cfg, k=11)
    seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
    seqs[1] = seqs[1]._replace(c0=seqs[1].c0 + 0.25)  # a nonzero initial output history
    close = lambda b, a: np.testing.assert_allclose(
        b, a, rtol=1e-11, atol=1e-13 * float(jnp.max(jnp.abs(a)))
    )
    f, g = _run(template, xs, seqs, "grad", False)
    fn, gn = _run(template, xs, seqs, "grad", True)
    close(fn, f)
    close(gn, g)
    # the rollout alone (`want="loss"`) against the same F (one XLA compile fewer)
    close(_run(template, xs, seqs, "loss", True)[0], f)


@needs_kernel
@pytest.mark.parametrize("cfg", CONFIGS)
def test_native_reverse_mode_equals_eq14(cfg):
    # the kernel's reverse mode (want 3: tape, then the adjoint backwards) against its eq. (14)
    # and the XLA lane pass, K = 11 (a padded block), two experiments, one from a nonzero
    # output history: F bit for bit (the same forward pass), the gradient to rounding
    template, xs, us, ys = _case(cfg, k=11)
    seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
    seqs[1] = seqs[1]._replace(c0=seqs[1].c0 + 0.25)
    f, g = _run(template, xs, seqs, "grad", True)
    fr, gr = _run(template, xs, seqs, "grad", True, reverse=True)
    np.testing.assert_array_equal(fr, f)
    scale = float(jnp.max(jnp.abs(g)))
    np.testing.assert_allclose(gr, g, rtol=1e-11, atol=1e-13 * scale)
    gx = _run(template, xs, seqs, "grad", False)[1]
    np.testing.assert_allclose(gr, gx, rtol=1e-11, atol=1e-13 * scale)


@needs_kernel
def test_native_reverse_mode_float32_short_records_and_nan():
    # float32 against eq. (14) in the kernel; records shorter than the delays (only c0 feeds
    # back); a NaN member stays NaN alone
    template, xs, us, ys = _case(CONFIGS[0], k=40, seed=2, dtype=jnp.float32)
    seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
    f, g = _run(template, xs, seqs, "grad", True)
    fr, gr = _run(template, xs, seqs, "grad", True, reverse=True)
    np.testing.assert_array_equal(fr, f)
    np.testing.assert_allclose(gr, g, rtol=2e-4, atol=2e-5 * float(jnp.max(jnp.abs(g))))
    template, xs, us, ys = _case(CONFIGS[3], k=3, lengths=(2, 1, 5))
    seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
    seqs[0] = seqs[0]._replace(c0=seqs[0].c0 - 0.4)
    f, g = _run(template, xs, seqs, "grad", True)
    fr, gr = _run(template, xs, seqs, "grad", True, reverse=True)
    np.testing.assert_array_equal(fr, f)
    np.testing.assert_allclose(gr, g, rtol=1e-11, atol=1e-13 * float(jnp.max(jnp.abs(g))))
    xs = xs.at[1, 2].set(jnp.nan)
    f, g = (np.asarray(a) for a in _run(template, xs, seqs, "grad", True, reverse=True))
    assert np.isnan(f[1]) and np.isnan(g[1]).any()
    assert np.all(np.isfinite(f[[0, 2]])) and np.all(np.isfinite(g[[0, 2]]))


@needs_kernel
def test_reverse_mode_out_of_memory_is_an_error_not_a_crash():
    # a tape larger than the address space left: the call fails with XLA's RESOURCE_EXHAUSTED
    # naming the tape, and the process lives on (in a child process: the limit stays there)
    code = textwrap.dedent(
        """
        import os, resource
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        from jaxdrn import _native
        assert _native.library() is not None
        q, m = 2_000_000, 10
        st = [(jnp.zeros((q, 2)), jnp.zeros(q), jnp.ones(q), jnp.zeros(2))]
        need = _native.reverse_tape_bytes(q, m, 2, np.float64)
        vm = int(open(f"/proc/{os.getpid()}/statm").read().split()[0]) * 4096
        resource.setrlimit(resource.RLIMIT_AS, (vm + need // 2, resource.RLIM_INFINITY))
        try:
            jax.block_until_ready(_native.lanes_call(
                jnp.zeros((4, 61)), st, hidden=m, delays=(1, 2), want="grad", reverse=True))
        except Exception as err:
            print("ERROR", err)
        print("ALIVE")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert "RESOURCE_EXHAUSTED" in out.stdout and "reverse-mode tape" in out.stdout, out.stderr
    assert "ALIVE" in out.stdout


def test_reverse_mode_is_a_gradient_only():
    template, xs, us, ys = _case(CONFIGS[0], k=2)
    seqs = raw_sequences(template, us[0], ys[0])
    with pytest.raises(ValueError, match="reverse"):
        lanes_pass(template, xs, seqs, want="gn", chunk=4, reverse=True)


@needs_kernel
def test_bptt_ensembles_run_the_kernels_reverse_mode(monkeypatch):
    # gradient="bptt": ensemble_loss_and_grad and fit_ensemble's first-order epochs hand the
    # members to the kernel's reverse mode; the same numbers as without the kernel (the
    # blocked vmap of the one-network reverse pass)
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    models = jaxdrn.init_ensemble(keys, 4, input_scaling=(0.0, 2.0), output_scaling=(0.5, 2.0))
    rng = np.random.default_rng(3)
    u, y = rng.normal(size=(80, 1)), np.sin(np.arange(80) * 0.2)
    calls = []
    lanes_call = _native.lanes_call
    spy = lambda *a, **k: (calls.append(k.get("reverse", False)), lanes_call(*a, **k))[1]
    monkeypatch.setattr(_native, "lanes_call", spy)
    out = jaxdrn.ensemble_loss_and_grad(models, u, y, gradient="bptt")
    assert calls == [True]
    ref = jaxdrn.ensemble_loss_and_grad(models, u, y, gradient="bptt", native=False)
    assert calls == [True]
    np.testing.assert_allclose(out[0], ref[0], rtol=1e-12)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(out[1]), leaves(ref[1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(b))))
    kw = dict(method="adam", epochs=4, learning_rate=1e-2, gradient="bptt")
    fit = jaxdrn.fit_ensemble(models, u, y, **kw)
    assert calls.count(True) > 1
    jax.clear_caches()  # the compiled training chunk is cached by shape
    monkeypatch.setenv("JAXDRN_NATIVE", "0")
    n = len(calls)
    fit_ref = jaxdrn.fit_ensemble(models, u, y, **kw)
    assert len(calls) == n
    np.testing.assert_allclose(fit.history["loss"], fit_ref.history["loss"], rtol=1e-9)


@needs_kernel
@pytest.mark.parametrize("cfg", CONFIGS)
def test_native_gauss_newton_equals_xla_lane_pass(cfg):
    # F, J^T W J (the kernel's register tiles, upper triangle mirrored) and J^T W r, K = 11
    # (a padded block) over two experiments: the XLA lane pass's numbers to rounding
    template, xs, us, ys = _case(cfg, k=11)
    seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
    seqs[1] = seqs[1]._replace(c0=seqs[1].c0 - 0.3)
    ref = _run(template, xs, seqs, "gn", False)
    out = _run(template, xs, seqs, "gn", True)
    for a, b in zip(out, ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13 * float(jnp.max(jnp.abs(b))))
    jtj = np.asarray(out[1])
    np.testing.assert_array_equal(jtj, jtj.transpose(0, 2, 1))
    # dF/dx = 2 J^T W r: the kernel's own gradient, exactly (halving is exact)
    np.testing.assert_array_equal(2 * np.asarray(out[2]), _run(template, xs, seqs, "grad", True)[1])


@needs_kernel
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_native_gauss_newton_weighted_data_under_vmap(dtype):
    # the engine's hook (prepared data) with zero and unequal weights of eq. (12), against the
    # one-network Gauss-Newton pass of each member (J^T W J = sum_t w (t) s s^T)
    from jaxdrn._rtrl import gauss_newton

    template, xs, us, ys = _case(CONFIGS[1], k=13, seed=7, dtype=dtype)
    data = as_dataset(template, us, ys)
    rng = np.random.default_rng(7)
    w = np.asarray(data.w) * rng.choice([0.0, 0.5, 1.0, 2.0], size=data.w.shape)
    data = data._replace(w=jnp.asarray(w, dtype))
    unravel = ravel_pytree(template)[1]
    one = lambda x, d: gauss_newton(unravel(x), d)
    hook = member_fn(template, "gn", chunk=4, single=one, min_lanes=2)
    out = jax.jit(jax.vmap(hook, (0, None)))(xs, data)
    ref = jax.jit(jax.vmap(one, (0, None)))(xs, data)
    tol = dict(rtol=1e-10, atol=1e-12) if dtype == jnp.float64 else dict(rtol=2e-4, atol=2e-5)
    for a, b in zip(out, ref, strict=True):
        scale = float(jnp.max(jnp.abs(b)))
        np.testing.assert_allclose(a, b, rtol=tol["rtol"], atol=tol["atol"] * scale)


@needs_kernel
def test_fit_ensemble_lm_native_gauss_newton_agrees_with_the_xla_pass(monkeypatch):
    # LM epochs of an ensemble with the kernel's Gauss-Newton terms and without the kernel
    # at all: the same training to rounding, grown by three epochs' solves (measured: 7.6e-9
    # relative in the losses)
    keys = jax.random.split(jax.random.PRNGKey(4), 5)
    models = jaxdrn.init_ensemble(keys, 4)
    rng = np.random.default_rng(4)
    u, y = rng.uniform(-1, 1, (120, 1)), np.tanh(np.cumsum(rng.uniform(-1, 1, 120)) * 0.2)
    from jaxdrn import _train

    calls = []
    spy = lambda *a, **k: (calls.append(k["want"]), lanes_call(*a, **k))[1]
    lanes_call = _native.lanes_call
    monkeypatch.setattr(_native, "lanes_call", spy)
    out = jaxdrn.fit_ensemble(models, u, y, method="lm", epochs=3)
    n_native = calls.count("gn")
    assert n_native > 0
    # the compiled training chunk is cached by shape: clear it, or the switch is never traced
    jax.clear_caches()
    monkeypatch.setenv("JAXDRN_NATIVE", "0")
    one_network = []
    xla_gn = _train.gauss_newton
    spy_xla = lambda *a, **k: (one_network.append(1), xla_gn(*a, **k))[1]
    monkeypatch.setattr(_train, "gauss_newton", spy_xla)
    ref = jaxdrn.fit_ensemble(models, u, y, method="lm", epochs=3)
    assert one_network and calls.count("gn") == n_native
    np.testing.assert_allclose(out.history["loss"], ref.history["loss"], rtol=1e-6)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(out.models), leaves(ref.models), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_experiments_shorter_than_the_delays():
    # Q = 2 and 1 with h = 3: the XLA pass runs only its tail (its loop body's slices would not
    # fit), the kernel its steps; both equal the one-network rollout's F
    template, xs, us, ys = _case(CONFIGS[3], k=3, lengths=(2, 1))
    seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
    unravel = ravel_pytree(template)[1]
    sse = lambda x: sum(
        total_sse(unravel(x), as_dataset(template, u, y)) for u, y in zip(us, ys, strict=True)
    )
    ref = [sse(x) for x in xs]
    native = [True] if _native.usable(xs.dtype) else []
    for nat in [False] + native:
        np.testing.assert_allclose(_run(template, xs, seqs, "grad", nat)[0], ref, rtol=1e-12)


@needs_kernel
@pytest.mark.parametrize(
    "reverse, cfg, seed, lengths",
    [(False, CONFIGS[0], 3, (37, 11)), (True, CONFIGS[1], 6, (29, 8, 15))],
)
def test_native_gradient_matches_finite_differences(reverse, cfg, seed, lengths):
    # central differences of F in float64 along every parameter of two members: eq. (14) and
    # the reverse mode (three experiments)
    template, xs, us, ys = _case(cfg, k=2, hidden=3, seed=seed, lengths=lengths)
    seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
    f, g = _run(template, xs, seqs, "grad", True, reverse=reverse)
    loss = jax.jit(lambda x: lanes_pass(template, x, seqs, want="loss", chunk=4, native=True)[0])
    eps = 1e-6
    eye = jnp.eye(xs.shape[1], dtype=xs.dtype)
    for i in range(xs.shape[1]):
        fd = (loss(xs + eps * eye[i]) - loss(xs - eps * eye[i])) / (2 * eps)
        np.testing.assert_allclose(g[:, i], fd, rtol=2e-6, atol=2e-7 * float(jnp.max(f)))


@needs_kernel
def test_native_float32_and_prepared_data_under_vmap(monkeypatch):
    # float32, and the vmap hook of the training engine (prepared data, zero-weight padding)
    template, xs, us, ys = _case(CONFIGS[0], k=9, seed=5, dtype=jnp.float32)
    data = as_dataset(template, us, ys)
    outs = {}
    for native in (False, True):
        monkeypatch.setattr(lanes, "native_choice", lambda *a, n=native, **k: n)
        hook = member_fn(template, "grad", chunk=4)
        outs[native] = jax.jit(jax.vmap(hook, (0, None)))(xs, data)
    for a, b in zip(outs[False], outs[True], strict=True):
        np.testing.assert_allclose(b, a, rtol=2e-4, atol=2e-5 * float(jnp.max(jnp.abs(a))))


@needs_kernel
def test_native_nan_parameter_gives_nan():
    # a diverged member stays visible (the kernel's tanh keeps NaN), the others are untouched
    template, xs, us, ys = _case(CONFIGS[0], k=3)
    seqs = raw_sequences(template, us[0], ys[0])
    xs = xs.at[1, 0].set(jnp.nan)
    f, g = (np.asarray(a) for a in _run(template, xs, seqs, "grad", True))
    assert np.isnan(f[1]) and np.all(np.isfinite(f[[0, 2]])) and np.all(np.isfinite(g[[0, 2]]))
    # the Gauss-Newton tiles work lane by lane: the NaN member's J^T W J alone is NaN
    f, jtj, jtr = (np.asarray(a) for a in _run(template, xs, seqs, "gn", True))
    assert np.isnan(f[1]) and np.isnan(jtj[1]).any() and np.isnan(jtr[1]).any()
    assert np.all(np.isfinite(jtj[[0, 2]])) and np.all(np.isfinite(jtr[[0, 2]]))


@needs_kernel
@pytest.mark.parametrize("dtype, bound", [(np.float64, 5.0), (np.float32, 5.0)])
def test_native_tanh_error_in_ulp(dtype, bound):
    # against tanh in extended precision; measured max 4.5 ulp (float64) and 3.9 (float32),
    # XLA:CPU's own tanh 6.6 / 4.4 on the same points
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [rng.uniform(-1, 1, 200_000), rng.uniform(-25, 25, 200_000), rng.normal(0, 1e-3, 50_000)]
    ).astype(dtype)
    x = np.concatenate(
        [x, np.array([0.0, -0.0, 1e-300 if dtype == np.float64 else 1e-40, 20, -20])]
    )
    x = x.astype(dtype)
    ref = np.tanh(x.astype(np.longdouble))
    ulp = np.spacing(np.abs(ref).astype(dtype)).astype(np.longdouble)
    err = np.abs(_native.tanh(x).astype(np.longdouble) - ref) / ulp
    assert float(err.max()) <= bound
    special = _native.tanh(np.array([np.nan, np.inf, -np.inf, -0.0], dtype))
    assert np.isnan(special[0]) and list(special[1:3]) == [1.0, -1.0] and np.signbit(special[3])


@needs_kernel
def test_ensemble_loss_and_grad_native_and_xla_agree():
    # the public entry point with records (each from its own initial window), both paths
    keys = jax.random.split(jax.random.PRNGKey(2), 6)
    models = jaxdrn.init_ensemble(keys, 4, input_scaling=(0.0, 2.0), output_scaling=(0.5, 2.0))
    rng = np.random.default_rng(2)
    u, y = rng.normal(size=(60, 1)), np.sin(np.arange(60) * 0.2)
    ref = jaxdrn.ensemble_loss_and_grad(models, u, y, native=False)
    out = jaxdrn.ensemble_loss_and_grad(models, u, y, native=True)
    np.testing.assert_allclose(out[0], ref[0], rtol=1e-12)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(out[1]), leaves(ref[1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(b))))


def test_forced_off_runs_the_xla_pass(monkeypatch):
    # JAXDRN_NATIVE=0: the kernel is never called (it would raise here); the XLA pass's F is
    # the sum of squared errors of the one-network rollout
    monkeypatch.setenv("JAXDRN_NATIVE", "0")
    monkeypatch.setattr(_native, "lanes_call", lambda *a, **k: 1 / 0)
    template, xs, us, ys = _case(CONFIGS[0], k=3)
    seqs = raw_sequences(template, us[0], ys[0])
    f, g = lanes_pass(template, xs, seqs, want="grad", chunk=2)
    unravel = ravel_pytree(template)[1]
    ref = [total_sse(unravel(x), as_dataset(template, us[0], ys[0])) for x in xs]
    np.testing.assert_allclose(f, ref, rtol=1e-10)
    assert g.shape == xs.shape and bool(jnp.all(jnp.isfinite(g)))
    assert not _native.usable(jnp.float64)


def test_fallback_when_the_build_fails(monkeypatch, caplog):
    # no compiler: logged at debug level, the XLA pass runs; JAXDRN_NATIVE=1 makes it an error
    monkeypatch.setattr(_native, "_STATE", {})
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.setenv("JAXDRN_CACHE", "/nonexistent/cache")
    monkeypatch.delenv("JAXDRN_NATIVE", raising=False)
    with caplog.at_level(logging.DEBUG, logger="jaxdrn.native"):
        assert _native.library() is None
        assert not _native.usable(jnp.float64)
    assert "XLA pass" in caplog.text
    template, xs, us, ys = _case(CONFIGS[0], k=2)
    seqs = raw_sequences(template, us[0], ys[0])
    f, g = lanes_pass(template, xs, seqs, want="grad", chunk=2)
    assert f.shape == (2,) and g.shape == xs.shape
    monkeypatch.setenv("JAXDRN_NATIVE", "1")
    with pytest.raises(RuntimeError, match="JAXDRN_NATIVE=1"):
        _native.usable(jnp.float64)
    with pytest.raises(RuntimeError, match="native=True"):
        lanes_pass(template, xs, seqs, want="grad", chunk=2, native=True)
    monkeypatch.setenv("JAXDRN_NATIVE", "yes")
    with pytest.raises(ValueError, match="JAXDRN_NATIVE"):
        _native.mode()


def _thread_spy(monkeypatch):
    """Record the kernel thread count of every traced native call (the call itself runs)."""
    seen = []
    call = _native.lanes_call

    def spy(*args, **kwargs):
        seen.append(kwargs["threads"])
        return call(*args, **kwargs)

    monkeypatch.setattr(_native, "lanes_call", spy)
    return seen


@needs_kernel
@pytest.mark.parametrize("dtype, ks", [(jnp.float64, (1, 16, 17, 50)), (jnp.float32, (1, 33))])
def test_native_threads_give_the_one_thread_results(dtype, ks):
    # blocks of 16 (float64) / 32 (float32) members: one block, a full one, one more member;
    # the blocks taken by 1 or 3 threads give the same numbers bit for bit
    for k in ks:
        template, xs, us, ys = _case(CONFIGS[0], k=k, dtype=dtype)
        seqs = [s for u, y in zip(us, ys, strict=True) for s in raw_sequences(template, u, y)]
        run = lambda n, t=template, s=seqs, x=xs: jax.jit(
            lambda x: lanes_pass(t, x, s, want="grad", chunk=4, native=True, native_threads=n)
        )(x)
        one, three = run(1), run(3)
        for a, b in zip(one, three, strict=True):
            np.testing.assert_array_equal(a, b)
        assert one[1].shape == (k, xs.shape[1]) and bool(jnp.all(jnp.isfinite(one[1])))


@needs_kernel
def test_ensemble_loss_and_grad_kernel_threads_static_and_not_oversubscribed(monkeypatch):
    from jaxdrn import _grad
    from jaxdrn import _rtrl_lanes as rl

    keys = jax.random.split(jax.random.PRNGKey(4), 8)
    models = jaxdrn.init_ensemble(keys, 3)
    rng = np.random.default_rng(4)
    u, y = rng.normal(size=(40, 1)), np.sin(np.arange(40) * 0.3)
    seen = _thread_spy(monkeypatch)
    parts = []
    split = rl._parts
    monkeypatch.setattr(rl, "_parts", lambda *a: parts.append(a[1:]) or split(*a))
    monkeypatch.setattr(_grad, "MIN_PART_STEPS", 1)  # parts of 4 members are worth a thread
    monkeypatch.setattr(rl, "default_groups", lambda: 2)
    monkeypatch.delenv("JAXDRN_NATIVE_THREADS", raising=False)
    kw = dict(chunk=4, block=4)
    ref = jaxdrn.ensemble_loss_and_grad(models, u, y, native_threads=1, **kw)
    out = jaxdrn.ensemble_loss_and_grad(models, u, y, **kw)  # the default: one call, 2 threads
    assert seen == [1, 2] and not parts
    # a thread count given by the environment compiles anew (no trace made for another count)
    monkeypatch.setenv("JAXDRN_NATIVE_THREADS", "3")
    jaxdrn.ensemble_loss_and_grad(models, u, y, **kw)
    assert seen == [1, 2, 3] and not parts
    # host parts: one kernel thread each; the XLA pass keeps the host parts by default
    jaxdrn.ensemble_loss_and_grad(models, u, y, workers=2, **kw)
    assert seen[-1] == 1 and parts == [(2, 4)]
    jaxdrn.ensemble_loss_and_grad(models, u, y, native=False, **kw)
    assert parts == [(2, 4), (2, 4)]
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(ref), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="workers.*native_threads"):
        jaxdrn.ensemble_loss_and_grad(models, u, y, workers=2, native_threads=2, **kw)
    with pytest.raises(TypeError, match="native_threads"):
        jaxdrn.ensemble_loss_and_grad(models, u, y, native_threads=1.5, **kw)
    monkeypatch.setenv("JAXDRN_NATIVE_THREADS", "two")
    with pytest.raises(ValueError, match="JAXDRN_NATIVE_THREADS"):
        jaxdrn.ensemble_loss_and_grad(models, u, y, **kw)


@needs_kernel
@pytest.mark.parametrize("method", ["adam", "lm"])
def test_fit_ensemble_kernel_threads(monkeypatch, method):
    # first-order and LM epochs call the kernel with the thread count asked for (a new count
    # traces anew), with no host parts on top; 1 and 2 threads train to the same numbers
    from jaxdrn import _rtrl_lanes as rl

    seen = _thread_spy(monkeypatch)
    parts = []
    split = rl._parts
    monkeypatch.setattr(rl, "_parts", lambda *a: parts.append(a[1:]) or split(*a))
    rng = np.random.default_rng(5)
    u, y = rng.normal(size=(30, 1)), rng.normal(size=(30, 1))
    models = jaxdrn.init_ensemble(jax.random.split(jax.random.PRNGKey(6), 34), 3)
    kw = dict(method=method, epochs=2, block=17)
    kw.update(learning_rate=1e-2) if method == "adam" else None
    results = {}
    for n in (1, 2):
        monkeypatch.setattr(rl, "NATIVE_THREADS", n)
        results[n] = jaxdrn.fit_ensemble(models, u, y, **kw)
        assert seen and set(seen) == {n}
        seen.clear()
    assert not parts
    leaves = lambda r: jax.tree_util.tree_leaves(r.models)
    for a, b in zip(leaves(results[1]), leaves(results[2]), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(results[1].best_val, results[2].best_val)


@needs_kernel
def test_fit_ensemble_native_threads_keyword(monkeypatch):
    # fit_ensemble(native_threads=n): the kernel is traced with exactly n threads (a new count
    # traces anew, the environment's default is not consulted), and 1 and 2 threads give the
    # same models bit for bit
    from jaxdrn import _rtrl_lanes as rl

    seen = _thread_spy(monkeypatch)
    monkeypatch.setattr(rl, "NATIVE_THREADS", 3)  # what None would take; the keyword wins
    rng = np.random.default_rng(8)
    # shapes of their own: compiled chunks of other tests are not traced again
    u, y = rng.normal(size=(31, 1)), rng.normal(size=(31, 1))
    models = jaxdrn.init_ensemble(jax.random.split(jax.random.PRNGKey(9), 34), 4)
    kw = dict(method="adam", learning_rate=1e-2, epochs=2, block=17)
    results = {}
    for n in (1, 2):
        results[n] = jaxdrn.fit_ensemble(models, u, y, native_threads=n, **kw)
        assert seen and set(seen) == {n}
        seen.clear()
    leaves = lambda r: jax.tree_util.tree_leaves(r.models)
    for a, b in zip(leaves(results[1]), leaves(results[2]), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(results[1].best_val, results[2].best_val)


@pytest.mark.parametrize("bad, error", [(0, ValueError), (-2, ValueError), (1.5, TypeError),
                                        (True, TypeError), ("2", TypeError)])  # fmt: skip
def test_fit_ensemble_native_threads_checked(bad, error):
    models = jaxdrn.init_ensemble(jax.random.split(jax.random.PRNGKey(1), 2), 2)
    u = np.zeros((10, 1))
    with pytest.raises(error, match="native_threads"):
        jaxdrn.fit_ensemble(models, u, u, method="adam", epochs=1, native_threads=bad)
