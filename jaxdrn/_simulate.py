"""Sampled simulation of the robot: zero-order hold, fixed-step RK4 substeps inside `lax.scan`."""

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._convert import as_array
from ._robot import Robot, joint_acceleration, quasi_static_current
from ._validate import (
    check_finite,
    check_positive,
    check_positive_int,
    check_shape,
    first_out_of_range,
    is_concrete,
)

# Incremented each time the scan is traced; tests use it to show a second call does not retrace.
TRACE_COUNT = 0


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


def _rhs_quasi_static(robot, servo, x, uk, t):
    v = _voltage(robot, servo, x[0], x[1], uk)
    i = quasi_static_current(robot, x[1], v)
    return jnp.stack([x[1], joint_acceleration(robot, x[0], x[1], i, t)])


def _rk4_quasi_static(robot, servo, x, uk, t, h):
    # L = 0 (eq. 4): the state is (theta, dtheta) stacked as one (2, 2) array, a single carry leaf.
    def f(x, s):
        return _rhs_quasi_static(robot, servo, x, uk, t + s)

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


def _linear_modes(robot, servo, x0, uk, t):
    # Jacobians of the mechanical right-hand side at rest in three elbow configurations and at
    # x0 (rows theta, dtheta[, current]). With inductance the current has its own
    # (unconditionally stable) exponential update; the quasi-static current's back-EMF damping
    # is the fastest the mechanical modes can see, so its Jacobian bounds them.
    # By central differences: one vmapped right-hand side in the simulation's program (jacfwd
    # doubled its compile time), accurate to well under 1 % for a bound on the step.
    x0 = x0[:2]
    elbows = (0.0, np.pi / 2, np.pi)
    rest = [jnp.stack([x0[0].at[1].set(th2), jnp.zeros_like(x0[1])]) for th2 in elbows]
    states = jnp.stack([x0] + rest)  # (4, 2, 2)
    eps = (1e-6 if x0.dtype == jnp.float64 else 1e-3) * jnp.maximum(1.0, jnp.abs(states))
    eye = jnp.eye(4, dtype=x0.dtype).reshape(4, 2, 2)
    steps = eye[None] * eps[:, None]  # (state, direction, 2, 2)
    pts = jnp.concatenate([states[:, None] + steps, states[:, None] - steps], axis=1)
    f = jax.vmap(jax.vmap(lambda x: _rhs_quasi_static(robot, servo, x, uk, t)))(pts)
    diff = (f[:, :4] - f[:, 4:]).reshape(4, 4, 4)  # (state, direction j, output i)
    h2 = 2.0 * jnp.sum(steps, axis=(2, 3))  # (state, direction)
    return jnp.swapaxes(diff / h2[:, :, None], 1, 2)  # J[state, i, j] = d f_i / d x_j


_linear_modes_jit = eqx.filter_jit(_linear_modes)


def _rk4_gain(z):
    # the stability function of classical RK4 (the amplification of y' = lambda y per step)
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


@functools.lru_cache(maxsize=256)
def _rk4_radius(angle: float) -> float:
    # the largest r with |R(r e^{i angle})| <= 1 along a ray into the left half-plane (bisection
    # from the origin; the RK4 region is connected along such rays, 2.785 on the negative axis)
    lo, hi = 0.0, 4.0
    ray = np.exp(1j * angle)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _rk4_gain(mid * ray) <= 1.0 else (lo, mid)
    return lo


def stable_step(robot: Robot, servo=None, x0=None, t0: float = 0.0, u=None) -> float:
    """The largest RK4 step [s] that is stable for the robot's linearised dynamics.

    The modes of eqs. (4), (6)-(8) linearised at rest (in three elbow configurations and at
    `x0`): a decaying mode lambda needs |R(h lambda)| <= 1 for RK4's stability function R. The
    back-EMF damping through the armature resistance makes one mode fast (about -260 1/s for the
    default robot, so h < 0.0108 s); `simulate` refuses a `dt / substeps` above this limit.
    Unstable physical modes (Re lambda >= 0, e.g. an arm balanced upright) do not restrict h.

    **Arguments:**

    - `robot`: the `Robot`.
    - `servo`: the servo as for `simulate`, or None.
    - `x0`: the initial state as for `simulate` (default at rest at theta = 0).
    - `t0`: the start time (for M_u).
    - `u`: a representative input, shape (2,) (default zero).

    **Returns:**

    The limit h_max in seconds (`inf` when no mode restricts it).
    """
    dtype = jnp.result_type(float)
    x0 = jnp.zeros(4, dtype) if x0 is None else jnp.asarray(x0, dtype)[:4]
    uk = jnp.zeros(2, dtype) if u is None else jnp.asarray(u, dtype)
    t0 = jnp.asarray(t0, dtype)
    return _h_max(_linear_modes_jit(robot, servo, x0.reshape(2, 2), uk, t0))


def _h_max(jacs) -> float:
    h_max = np.inf
    for lam in np.linalg.eigvals(np.asarray(jacs, np.float64)).ravel():
        if not np.isfinite(lam):
            return 0.0
        if lam.real < -1e-12 * max(1.0, abs(lam)):
            h_max = min(h_max, _rk4_radius(float(np.angle(lam))) / abs(lam))
    return float(h_max)


def check_rk4_step(robot, servo, dt, substeps, *, h_max=None) -> None:
    """Raise ValueError naming `substeps`/`dt` when `dt / substeps` exceeds `stable_step`."""
    h_max = stable_step(robot, servo) if h_max is None else h_max
    h = dt / substeps
    if h <= h_max:
        return
    if h_max == 0.0:
        raise ValueError(
            "`x0`/`robot`: the dynamics are not finite at the initial state; check `x0` and "
            "the robot's parameters."
        )
    need = int(np.floor(dt / h_max)) + 1
    raise ValueError(
        f"`substeps`={substeps} at `dt`={dt:g} s gives an RK4 step h = {h:.4g} s, beyond the "
        f"stability limit h < {h_max:.4g} s of this robot's fastest mode (see "
        f"`jaxdrn.simulate`'s notes); the trajectory would blow up. Use substeps >= {need}, or a "
        "smaller `dt`."
    )


def _check_result(tr, dt, substeps, t0) -> None:
    first = first_out_of_range(tr, np.inf)
    if first is not None:
        raise ValueError(
            f"the simulated trajectory is non-finite from sample {first} (t = "
            f"{t0 + (first + 1) * dt:.4g} s) on, with `dt`={dt:g} s and `substeps`={substeps}: "
            "the state left the range the RK4 step can follow (a very large `x0` velocity, "
            "extreme robot parameters or inputs). Check `x0` and the robot, or raise `substeps`."
        )


@eqx.filter_jit
def _simulate(robot, u, dt, x0, servo, substeps, t0, with_modes=False):
    global TRACE_COUNT
    TRACE_COUNT += 1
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
    tr = Trajectory(theta=xs[:, 0], dtheta=xs[:, 1], voltage=vs, current=current)
    # the linearised modes for the step-size check, in the same program (one compilation)
    return tr, (_linear_modes(robot, servo, x0, u[0], t0) if with_modes else None)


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
    - `substeps`: RK4 steps per sample (internal step `dt / substeps`). Explicit RK4 is stable
        only below a step set by the fastest mode of the linearised dynamics (the back-EMF damping
        of the armature: about -260 1/s for the default robot, so `dt / substeps` < 0.0108 s,
        i.e. substeps >= 5 at dt = 0.05 s). A concrete call checks this before simulating and
        raises a ValueError naming the limit and the smallest stable `substeps`; it also raises
        if the trajectory becomes non-finite anyway (extreme `x0` or robot parameters).
        Under `jit`/`vmap`/`grad` neither check runs.
    - `t0`: time of the first sample [s] (for M_u).

    **Returns:**

    A `Trajectory` of Q rows.
    """
    if not isinstance(robot, Robot):
        raise ValueError(f"`robot` must be a Robot; got {type(robot).__name__}.")
    u = as_array("u", u)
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
        x0 = as_array("x0", x0)
        sizes = (4, 6) if robot.inductance else (4,)
        if jnp.ndim(x0) != 1 or jnp.shape(x0)[0] not in sizes:
            want = " or ".join(f"({s},)" for s in sizes)
            raise ValueError(f"`x0` must have shape {want}; got shape {jnp.shape(x0)}.")
        check_finite("x0", x0)
        x0 = jnp.asarray(x0, dtype=dtype)
        pad = jnp.zeros(2 * rows - x0.shape[0], dtype)
        x0 = jnp.reshape(jnp.concatenate([x0, pad]), (rows, 2))
    # Stability and the result are checked only for concrete calls (not under jit/vmap/grad,
    # where make_dataset and users check the outputs themselves).
    concrete = is_concrete((robot, servo, u, dt, x0, t0))
    if is_concrete(dt):
        dt = float(dt)
    t0_value = t0
    # t0 as an array, not a Python float: filter_jit would treat a float as static and compile
    # once per start time (every record of an experiment starts at another t0).
    t0 = jnp.asarray(t0, dtype=dtype)
    tr, modes = _simulate(robot, u, dt, x0, servo, substeps, t0, concrete)
    if concrete:
        check_rk4_step(robot, servo, dt, substeps, h_max=_h_max(modes))
        _check_result(tr, dt, substeps, float(t0_value))
    return tr
