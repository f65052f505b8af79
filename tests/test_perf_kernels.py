"""The lane kernels of jaxdrn._rtrl_lanes (gradient, Gauss-Newton terms, loss; member groups; the
vmap hook) against the one-network RTRL of jaxdrn._rtrl, member by member, in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from jaxdrn import DRN
from jaxdrn._bptt import total_sse
from jaxdrn._loss import as_dataset, raw_sequences
from jaxdrn._rtrl import gauss_newton
from jaxdrn._rtrl_lanes import lanes_pass, member_fn

CONFIGS = [
    dict(input_scaling=(0.2, 1.5), output_scaling=(0.1, 3.0)),
    dict(n_in=2, input_delays=(0, 2), feedback_delays=(1, 3)),
]


def _case(cfg, k=5, q=23, seed=0):
    rng = np.random.default_rng(seed)
    template = DRN(3, key=jax.random.PRNGKey(seed), **cfg)
    draw = lambda a: jnp.asarray(rng.uniform(-0.8, 0.8, (k,) + a.shape))
    models = jax.tree_util.tree_map(draw, template)
    xs = jax.vmap(lambda mm: ravel_pytree(mm)[0])(models)
    u = jnp.asarray(rng.normal(size=(q, template.n_in)))
    y = jnp.asarray(rng.normal(size=(q,)))
    return template, models, xs, u, y


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(b))))


@pytest.mark.parametrize("cfg, groups", [(CONFIGS[0], 2), (CONFIGS[1], 1)])
def test_lanes_pass_equals_one_network_rtrl(cfg, groups):
    # K = 5 in chunks of 2 over `groups` loops: padded chunks and groups; unroll 2 leaves a tail
    template, models, xs, u, y = _case(cfg)
    ref = jax.vmap(lambda mm: gauss_newton(mm, as_dataset(mm, u, y)))(models)
    seqs = raw_sequences(template, u, y)
    run = lambda want: lanes_pass(template, xs, seqs, want=want, chunk=2, unroll=2, groups=groups)
    f, jtj, jtr = run("gn")
    for a, b in zip((f, jtj, jtr), ref, strict=True):
        _close(a, b)
    f, g = run("grad")
    _close(f, ref[0])
    _close(g, 2.0 * ref[2])
    _close(run("loss")[0], ref[0])


def test_member_fn_vmap():
    # prepared data with two experiments of different lengths (padding weighs zero), as the
    # training engine holds it; the hook under vmap and unbatched
    template, models, xs, u, y = _case(CONFIGS[0], k=4, q=19, seed=1)
    data = as_dataset(template, [u, u[:8]], [y, y[:8]])
    ref = jax.vmap(lambda mm: gauss_newton(mm, data))(models)
    gn = member_fn(template, "gn", chunk=3)
    for a, b in zip(jax.vmap(gn, (0, None))(xs, data), ref, strict=True):
        _close(a, b)
    for a, b in zip(gn(xs[1], data), ref, strict=True):
        _close(a, b[1])
    loss = member_fn(template, "loss", chunk=3)
    ref_loss = jax.vmap(lambda mm: total_sse(mm, data))(models)
    _close(jax.vmap(loss, (0, None))(xs, data), ref_loss)
    # fewer members than min_lanes run the one-network function vmapped, more the lanes (a
    # marked `single`, 2 F, tells the two apart)
    unravel = ravel_pytree(template)[1]
    one = lambda x, d: 2.0 * total_sse(unravel(x), d)
    few = jax.vmap(member_fn(template, "loss", chunk=3, single=one, min_lanes=2), (0, None))
    _close(few(xs[:1], data), 2.0 * ref_loss[:1])
    _close(few(xs, data), ref_loss)


@pytest.mark.slow
def test_member_fn_per_member_data_and_while_loop():
    # one dataset per member (the fallback), and the hook inside a vmapped while loop
    template, models, xs, u, y = _case(CONFIGS[0], k=4, q=19, seed=1)
    data = as_dataset(template, [u, u[:8]], [y, y[:8]])
    ref = jax.vmap(lambda mm: gauss_newton(mm, data))(models)
    grad = member_fn(template, "grad", chunk=3)
    per_member_data = jax.tree_util.tree_map(lambda a: jnp.stack([a] * 4), data)
    _close(jax.vmap(grad)(xs, per_member_data)[1], 2.0 * ref[2])

    def descend(x, step):
        def body(c):
            i, x = c
            return i + 1, x - 1e-2 * step(x)

        return jax.lax.while_loop(lambda c: c[0] < 3, body, (0, x))[1]

    unravel = ravel_pytree(template)[1]
    ours = jax.vmap(lambda x: descend(x, lambda z: grad(z, data)[1]))(xs)
    theirs = jax.vmap(lambda x: descend(x, lambda z: 2.0 * gauss_newton(unravel(z), data)[2]))(xs)
    _close(ours, theirs)


def test_bad_arguments_are_named():
    template, _, xs, u, y = _case(CONFIGS[0], k=2)
    with pytest.raises(ValueError, match="want"):
        lanes_pass(template, xs, raw_sequences(template, u, y), want="jac", chunk=2)
    with pytest.raises(ValueError, match="n_out"):
        member_fn(DRN(2, key=jax.random.PRNGKey(0), n_out=2), "grad", chunk=2)


def test_workers_equal_one_call_and_per_member(monkeypatch):
    # K = 5 over 2 host threads: parts of 3 (one padded copy, cut off again); equal to one call
    # and to the one-network RTRL member by member
    from jaxdrn import _rtrl_lanes, ensemble_loss_and_grad, loss_and_grad

    monkeypatch.setattr("jaxdrn._grad.MIN_PART_STEPS", 1)  # split even this small a problem
    parts = []
    split = _rtrl_lanes._parts
    monkeypatch.setattr(_rtrl_lanes, "_parts", lambda *a: parts.append(a[1:]) or split(*a))

    _, models, _, u, y = _case(CONFIGS[1], k=5, q=17, seed=2)
    f2, g2 = ensemble_loss_and_grad(models, u, y, chunk=2, workers=2)
    assert parts == [(2, 3)]
    f1, g1 = ensemble_loss_and_grad(models, u, y, chunk=2, workers=1)
    fr, gr = jax.vmap(lambda mm: loss_and_grad(mm, u, y))(models)
    flat = jax.vmap(lambda mm: ravel_pytree(mm)[0])
    for f, g in ((f2, g2), (f1, g1)):
        _close(f, fr)
        _close(flat(g), flat(gr))
    with pytest.raises(ValueError, match="workers"):
        ensemble_loss_and_grad(models, u, y, workers=0)


def test_in_workers_falls_back_inside_jit():
    from jaxdrn._rtrl_lanes import in_workers

    x = jnp.arange(10.0)
    np.testing.assert_array_equal(in_workers(lambda a: 2 * a, x, 3), 2 * x)
    np.testing.assert_array_equal(jax.jit(lambda a: in_workers(lambda b: 2 * b, a, 3))(x), 2 * x)


def test_gauss_newton_temporaries_flat_in_q():
    # fit's path (prepared data, one experiment): nothing of length Q is copied, the (Q, P)
    # Jacobian never exists; the temporaries are those of one block of GN_BLOCK steps
    from jaxdrn._rtrl import GN_BLOCK

    template = DRN(3, key=jax.random.PRNGKey(0))
    p = ravel_pytree(template)[0].shape[0]

    def temp(q):
        data = as_dataset(template, jnp.zeros((q, 1)), jnp.zeros((q, 1)))
        compiled = jax.jit(gauss_newton).lower(template, data).compile()
        return compiled.memory_analysis().temp_size_in_bytes

    # a few (GN_BLOCK, P) arrays, whatever Q; one vector of length Q = 2e5 alone is 1.6 MB
    assert temp(200_000) <= 4 * GN_BLOCK * p * 8


def _blocked_against_scan(cfg):
    # several blocks and a shorter tail (23 = 4 * 5 + 3), one block, and two experiments of
    # different lengths (padding weighs zero), against the one-step RTRL scan; one program
    from jaxdrn._rtrl import gauss_newton_blocks, rtrl_scan

    rng = np.random.default_rng(3)
    model = DRN(3, key=jax.random.PRNGKey(4), **cfg)
    u = jnp.asarray(rng.normal(size=(23, model.n_in)))
    y = jnp.asarray(rng.normal(size=(23, model.n_out)))
    data = as_dataset(model, [u, u[:9]], [y, y[:9]])

    @jax.jit
    def both(model, data):
        first = jax.tree_util.tree_map(lambda a: a[0], data)
        scans = jax.vmap(lambda e: rtrl_scan(model, e, want="gn"))(data)
        ref = tuple(a[0] for a in scans), tuple(jnp.sum(a, axis=0) for a in scans)
        got = gauss_newton_blocks(model, first, block=5), gauss_newton(model, data)
        return ref, got

    ref, got = both(model, data)
    for pair_ref, pair_got in zip(ref, got, strict=True):
        for a, b in zip(pair_got, pair_ref, strict=True):
            _close(a, b)


def test_blocked_gauss_newton_equals_step_scan():
    _blocked_against_scan(CONFIGS[0])


@pytest.mark.slow
def test_blocked_gauss_newton_equals_step_scan_mimo():
    _blocked_against_scan(dict(n_in=2, n_out=2, feedback_delays=(1, 3)))


@pytest.mark.slow
def test_gauss_newton_under_vmap_runs_per_member_scan():
    # an ensemble's members each run the one-step scan: the blocked pass under vmap would hold
    # K blocks of (GN_BLOCK, P) temporaries
    from jaxdrn._rtrl import GN_BLOCK

    template, models, xs, u, y = _case(CONFIGS[0], k=8, q=GN_BLOCK)
    data = as_dataset(template, u, y)
    fn = jax.jit(jax.vmap(lambda mm: gauss_newton(mm, data)))
    temp = fn.lower(models).compile().memory_analysis().temp_size_in_bytes
    assert temp < 8 * GN_BLOCK * xs.shape[1] * 8
    one = gauss_newton(jax.tree_util.tree_map(lambda a: a[3], models), data)
    for a, b in zip(fn(models), one, strict=True):
        _close(a[3], b)


@pytest.mark.slow
def test_fit_ensemble_first_order_parts_equal_one_call(monkeypatch):
    # Adam, K = 8 in blocks of 2, the XLA lane pass (the native kernel splits its calls over
    # its own threads instead): two host threads with 4 members each give the members'
    # results of one call bit for bit; LM never splits
    from jaxdrn import _members, _rtrl_lanes, fit_ensemble, init_ensemble

    monkeypatch.setenv("JAXDRN_NATIVE", "0")

    parts = []
    split = _rtrl_lanes._parts
    monkeypatch.setattr(_rtrl_lanes, "_parts", lambda *a: parts.append(a[1:]) or split(*a))
    rng = np.random.default_rng(5)
    u, y = jnp.asarray(rng.normal(size=(17, 1))), jnp.asarray(rng.normal(size=(17, 1)))
    models = init_ensemble(jax.random.split(jax.random.PRNGKey(6), 8), 3)
    kw = dict(method="adam", epochs=2, learning_rate=1e-2, block=2)
    results = {}
    for w in (2, 1):
        monkeypatch.setattr(_members, "default_workers", lambda w=w: w)
        results[w] = fit_ensemble(models, u, y, **kw)
    assert parts and all(p == (2, 4) for p in parts)
    for a, b in zip(*(jax.tree_util.tree_leaves(r.models) for r in results.values()), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(results[2].best_val, results[1].best_val)


@pytest.mark.parametrize("cfg", [{}, dict(n_in=2, n_out=2)])
def test_quick_compile_keeps_lm_results(monkeypatch, cfg):
    # fit's chunk compiled with XLA:CPU's LLVM IR emitters (jaxdrn._compile, half the compile
    # time) trains float64 Levenberg-Marquardt to the numbers of XLA's default emitters, to
    # rounding (SISO: 2.4e-12 relative in the loss after 6 epochs; bit for bit in the benchmark
    # configuration); the hook really compiles with and without the option (the default emitters
    # named explicitly: tests/conftest.py turns them off for the whole suite through XLA_FLAGS)
    import jaxdrn
    from jaxdrn import _compile

    if jax.default_backend() != "cpu":
        pytest.skip("the option is an XLA:CPU one")
    rng = np.random.default_rng(4)
    model = DRN(4, key=jax.random.PRNGKey(2), **cfg)
    u = rng.normal(size=(120, model.n_in))
    y = np.tanh(np.cumsum(u, axis=0) * 0.1)[:, : model.n_out]
    results = {}
    for quick in (True, False):
        monkeypatch.setattr(_compile, "CPU_OPTIONS", {"xla_cpu_use_fusion_emitters": not quick})
        results[quick] = jaxdrn.fit(model, u, y, method="lm", epochs=6)
    assert results[True].epochs == results[False].epochs == 6
    loss = {k: np.asarray(r.history["loss"]) for k, r in results.items()}
    np.testing.assert_allclose(loss[True], loss[False], rtol=1e-10, atol=0)
    for a, b in zip(*(jax.tree_util.tree_leaves(r.model) for r in results.values()), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12)


def test_quick_jit_falls_back_on_an_unknown_option(monkeypatch):
    # an XLA that does not know the option: the call compiles with the defaults instead
    from jaxdrn import _compile

    monkeypatch.setattr(_compile, "CPU_OPTIONS", {"xla_cpu_no_such_option_here": True})
    monkeypatch.setattr(_compile, "_refused", set())
    f = _compile.quick_jit(lambda a: a * 2.0 + 1.0)
    np.testing.assert_array_equal(f(jnp.arange(3.0)), jnp.arange(3.0) * 2.0 + 1.0)
    if jax.default_backend() == "cpu":
        assert _compile._refused == {(("xla_cpu_no_such_option_here", True),)}
