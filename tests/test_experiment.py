"""Excitation signals and identification datasets (Section 4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

import jaxdrn
from jaxdrn import aprbs, chirp, make_dataset, multisine, random_steps


@pytest.mark.parametrize(
    "make",
    [
        lambda k: aprbs(k, 500, amplitude=7.0, hold_min=5, hold_max=20, channels=2),
        lambda k: random_steps(k, 500, amplitude=7.0, hold=15, channels=2),
        lambda k: multisine(k, 500, dt=0.01, amplitude=7.0, f_min=0.1, f_max=2.0, channels=2),
    ],
)
def test_signals_reproducible_and_bounded(make):
    a, b, c = make(0), make(0), make(1)
    assert a.shape == (500, 2)
    assert tree_allclose(a, b)
    assert not tree_allclose(a, c)
    assert float(jnp.max(jnp.abs(a))) <= 7.0 + 1e-12
    assert not tree_allclose(a[:, 0], a[:, 1])  # channels are independent
    assert tree_allclose(make(jax.random.key(3)), make(jax.random.key(3)))


def test_aprbs_holds_and_chirp():
    s = np.asarray(aprbs(5, 400, amplitude=1.0, hold_min=10, hold_max=20))
    runs = np.diff(np.flatnonzero(np.diff(s) != 0))
    assert runs.min() >= 10 and runs.max() <= 20
    c = chirp(1000, dt=0.01, amplitude=3.0, f0=0.1, f1=2.0)
    assert c.shape == (1000,) and float(jnp.max(jnp.abs(c))) <= 3.0


def test_signal_bad_input():
    with pytest.raises(ValueError, match="amplitude"):
        aprbs(0, 10, amplitude=-1.0)
    with pytest.raises(ValueError, match="hold_max"):
        aprbs(0, 10, hold_min=5, hold_max=2)
    with pytest.raises(ValueError, match="dt"):
        multisine(0, 10, dt=0.0)


def test_default_dataset():
    d = make_dataset()
    assert d.u_train.shape == d.y_train.shape == (1000, 2)
    assert d.u_val.shape == d.y_val.shape == (1000, 2)
    assert d.mode == "servo" and d.dt == 0.05
    assert float(jnp.max(jnp.abs(d.y_train))) <= 1.57
    assert float(jnp.max(jnp.abs(d.u_train))) <= 10.0
    assert float(jnp.max(jnp.abs(d.v_train))) <= 10.0 + 1e-9
    # Nothing was clipped: the P servo (kd = 0) keeps the arm inside +-1.57 rad.
    assert d.report.clipped_train == 0 and d.report.clipped_val == 0
    assert not d.report.messages
    # Validation is driven by a different signal.
    assert not tree_allclose(d.u_train, d.u_val)
    # The arm follows its reference (correlated with the command, with a lag of the servo's order).
    for j in range(2):
        u, y = np.asarray(d.u_train[:-5, j]), np.asarray(d.y_train[5:, j])
        assert np.corrcoef(u, y)[0, 1] > 0.5


def test_dataset_payload_variants_vmapped():
    payloads = jnp.array([0.0, 1.0, 2.0])
    d = make_dataset(n_train=200, n_val=200, payloads=payloads, settle=20)
    assert d.y_train.shape == (3, 200, 2) and d.y_val.shape == (3, 200, 2)
    single = make_dataset(jaxdrn.default_robot(mT=1.0), n_train=200, n_val=200, settle=20)
    assert tree_allclose(d.y_train[1], single.y_train, rtol=1e-9, atol=1e-11)
    assert tree_allclose(d.u_train[1], single.u_train)
    assert not tree_allclose(d.y_train[0], d.y_train[2])


def test_dataset_other_signals_and_arrays():
    d = make_dataset(
        n_train=200, n_val=200, settle=20, train_signal="multisine", val_signal="chirp"
    )
    assert not tree_allclose(d.u_train, d.u_val)
    u = jnp.zeros((200, 2)).at[50:].set(5.0)
    d = make_dataset(n_train=200, n_val=200, settle=20, train_signal=u)
    assert tree_allclose(d.u_train, u)


def test_open_loop_leaves_the_range_and_is_reported():
    # 9 V on joint 1 drives it up past pi/2 within 2 s; open loop nothing stops it.
    u = jnp.zeros((200, 2)).at[:, 0].set(9.0)
    kw = dict(mode="open_loop", n_train=200, n_val=200, settle=20, train_signal=u)
    with pytest.warns(UserWarning, match="clipped"):
        d = make_dataset(**kw)
    assert d.report.clipped_train > 0
    assert d.report.max_abs_theta > 1.57
    assert float(jnp.max(jnp.abs(d.y_train))) <= 1.57
    with pytest.raises(ValueError, match="1.57"):
        make_dataset(**kw, on_violation="raise")


def test_dataset_bad_input():
    with pytest.raises(ValueError, match="amplitude"):
        make_dataset(amplitude=12.0)
    with pytest.raises(ValueError, match="mode"):
        make_dataset(mode="closed")
    with pytest.raises(ValueError, match="on_violation"):
        make_dataset(on_violation="ignore")
    with pytest.raises(ValueError, match="train_signal"):
        make_dataset(n_train=10, train_signal=jnp.zeros((10, 3)))
    with pytest.raises(ValueError, match="train_signal"):
        make_dataset(n_train=10, train_signal=jnp.full((10, 2), 11.0))
    with pytest.raises(ValueError, match="signal"):
        make_dataset(train_signal="sawtooth")
    with pytest.raises(ValueError, match="payloads"):
        make_dataset(payloads=jnp.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="kp"):
        jaxdrn.PDServo(kp=0.0)
