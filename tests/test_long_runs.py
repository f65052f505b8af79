"""Long free runs stay finite, or the library says where they left the valid range (issue 6).

The default run uses 1e4 steps; the 1e5-step versions are marked slow.
"""

import jax
import numpy as np
import pytest

import jaxdrn
from jaxdrn import first_out_of_range

THETA_LIMIT = 1.57


def _tanh_bound(model):
    # |c| <= sum |w2| + |b2| for any input: the hidden layer is tanh-bounded (eqs. 9-10)
    return float(np.sum(np.abs(model.w2)) + np.sum(np.abs(model.b2)))


@pytest.fixture(scope="module")
def trained():
    data = jaxdrn.make_dataset(n_train=400, n_val=400)
    model = jaxdrn.DRN(10, key=jax.random.PRNGKey(0), input_scaling=(0.0, 10.0))
    res = jaxdrn.fit(
        model, data.u_train[:, 0], data.y_train[:, 0], stopping=jaxdrn.Stopping(epochs=15)
    )
    return res.model


def _drn_runs(q, trained):
    u = jaxdrn.aprbs(0, q, amplitude=9.0, hold_min=5, hold_max=20)
    for model in (jaxdrn.paper_drn(1), jaxdrn.paper_drn(2), trained):
        c = np.asarray(model(u))
        assert c.shape == (q,)
        assert first_out_of_range(c, np.inf) is None  # finite everywhere
        assert np.abs(c).max() <= _tanh_bound(model) + 1e-9
    # The trained network stays inside the joint range it was trained on.
    assert first_out_of_range(np.asarray(trained(u)), THETA_LIMIT) is None


def test_drn_free_run_1e4(trained):
    _drn_runs(10_000, trained)


@pytest.mark.slow
def test_drn_free_run_1e5(trained):
    _drn_runs(100_000, trained)


def _robot_run(q):
    u = jaxdrn.aprbs(1, q, amplitude=9.0, hold_min=5, hold_max=20, channels=2)
    tr = jaxdrn.simulate(jaxdrn.default_robot(), u, dt=0.05, servo=jaxdrn.PDServo())
    assert first_out_of_range(tr, np.inf) is None  # every field finite
    assert first_out_of_range(tr.theta, THETA_LIMIT) is None  # the servo keeps the range
    return tr


def test_robot_servo_run_1e4():
    _robot_run(10_000)


@pytest.mark.slow
def test_robot_servo_run_1e5():
    _robot_run(100_000)


def test_open_loop_run_reports_where_it_left_the_range():
    # Open loop the arm falls: the report says where the record first left +-1.57 rad.
    with pytest.warns(UserWarning, match="first at training sample"):
        d = jaxdrn.make_dataset(mode="open_loop", n_train=200, n_val=200)
    k = d.report.first_clipped_train
    assert k is not None and d.report.clipped_train > 0
    y = np.abs(np.asarray(d.y_train))  # clipped to the limit from sample k on
    assert y[k].max() == THETA_LIMIT and y[:k].max() < THETA_LIMIT
    assert k == first_out_of_range(y, THETA_LIMIT - 1e-12)


def test_first_out_of_range():
    x = np.zeros((10, 2))
    assert first_out_of_range(x, 1.0) is None
    x[7, 1] = np.nan
    x[8, 0] = 5.0
    assert first_out_of_range(x, 1.0) == 7  # NaN counts as out of range
    assert first_out_of_range(x[8:], 1.0) == 0
    assert first_out_of_range(x.T, 1.0, axis=1) == 7
    tree = {"a": np.zeros(10), "b": np.where(np.arange(10) == 4, np.inf, 0.0)}
    assert first_out_of_range(tree, np.inf) == 4
