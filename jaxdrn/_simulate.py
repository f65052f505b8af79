"""Sampled simulation of the robot: zero-order hold, fixed-step RK4 substeps inside `lax.scan`."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._robot import Robot, joint_acceleration, quasi_static_current
from ._validate import check_finite, check_positive, check_positive_int, check_shape, is_concrete


class Trajectory(eqx.Module):
    """A simulated record, one row per sample.

    Row k is the state at the *end* of sample k, i.e. at time `t0 + (k + 1) dt`, after `u[k]` was
    held over `[t0 + k dt, t0 + (k + 1) dt)`: y(t) depends on p(t), as the DRN of eq. (11) assumes.

    **Arguments:**

    - `theta`: joint angles [rad], shape (Q, 2).
    - `dtheta`: joint velocities [rad/s], shape (Q, 2).
    - `voltage`: armature voltage applied at the start of each sample (after saturation), (Q, 2).
    - `current`: armature currents [A], (Q, 2), when the robot models inductance; else `None`.
    """

    theta: Float[Array, "Q 2"]
    dtheta: Float[Array, "Q 2"]
    voltage: Float[Array, "Q 2"]
    current: Float[Array, "Q 2"] | None = None


def _voltage(robot, servo, theta, dtheta, uk):
    v = uk if servo is None else servo(theta, dtheta, uk)
    lim = robot.motors.u_max
    return jnp.clip(v, -lim, lim)


def _rk4_quasi_static(robot, servo, x, uk, t, h):
    # L = 0 (eq. 4): the state is (theta, dtheta) stacked as one (2, 2) array, a single carry leaf.
    def f(x, s):
        v = _voltage(robot, servo, x[0], x[1], uk)
        i = quasi_static_current(robot, x[1], v)
        return jnp.stack([x[1], joint_acceleration(robot, x[0], x[1], i, t + s)])

    k1 = f(x, 0.0)
    k2 = f(x + 0.5 * h * k1, 0.5 * h)
    k3 = f(x + 0.5 * h * k2, 0.5 * h)
    k4 = f(x + h * k3, h)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _rk4_inductive(robot, servo, x, uk, t, h):
    # eq. (3) with L > 0: the electrical time constant L/R (~0.3 ms) is far below any usable RK4
    # step, and explicit RK4 on the current diverges once h R / L > 2.78. So the current is not
    # integrated by RK4: at every stage it is the exact solution of L di/ds = u - R i - K_b n dtheta
    # over [0, s] with that stage's voltage and back-EMF frozen,
    # i(s) = i_ss + (i0 - i_ss) exp(-s R / L) (an exponential-integrator treatment). The decay
    # factor lies in (0, 1] for every h, so the scheme is unconditionally stable in the electrical
    # mode, and as L/R -> 0 it tends to eq. (4) exactly; the mechanical states get ordinary RK4.
    mo = robot.motors
    i0 = x[2]
    xm = x[:2]

    def f(xm, s, decay):
        v = _voltage(robot, servo, xm[0], xm[1], uk)
        i_ss = quasi_static_current(robot, xm[1], v)
        i = i_ss + (i0 - i_ss) * decay
        return jnp.stack([xm[1], joint_acceleration(robot, xm[0], xm[1], i, t + s)]), i_ss

    half = jnp.exp(-0.5 * h * mo.R / mo.L)
    full = jnp.exp(-h * mo.R / mo.L)
    k1, _ = f(xm, 0.0, 1.0)
    k2, _ = f(xm + 0.5 * h * k1, 0.5 * h, half)
    k3, _ = f(xm + 0.5 * h * k2, 0.5 * h, half)
    k4, i_ss = f(xm + h * k3, h, full)
    xm = xm + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    i1 = i_ss + (i0 - i_ss) * full
    return jnp.concatenate([xm, i1[None]], axis=0)


# Counts its traces (eqx.debug.get_num_traces), so tests can show a second call does not retrace.
@eqx.debug.assert_max_traces(max_traces=None)
def _simulate_scan(robot, u, dt, x0, servo, substeps, t0):
    step = _rk4_inductive if robot.inductance else _rk4_quasi_static
    h = dt / substeps
    ks = jnp.arange(u.shape[0], dtype=u.dtype)

    def sample(x, inp):
        uk, k = inp
        t = t0 + k * dt
        v0 = _voltage(robot, servo, x[0], x[1], uk)
        sub = lambda j, x: step(robot, servo, x, uk, t + j * h, h).astype(x.dtype)
        x = jax.lax.fori_loop(0, substeps, sub, x)
        return x, (x, v0.astype(x.dtype))

    _, (xs, vs) = jax.lax.scan(sample, x0, (u, ks))
    current = xs[:, 2] if robot.inductance else None
    return Trajectory(theta=xs[:, 0], dtheta=xs[:, 1], voltage=vs, current=current)


_simulate = eqx.filter_jit(_simulate_scan)


def simulate(
    robot: Robot,
    u: Float[Array, "Q 2"],
    *,
    dt: float,
    x0: Float[Array, "4"] | Float[Array, "6"] | None = None,
    servo: Callable | None = None,
    substeps: int = 10,
    t0: float = 0.0,
) -> Trajectory:
    """Simulate the robot from sampled inputs held constant over each sample (zero-order hold).

    Works under `jax.jit`, `jax.vmap` (e.g. over payloads with `with_payload`), `jax.grad` and
    `jax.jvp`; validation runs only on concrete inputs.

    **Arguments:**

    - `robot`: the `Robot`.
    - `u`: inputs, shape (Q, 2): armature voltages [V], or, with `servo`, the servo commands.
    - `dt`: sample time [s], > 0.
    - `x0`: initial state `[theta1, theta2, dtheta1, dtheta2]` (shape (4,)), or with inductance
        optionally `[..., i1, i2]` (shape (6,)); default at rest at theta = 0 with zero current.
    - `servo`: optional callable `servo(theta, dtheta, command) -> voltage` evaluated at every RK4
        stage (a continuous-time joint servo, e.g. `PDServo`); the amplifier then saturates the
        voltage at `robot.motors.u_max`.
    - `substeps`: RK4 steps per sample (internal step `dt / substeps`).
    - `t0`: time of the first sample [s] (for M_u).

    **Returns:**

    A `Trajectory` of Q rows.
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"`robot` must be a Robot; got {type(robot).__name__}.")
    check_shape("u", u, (None, 2))
    if jnp.shape(u)[0] == 0:
        raise ValueError("`u` is empty; it needs at least one sample.")
    check_finite("u", u)
    if servo is not None and not callable(servo):
        raise TypeError(f"`servo` must be callable (e.g. jaxdrn.PDServo()); got {servo!r}.")
    check_positive("dt", dt)
    check_finite("t0", t0)
    substeps = check_positive_int("substeps", substeps)
    u = jnp.asarray(u)
    if not jnp.issubdtype(u.dtype, jnp.floating):
        u = u.astype(jnp.result_type(float))
    rows = 3 if robot.inductance else 2
    # The state's dtype follows the inputs and parameters (float32 stays float32).
    leaves = [x for x in jax.tree_util.tree_leaves((robot, servo)) if eqx.is_inexact_array(x)]
    dtype = jnp.result_type(u, *leaves)
    u = u.astype(dtype)
    if x0 is None:
        x0 = jnp.zeros((rows, 2), dtype=dtype)
    else:
        sizes = (4, 6) if robot.inductance else (4,)
        if jnp.ndim(x0) != 1 or jnp.shape(x0)[0] not in sizes:
            want = " or ".join(f"({s},)" for s in sizes)
            raise ValueError(f"`x0` must have shape {want}; got shape {jnp.shape(x0)}.")
        check_finite("x0", x0)
        x0 = jnp.asarray(x0, dtype=dtype)
        pad = jnp.zeros(2 * rows - x0.shape[0], dtype)
        x0 = jnp.reshape(jnp.concatenate([x0, pad]), (rows, 2))
    if is_concrete(dt):
        dt = float(dt)
    # t0 as an array, not a Python float: filter_jit would treat a float as static and compile
    # once per start time (every record of an experiment starts at another t0).
    t0 = jnp.asarray(t0, dtype=dtype)
    return _simulate(robot, u, dt, x0, servo, substeps, t0)
