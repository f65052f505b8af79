"""Faults found by a reliability attack: each ends quickly with a clear error, or works correctly.

Model files (ensembles, header digest and validation, permissions, multi-process writes, paths),
the array-like converter at the public boundary, and simulate's RK4 stability limit. Cases that
could hang or exhaust memory run in a subprocess with a timeout, so a regression fails instead of
stalling the suite.
"""

import array
import hashlib
import json
import os
import stat
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from helpers import tree_allclose

import jaxdrn
from jaxdrn import DRN, _io, load_model, save_model

KEY = jax.random.PRNGKey(0)
M = DRN(3, key=KEY)
U = np.linspace(-1.0, 1.0, 50)
Y = np.sin(3 * U)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run_python(code: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT,
    )  # fmt: skip


def _header(path):
    lines = path.read_bytes().split(b"\n", 2)
    return json.loads(lines[1]), lines


def _rewrite(path, header, *, redigest: bool):
    """Write `path` back with an edited header (re-signed like a 0.1 file if not `redigest`)."""
    _, lines = _header(path)
    header = dict(header)
    if redigest:
        header[_io._DIGEST] = hashlib.sha256(_io._canonical(header)).hexdigest()
    path.write_bytes(b"\n".join([lines[0], json.dumps(header).encode(), lines[2]]))


# --- case 5: ensembles ----------------------------------------------------------------------------
def test_ensemble_round_trip(tmp_path):
    ms = jaxdrn.init_ensemble(jax.random.split(KEY, 3), 4, feedback_delays=(1, 3))
    path = tmp_path / "ens.jaxdrn"
    save_model(path, ms)
    assert _header(path)[0]["members"] == 3
    back = load_model(path)
    assert back.w1.shape == (3, 4, 2) and back.feedback_delays == (1, 3)
    assert tree_allclose(back, ms, rtol=0, atol=0)
    single = DRN(4, key=KEY)
    save_model(path, single)
    assert "members" not in _header(path)[0] and tree_allclose(load_model(path), single, rtol=0)
    bad = jax.tree_util.tree_map(lambda a: a[:2] if a.ndim == 3 else a, ms)  # members disagree
    with pytest.raises(TypeError, match="`model`.*stacked"):
        save_model(path, bad)


# --- case 6: the header is covered and validated ------------------------------------------------
def test_header_edit_is_detected(tmp_path):
    path = tmp_path / "net.jaxdrn"
    save_model(path, M)
    blob = path.read_bytes()
    i = blob.index(b'"feedback_delays": [1, 2]') + len(b'"feedback_delays": [')
    flipped = bytearray(blob)
    flipped[i] = ord("5")  # [1, 2] -> [5, 2]: same shapes, other network
    path.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="header's checksum"):
        load_model(path)
    path.write_bytes(blob)
    header, _ = _header(path)
    for edit in (
        {**header, "model": {**header["model"], "output_scaling": [[0.0], [2.0]]}},
        {**header, "model": {k: v for k, v in header["model"].items() if k != "input_delays"}},
        {**header, "extra": 1},
    ):
        _rewrite(path, edit, redigest=False)
        with pytest.raises(ValueError, match="checksum"):
            load_model(path)


def _v01(header):
    """The header as jaxdrn 0.1 wrote it: no format, digest or model_kind."""
    return {k: v for k, v in header.items() if k not in ("format", _io._DIGEST, "model_kind")}


def test_header_fields_validated_before_building(tmp_path):
    path = tmp_path / "net.jaxdrn"
    save_model(path, M)
    header, _ = _header(path)
    _rewrite(path, _v01(header), redigest=False)
    assert tree_allclose(load_model(path), M, rtol=0, atol=0)  # 0.1 files still load
    base = _v01(header)
    cfg = base["model"]
    cases = [
        ({**cfg, "hidden": 1_000_000_000}, r"needs 48000000008 bytes of weights"),
        ({**cfg, "hidden": "3"}, "'hidden' must be an integer"),
        ({**cfg, "hidden": True}, "'hidden' must be an integer"),
        ({k: v for k, v in cfg.items() if k != "input_delays"}, "lacks \\['input_delays'\\]"),
        ({**cfg, "colour": "red"}, "unknown fields \\['colour'\\]"),
        ({**cfg, "feedback_delays": [0, 2]}, "'feedback_delays'"),
        ({**cfg, "output_scaling": [[0.0], [-1.0]]}, "'output_scaling'"),
        ({**cfg, "dtype": "int8"}, "'dtype'"),
    ]
    for bad, pattern in cases:
        _rewrite(path, {**base, "model": bad}, redigest=False)
        with pytest.raises(ValueError, match=pattern):
            load_model(path)
    sec = base["sections"][0]
    for bad_sec, pattern in (
        ({**sec, "length": "abc"}, "'length' must be an integer"),
        ({**sec, "length": -1}, "'length' must be an integer"),
        ({**sec, "sha256": "00"}, "'sha256' must be 64 hex"),
        ({"name": "model"}, "exactly 'name', 'length' and 'sha256'"),
    ):
        _rewrite(path, {**base, "sections": [bad_sec]}, redigest=False)
        with pytest.raises(ValueError, match=pattern):
            load_model(path)
    _rewrite(path, {**base, "model_kind": "spline"}, redigest=False)
    with pytest.raises(ValueError, match="unknown model kind 'spline'"):
        load_model(path)
    _rewrite(path, {**base, "members": 0}, redigest=False)
    with pytest.raises(ValueError, match="'members'"):
        load_model(path)
    _rewrite(path, base, redigest=False)
    path.write_bytes(path.read_bytes() + b"tail")
    with pytest.raises(ValueError, match="unexpected bytes"):
        load_model(path)


def test_huge_hidden_refused_without_allocating(tmp_path):
    # run in a child with an address-space limit: building the template would need 12 GB
    path = tmp_path / "huge.jaxdrn"
    save_model(path, M)
    header, _ = _header(path)
    _rewrite(path, {**header, "model": {**header["model"], "hidden": 10**9}}, redigest=True)
    out = _run_python(f"""
        import resource
        resource.setrlimit(resource.RLIMIT_AS, (6 * 2**30, 6 * 2**30))
        import jaxdrn
        try:
            jaxdrn.load_model({str(path)!r})
        except ValueError as err:
            print("REFUSED", err)
    """)
    assert "REFUSED" in out.stdout and "bytes of weights" in out.stdout, out.stderr[-2000:]


# --- case 9: permissions; case 11: bytes paths; case 14: one writer -----------------------------
def test_mode_follows_umask_and_is_kept_on_overwrite(tmp_path):
    path = tmp_path / "net.jaxdrn"
    old = os.umask(0o022)
    try:
        save_model(path, M)
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o644
        os.umask(0o077)
        save_model(tmp_path / "private.jaxdrn", M)
        assert stat.S_IMODE(os.stat(tmp_path / "private.jaxdrn").st_mode) == 0o600
        os.chmod(path, 0o640)
        save_model(path, M)  # overwrite keeps the file's mode
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o640
    finally:
        os.umask(old)


def test_bytes_path(tmp_path):
    path = os.fsencode(str(tmp_path / "net.jaxdrn"))
    save_model(path, M)
    assert tree_allclose(load_model(path), M, rtol=0, atol=0)


def test_only_process_zero_writes(tmp_path, monkeypatch):
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    save_model(tmp_path / "net.jaxdrn", M)
    assert not os.listdir(tmp_path)
    monkeypatch.setattr(jax, "process_index", lambda: 0)
    save_model(tmp_path / "net.jaxdrn", M)
    assert os.listdir(tmp_path) == ["net.jaxdrn"]


# --- the registry -------------------------------------------------------------------------------
def test_register_model_kind(tmp_path):
    import equinox as eqx

    class Gain(eqx.Module):
        k: jax.Array
        n: int = eqx.field(static=True)

    def check(cfg):
        if set(cfg) != {"n"} or not isinstance(cfg["n"], int) or cfg["n"] < 1:
            raise ValueError(f"bad Gain configuration {cfg!r}")
        return cfg

    _io.register_model_kind(
        "test-gain", Gain, config=lambda m: {"n": m.n},
        template=lambda c: Gain(jnp.zeros(c["n"]), c["n"]), check=check,
    )  # fmt: skip
    try:
        g = Gain(jnp.arange(3.0), 3)
        save_model(tmp_path / "g.jaxdrn", g)
        back = load_model(tmp_path / "g.jaxdrn")
        assert isinstance(back, Gain) and back.n == 3 and tree_allclose(back, g, rtol=0)
        assert _header(tmp_path / "g.jaxdrn")[0]["model_kind"] == "test-gain"
    finally:
        del _io._KINDS["test-gain"]
    with pytest.raises(ValueError, match="unknown model kind 'test-gain'"):
        load_model(tmp_path / "g.jaxdrn")
    with pytest.raises(TypeError, match="`name`"):
        _io.register_model_kind("", Gain, config=dict, template=dict)


# --- case 12: float64 file with x64 off ---------------------------------------------------------
def test_float64_file_loaded_with_x64_off_warns(tmp_path):
    path = tmp_path / "f64.jaxdrn"
    save_model(path, DRN(3, key=KEY, dtype=jnp.float64))
    out = _run_python(f"""
        import warnings
        import jaxdrn
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            m = jaxdrn.load_model({str(path)!r})
        print("DTYPE", m.w1.dtype, "WARN", [str(x.message) for x in w if "x64" in str(x.message)])
    """)
    assert "DTYPE float32" in out.stdout and "loaded as float32" in out.stdout, out.stderr[-2000:]


# --- cases 10 and 12: array-likes at the boundary -----------------------------------------------
@pytest.mark.parametrize(
    "convert",
    [pd.Series, lambda a: pd.DataFrame({"u": a}), lambda a: array.array("d", a), list,
     np.ma.masked_array],
    ids=["Series", "DataFrame", "array.array", "list", "masked-no-mask"],
)  # fmt: skip
def test_array_likes_accepted(convert):
    want = M(U)
    np.testing.assert_array_equal(M(convert(U)), want)
    np.testing.assert_array_equal(M(U, y=convert(Y), mode="series-parallel"),
                                  M(U, y=Y, mode="series-parallel"))  # fmt: skip
    ref = jaxdrn.metrics(Y, np.asarray(want))
    got = jaxdrn.metrics(convert(Y), convert(np.asarray(want)))
    np.testing.assert_array_equal(got["fit"], ref["fit"])
    if convert is not list:  # a list passed to evaluate is a list of experiments
        np.testing.assert_array_equal(
            jaxdrn.evaluate(M, convert(U), convert(Y))["sse"], jaxdrn.evaluate(M, U, Y)["sse"]
        )


def test_array_likes_in_simulate():
    robot = jaxdrn.default_robot()
    u = np.zeros((5, 2))
    want = jaxdrn.simulate(robot, u, dt=0.05).theta
    got = jaxdrn.simulate(robot, pd.DataFrame(u), dt=0.05, x0=[0.0, 0.0, 0.0, 0.0]).theta
    np.testing.assert_array_equal(got, want)


MASKED = np.ma.masked_array(U, mask=U > 0.5)
FAULTS = [
    ("call-complex", lambda: M(U + 1j), TypeError, "`u` is complex"),
    ("call-masked", lambda: M(MASKED), ValueError, "`u` is a masked array with 13 masked"),
    ("call-y-masked", lambda: M(U, y=MASKED, mode="series-parallel"), ValueError, "`y` is a mask"),
    ("call-none", lambda: M(None), TypeError, "`u`"),
    ("call-overflow-f32", lambda: DRN(3, key=KEY, dtype=jnp.float32)(np.full(50, 1e300)),
     ValueError, r"u\[0\] = 1e\+300 overflows float32"),
    ("call-y_init-overflow", lambda: DRN(3, key=KEY, dtype=jnp.float32)(U, y_init=[1e300, 0.0]),
     ValueError, r"y_init\[0\] = 1e\+300 overflows float32"),
    ("metrics-complex", lambda: jaxdrn.metrics(Y + 0j, Y), TypeError, "`y` is complex"),
    ("metrics-masked", lambda: jaxdrn.metrics(Y, MASKED), ValueError, "`y_hat` is a masked"),
    ("evaluate-masked", lambda: jaxdrn.evaluate(M, MASKED, Y), ValueError, "`u` is a masked"),
    ("evaluate-ensemble", lambda: jaxdrn.evaluate(jaxdrn.init_ensemble(jax.random.split(KEY, 2),
                                                                       3), U, Y),
     TypeError, "got a batched DRN"),
    ("simulate-complex", lambda: jaxdrn.simulate(jaxdrn.default_robot(), np.zeros((5, 2)) + 0j,
                                                 dt=0.05), TypeError, "`u` is complex"),
    ("simulate-x0-masked", lambda: jaxdrn.simulate(jaxdrn.default_robot(), np.zeros((5, 2)),
                                                   dt=0.05, x0=np.ma.masked_array(np.zeros(4),
                                                                                  [1, 0, 0, 0])),
     ValueError, "`x0` is a masked"),
    ("make_dataset-signal-complex", lambda: jaxdrn.make_dataset(
        n_train=10, train_signal=np.zeros((10, 2)) + 1j), TypeError, "`train_signal` is complex"),
    ("make_dataset-payloads-masked", lambda: jaxdrn.make_dataset(
        payloads=np.ma.masked_array([0.0, 1.0], [0, 1])), ValueError, "`payloads` is a masked"),
    # case 11: the key and keys arguments named
    ("DRN-key-shape", lambda: DRN(3, key=jnp.zeros(5, jnp.uint32)), ValueError,
     "`key` must be one"),
    ("DRN-key-batch", lambda: DRN(3, key=jax.random.split(KEY, 2)), ValueError,
     "`key` must be one"),
    ("init_ensemble-model-first", lambda: jaxdrn.init_ensemble(M, 3), TypeError, "`keys`"),
    ("init_ensemble-float-keys", lambda: jaxdrn.init_ensemble(jnp.zeros((2, 2))), TypeError,
     "`keys`"),
    ("save_model-type", lambda: save_model("x.jaxdrn", {"w": 1}), TypeError, "`model`"),
]  # fmt: skip


@pytest.mark.parametrize(("call", "exc", "pattern"), [c[1:] for c in FAULTS],
                         ids=[c[0] for c in FAULTS])  # fmt: skip
def test_boundary_faults(call, exc, pattern):
    with pytest.raises(exc, match=pattern):
        call()


# --- case 7: simulate's RK4 stability ------------------------------------------------------------
U_SIM = np.asarray(jaxdrn.aprbs(0, 40, amplitude=8.0, hold_min=5, hold_max=20, channels=2))


@pytest.mark.parametrize("substeps", [1, 2, 3, 4])
def test_unstable_substeps_refused(substeps):
    with pytest.raises(ValueError, match=r"`substeps`=\d.*stability limit h < 0.0108.*>= 5"):
        jaxdrn.simulate(jaxdrn.default_robot(), U_SIM, dt=0.05, servo=jaxdrn.PDServo(),
                        substeps=substeps)  # fmt: skip


def test_stable_step_matches_the_fast_pole():
    from jaxdrn._simulate import stable_step

    h = stable_step(jaxdrn.default_robot(), jaxdrn.PDServo())
    assert 0.0105 < h < 0.0110  # 2.785 / |lambda| with lambda about -258 1/s
    tr = jaxdrn.simulate(jaxdrn.default_robot(), U_SIM, dt=0.05, servo=jaxdrn.PDServo(),
                         substeps=5)  # fmt: skip
    assert np.all(np.isfinite(np.asarray(tr.theta))) and np.max(np.abs(tr.theta)) < 2.0


@pytest.mark.parametrize(
    ("robot", "kw", "pattern"),
    [
        (jaxdrn.default_robot(), dict(dt=1.0), r"`dt`=1 s.*substeps >= 93"),
        (jaxdrn.Robot(motors=jaxdrn.MotorParams(R=1e-6)), dict(dt=0.05), "stability limit"),
        (jaxdrn.default_robot(), dict(dt=0.05, x0=np.array([0.0, 0.0, 1e6, 0.0])),
         "stability limit"),
        (jaxdrn.default_robot(mT=1e6), dict(dt=0.05), "non-finite from sample"),
    ],
    ids=["dt=1", "R=1e-6", "v0=1e6", "mT=1e6"],
)  # fmt: skip
def test_blow_ups_raise(robot, kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        jaxdrn.simulate(robot, U_SIM[:10], servo=jaxdrn.PDServo(), **kw)


def test_make_dataset_unstable_substeps():
    with pytest.raises(ValueError, match="`substeps`=2"):
        jaxdrn.make_dataset(n_train=10, n_val=10, substeps=2)
    with pytest.raises(ValueError, match="`substeps`=3"):  # payload variants run under vmap
        jaxdrn.make_dataset(n_train=10, n_val=10, substeps=3, payloads=[0.0, 0.5])


def test_checks_skipped_under_jit():
    # under jit the step is not checked (tracers), so the values are what RK4 gives
    f = jax.jit(lambda u: jaxdrn.simulate(jaxdrn.default_robot(), u, dt=0.05, substeps=10).theta)
    assert np.all(np.isfinite(np.asarray(f(jnp.asarray(U_SIM)))))


# --- helpers the training engine calls (cases 4 and 8) ------------------------------------------
def test_check_writable(tmp_path):
    _io.check_writable(tmp_path / "run.ckpt")
    assert not os.listdir(tmp_path)  # the probe leaves nothing behind
    with pytest.raises(PermissionError, match="`checkpoint`: cannot write"):
        _io.check_writable("/proc/run.ckpt")  # not writable even as root
    with pytest.raises(FileNotFoundError, match="`checkpoint`: the path is empty"):
        _io.check_writable("")
    with pytest.raises(IsADirectoryError, match="`checkpoint`"):
        _io.check_writable(tmp_path)
    with pytest.raises(FileNotFoundError, match="`checkpoint`: folder"):
        _io.check_writable(tmp_path / "no" / "run.ckpt")


def test_data_fingerprint():
    a = (jnp.asarray(U), jnp.asarray(Y))
    assert _io.data_fingerprint(a, None) == _io.data_fingerprint((U.copy(), Y.copy()), None)
    assert _io.data_fingerprint(a, None) != _io.data_fingerprint((U, Y + 1e-12), None)
    assert _io.data_fingerprint(a, None) != _io.data_fingerprint(a, a)
    assert _io.data_fingerprint(a) != _io.data_fingerprint((U.astype(np.float32), Y))


# --- case 1: the LM trial loop is bounded; case 13: one accurate summation -----------------------
def test_lm_trial_loop_is_bounded():
    # a loss that never decreases with mu_inc < 1 (mu falls forever, never reaching mu_max):
    # without the bound this loops forever inside one compiled call, out of Ctrl-C's reach
    out = _run_python(
        """
        import jax.numpy as jnp
        from jaxdrn._lm import MAX_TRIALS, lm_step
        x = jnp.zeros(2)
        res = lm_step(lambda z: 1.0 + jnp.sum(z * z), x, jnp.asarray(1.0), jnp.eye(2),
                      jnp.ones(2), jnp.asarray(1e-3), mu_dec=0.1, mu_inc=0.5, mu_max=1e10)
        print("DONE", bool(res[3]), abs(float(res[2]) / (1e-3 * 0.5**MAX_TRIALS) - 1) < 1e-5)
    """,
        timeout=60,
    )
    assert "DONE False True" in out.stdout, out.stderr[-2000:]


def test_rtrl_loss_matches_evaluate_in_float32():
    # 2e5 steps: a plain running sum was off by ~1e-4 relative; compensated it agrees with the
    # rollout's reduction (LM's accept test compares the two)
    m = DRN(3, key=KEY, dtype=jnp.float32)
    q = 200_000
    u = np.sin(np.linspace(0.0, 400.0, q)).astype(np.float32)
    y = (0.5 * np.sin(3 * u + 0.1)).astype(np.float32)
    f, _ = jaxdrn.loss_and_grad(m, u, y)
    c = np.asarray(m(u), np.float64)
    exact = np.sum((c - y.astype(np.float64)) ** 2)
    assert abs(float(f) - exact) / exact < 1e-6
    np.testing.assert_allclose(float(f), float(jaxdrn.evaluate(m, u, y)["sse"][0]), rtol=1e-6)


# --- helpers of the trainer cases (cases 2 and 11) ----------------------------------------------
@pytest.mark.parametrize(
    ("kw", "exc", "pattern"),
    [
        (dict(mu_inc=0.5), ValueError, "`mu_inc` must be > 1"),
        (dict(mu_inc=1.0), ValueError, "`mu_inc` must be > 1"),
        (dict(mu_dec=1.0), ValueError, r"`mu_dec` must lie in \(0, 1\)"),
        (dict(mu_dec=0.0), ValueError, "`mu_dec`"),
        (dict(mu=0.0), ValueError, "`mu` must be positive"),
        (dict(mu_max=np.inf), ValueError, "`mu_max` must be finite"),
        (dict(mu_max=1e39, dtype=jnp.float32), ValueError, "`mu_max`=1e\\+39 is not finite in"),
        (dict(mu=1e40, mu_max=1e50, dtype=jnp.float32), ValueError, "`mu`=1e\\+40"),
        (dict(mu="big"), TypeError, "`mu`"),
    ],
)
def test_check_lm_settings(kw, exc, pattern):
    from jaxdrn._lm import check_lm_settings

    args = dict(mu=1e-3, mu_dec=0.1, mu_inc=10.0, mu_max=1e10, dtype=jnp.float64) | kw
    with pytest.raises(exc, match=pattern):
        check_lm_settings(**args)
    check_lm_settings(mu=1e-3, mu_dec=0.1, mu_inc=10.0, mu_max=1e10, dtype=jnp.float32)


def test_stack_drns_names_the_field():
    from jaxdrn._drn import stack_drns

    k1, k2 = jax.random.split(KEY)
    same = stack_drns([DRN(3, key=k1), DRN(3, key=k2)])
    assert same.w1.shape == (2, 3, 2)
    for other, f in (
        (DRN(4, key=k2), "`hidden` \\(4 vs 3\\)"),
        (DRN(3, key=k2, feedback_delays=(1, 3)), "`feedback_delays`"),
        (DRN(3, key=k2, output_scaling=(0.0, 2.0)), "`output_scaling`"),
        (DRN(3, key=k2, n_out=2), "`n_out`"),
        (DRN(3, key=k2, dtype=jnp.float32), "dtype"),
    ):
        with pytest.raises(ValueError, match=r"`models\[1\]` differs from `models\[0\]` in " + f):
            stack_drns([DRN(3, key=k1), other])
    with pytest.raises(TypeError, match=r"`models\[1\]`"):
        stack_drns([DRN(3, key=k1), "net"])


# --- the trainer cases, through fit / fit_ensemble ----------------------------------------------
def test_lm_settings_that_hung_are_refused():
    # each of these looped forever (or until mu_max = inf) in 0.1; run in a child with a timeout
    out = _run_python(
        """
        import jax, jax.numpy as jnp, numpy as np
        import jaxdrn
        m = jaxdrn.DRN(3, key=jax.random.PRNGKey(0), dtype=jnp.float32)
        u = np.linspace(-1, 1, 50); y = np.sin(3 * u)
        for kw in (dict(mu_inc=0.5), dict(mu_inc=1.0), dict(mu_dec=1.5),
                   dict(mu_max=1e39, min_grad=0.0, epochs=500), dict(mu=1e40, mu_max=1e50)):
            try:
                jaxdrn.fit(m, u, y, **kw)
                print("TRAINED", kw)
            except ValueError as err:
                print("REFUSED", str(err).split(";")[0][:60])
    """,
        timeout=120,
    )
    assert out.stdout.count("REFUSED") == 5, out.stdout + out.stderr[-2000:]
    for name in ("`mu_inc` must be > 1", "`mu_dec` must lie in", "`mu_max`=1e+39", "`mu`=1e+40"):
        assert name in out.stdout


def test_int32_limits_named():
    for kw, name in ((dict(chunk=2**31), "`chunk`"), (dict(max_fail=2**40), "`max_fail`"),
                     (dict(epochs=2**40), "`epochs`")):  # fmt: skip
        with pytest.raises(ValueError, match=name + " must be at most 2"):
            jaxdrn.fit(M, U, Y, **kw)


def test_history_sized_by_what_runs():
    # epochs=1e9 allocated three 1e9-entry buffers before the first epoch (killed for memory)
    out = _run_python(
        """
        import resource
        resource.setrlimit(resource.RLIMIT_AS, (8 * 2**30, 8 * 2**30))
        import jax, numpy as np
        import jaxdrn
        m = jaxdrn.DRN(3, key=jax.random.PRNGKey(0))
        u = np.linspace(-1, 1, 5); y = np.sin(3 * u)
        r = jaxdrn.fit(m, u, y, epochs=10**9, goal=1e9)
        print("DONE", r.epochs, len(r.history["loss"]), str(r.stop_reason))
    """,
        timeout=120,
    )
    assert "DONE 0 1 goal" in out.stdout, out.stderr[-2000:]
    from jaxdrn import _engine

    assert _engine.history_length(10**9) == 2**16 and _engine.history_length(100) == 128


def test_history_grows_with_the_epochs_run(monkeypatch):
    # buffers start small and double as epochs run (here from 16, as 2**16 would from 65536)
    ref = jaxdrn.fit(M, U, Y, method="gd", epochs=100, chunk=20, min_grad=0.0)
    from jaxdrn import _engine

    monkeypatch.setattr(_engine, "HISTORY_START", 16)
    got = jaxdrn.fit(M, U, Y, method="gd", epochs=100, chunk=20, min_grad=0.0)
    assert got.epochs == 100 and len(got.history["loss"]) == 101
    assert got.history["loss"] == ref.history["loss"]


def test_checkpoint_probe_and_failed_writes_keep_the_result(tmp_path, monkeypatch):
    with pytest.raises(PermissionError, match="`checkpoint`: cannot write"):
        jaxdrn.fit(M, U, Y, epochs=5, checkpoint="/proc/run.ckpt")
    with pytest.raises(FileNotFoundError, match="`checkpoint`: the path is empty"):
        jaxdrn.fit(M, U, Y, epochs=5, checkpoint="")
    real, calls = _io._atomic_write, []

    def failing(path, blob):  # the disk fills up after the first checkpoint
        calls.append(path)
        if len(calls) > 1:
            raise OSError(28, "No space left on device")
        real(path, blob)

    monkeypatch.setattr(_io, "_atomic_write", failing)
    with pytest.warns(UserWarning, match="writing the checkpoint failed"):
        res = jaxdrn.fit(M, U, Y, epochs=30, checkpoint=str(tmp_path / "run.ckpt"),
                         checkpoint_every=10)  # fmt: skip
    monkeypatch.undo()
    ref = jaxdrn.fit(M, U, Y, epochs=30)
    assert res.epochs == 30 and res.history["loss"] == ref.history["loss"]
    assert len(calls) == 4 and isinstance(load_model(tmp_path / "run.ckpt"), DRN)  # 10, 20, 30, end


def test_resume_with_other_data_refused(tmp_path):
    path = tmp_path / "run.ckpt"
    jaxdrn.fit(M, U, Y, epochs=4, checkpoint=str(path), validation=(U, Y))
    with pytest.raises(ValueError, match="`resume`: .* other training or validation data"):
        jaxdrn.fit(M, U, Y + 0.1, epochs=4, resume=str(path), validation=(U, Y))
    with pytest.raises(ValueError, match="other training or validation data"):
        jaxdrn.fit(M, U, Y, epochs=4, resume=str(path), validation=(U, Y * 2))
    same = jaxdrn.fit(M, U, Y, epochs=4, resume=str(path), validation=(U, Y))
    assert same.epochs == 4
    ck = jaxdrn.Checkpoint(None, resume=str(path), check_data=False)
    assert jaxdrn.fit(M, U, Y + 0.1, epochs=4, checkpoint=ck, validation=(U, Y)).epochs == 4


def test_fit_accepts_array_likes_and_names_faults():
    ref = jaxdrn.fit(M, U, Y, epochs=3, validation=(U, Y))
    got = jaxdrn.fit(M, pd.Series(U), pd.Series(Y), epochs=3,
                     validation=(array.array("d", U), pd.DataFrame({"y": Y})))  # fmt: skip
    assert got.history == {**ref.history, "time": got.history["time"]}
    f, g = jaxdrn.loss_and_grad(M, pd.Series(U), array.array("d", Y))
    assert float(f) == float(jaxdrn.loss_and_grad(M, U, Y)[0])
    assert jaxdrn.jacobian(M, pd.Series(U)).shape == (50, M.n_params)
    ms = jaxdrn.init_ensemble(jax.random.split(KEY, 2), 3)
    assert jaxdrn.ensemble_loss_and_grad(ms, pd.Series(U), pd.Series(Y))[0].shape == (2,)
    m32 = DRN(3, key=KEY, dtype=jnp.float32)
    with pytest.raises(ValueError, match=r"y\[5, 0\] = 1e\+300 overflows float32|y\[5\] = 1e\+300"):
        jaxdrn.fit(m32, U, np.where(np.arange(50) == 5, 1e300, Y), epochs=2)
    with pytest.raises(TypeError, match="`u` is complex"):
        jaxdrn.fit(M, U + 1j, Y, epochs=2)
    with pytest.raises(ValueError, match="validation `u` has 10 samples but validation `y` has 12"):
        jaxdrn.fit(M, U, Y, validation=(U[:10], Y[:12]))


def test_ensemble_faults_named():
    k1, k2 = jax.random.split(KEY)
    with pytest.raises(ValueError, match=r"`models\[1\]` differs from `models\[0\]` in `hidden`"):
        jaxdrn.fit_ensemble([DRN(3, key=k1), DRN(4, key=k2)], U, Y, epochs=2)
    res = jaxdrn.fit_ensemble([DRN(3, key=k1), DRN(3, key=k2)], U, Y, epochs=2)
    with pytest.raises(IndexError, match="`i` = 5 is out of range for an ensemble of 2"):
        res.member(5)
    assert res.member(-1).epochs == res.member(1).epochs
