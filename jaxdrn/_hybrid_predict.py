"""k-step-ahead prediction of a `HybridModel` on measured records (`jaxdrn.predict`).

The hybrid's state is the robot's (theta, dtheta, and the armature currents with inductance) and
the network's fed-back torques. Only theta is measured. Its k-step-ahead prediction of y(t)
re-starts the simulation k samples earlier from the state estimated at t - k:

- the angles are the measured y(t - k), the velocities the backward difference
  (y(t - k) - y(t - k - 1)) / dt of the measured angles;
- what is not measured (the currents, the network's past torques) is taken from the hybrid's
  free run over the record up to t - k, which depends on the commands only.

Each record's first two samples are the initial window (the first state estimate); k = inf (or
any k past the record's end) is the free run from that state; samples fewer than k after the
window come from the free run as well (they are predicted from the window). IOData carries no
clock: a record's first sample is at t = 0 for the robot's time-dependent M_u terms.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._hybrid import HybridModel, _history_rows, _rollout_states, _sample


def measured_state(model: HybridModel, y_now, y_before, rest):
    """State rows from measured angles: theta = y_now, dtheta = (y_now - y_before) / dt, and the
    unmeasured rows (the currents with inductance) from `rest`, shape (rows - 2, 2)."""
    rows = [y_now, (y_now - y_before) / model.dt]
    return jnp.concatenate([jnp.stack(rows), rest], axis=0)


@eqx.filter_jit
def _predict(model: HybridModel, u, y, k: int | None):
    """Predictions of y[2:] (Q - 2, 2) from the window y[0:2]; free run when k is None."""
    rows = 3 if model.robot.inductance else 2
    extra = rows - 2
    x0 = measured_state(model, y[1], y[0], jnp.zeros((extra, 2), y.dtype))
    up = u[2:]
    xs, cs = _rollout_states(model, up, x0, jnp.asarray(2 * model.dt, y.dtype))
    free = xs[:, 0]
    if k is None:
        return free
    q, hist = up.shape[0], _history_rows(model)
    # start j predicts y[2 + j], y[2 + j + 1], ... from the state estimated at sample 1 + j
    states = jax.vmap(lambda a, b, r: measured_state(model, a, b, r))(
        y[1 : 1 + q], y[0:q], jnp.concatenate([jnp.zeros((1, extra, 2), y.dtype), xs[:-1, 2:]])
    )
    padded = jnp.concatenate([jnp.zeros((hist, 2), y.dtype), cs[:-1]])
    pasts = jnp.stack([padded[hist - d : hist - d + q] for d in range(1, hist + 1)], axis=1)
    u_pad = jnp.concatenate([up, jnp.zeros((k, 2), up.dtype)])
    starts = jnp.arange(q, dtype=y.dtype)
    one = jax.vmap(lambda x, p, uk, t: _sample(model, x, p, uk, t))

    def step(carry, i):
        x, p = carry
        uk = jax.lax.dynamic_slice_in_dim(u_pad, i, q, 0)
        x, p, _ = one(x, p, uk, (2 + starts + i) * model.dt)
        return (x, p), None

    (x_end, _), _ = jax.lax.scan(step, (states, pasts), jnp.arange(k))
    # y[2 + n] for n >= k - 1 comes from start n - k + 1 after k steps; earlier ones from the
    # window (the free run)
    return jnp.concatenate([free[: k - 1], x_end[: q - k + 1, 0]], axis=0)


def predict_record(model: HybridModel, record, k) -> np.ndarray:
    """k-step-ahead predictions of one record from sample 2 on, (Q - 2, 2), as `predict` wants.

    **Arguments:**

    - `model`: the `HybridModel`.
    - `record`: the `IOData` (checked by the caller: 2 inputs, 2 outputs, more than 2 samples).
    - `k`: a positive int, or `math.inf` for the free run.

    **Returns:**

    The predicted angles, NumPy float64.
    """
    dtype = jnp.result_type(model.robot.arm.m1)
    u, y = jnp.asarray(record.u, dtype), jnp.asarray(record.y, dtype)
    if not math.isclose(record.dt, model.dt, rel_tol=1e-6):
        raise ValueError(f"`data` has dt={record.dt:g} but the hybrid runs at dt={model.dt:g}.")
    q = u.shape[0] - 2
    if q < 1:
        raise ValueError(
            f"record {record.name!r} has {u.shape[0]} samples; a HybridModel needs 2 for its "
            "initial window and at least one more to predict."
        )
    horizon = None if (k == math.inf or k >= q) else int(k)
    return np.asarray(_predict(model, u, y, horizon), np.float64)
