"""The hybrid model: the (fitted) robot physics with a DRN that supplies the missing torque.

Design: the DRN is a learned part of M_u, the uncertainty torque of eq. (8). At each sample k it
reads the command p(k) and the simulated state (theta(k), dtheta(k)) and, through its own fed-back
outputs, its past torques; its output tau(k) is held over the sample (zero-order hold, like the
command) and enters eq. (6) on the left like M_u. The physics stays the backbone that carries
over to new inputs; the network can only add a state- and command-dependent torque, where a
physics model is usually wrong (unmodelled friction, gravity and inertia errors), rather than
correct the output signal directly. Its output layer starts at zero, so the untrained hybrid is
exactly the physics model.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._drn import DRN
from ._physics import PhysicsProblem, SimulationError, physics_problem
from ._physics_data import prepare_records, validation_records
from ._physics_fit import train_starts
from ._robot import Robot
from ._simulate import _rk4_inductive, _rk4_quasi_static
from ._uncertainty import SumOf, Uncertainty

# The network sees p / 10 V, theta / 1.5 rad, dtheta / 2 rad/s (about unit range for the robot's
# experiments) and emits torques in units of 1 N m.
FEATURE_SCALE = (10.0, 10.0, 1.5, 1.5, 2.0, 2.0)
TORQUE_SCALE = (1.0, 1.0)


class HeldTorque(Uncertainty):
    """A torque held constant over a sample, entering eq. (6) on the left like M_u.

    **Arguments:**

    - `tau`: the torque that the term adds to the drive torque [N m], shape (2,).
    """

    tau: jax.Array

    def __call__(self, arm, theta, dtheta, ddtheta, t):
        # M_u is subtracted from the drive torque, so a torque added to the drive is -tau here
        return -self.tau


def _with_torque(robot: Robot, tau) -> Robot:
    term = HeldTorque(tau)
    extra = term if robot.uncertainty is None else SumOf((robot.uncertainty, term))
    return eqx.tree_at(lambda r: r.uncertainty, robot, extra, is_leaf=lambda x: x is None)


class HybridModel(eqx.Module):
    """Robot physics plus a DRN torque; called like a DRN, `model(u) -> theta` (Q, 2).

    On measured records it works with `jaxdrn.predict`, `evaluate`, `residual_analysis` and
    `compare`: each record's first two samples give the initial state (measured angles, velocity
    by backward difference), and a k-step-ahead prediction re-starts the simulation k samples
    earlier from the state estimated there.

    **Arguments:**

    - `robot`: the (fitted) `Robot`.
    - `key`: PRNG key for the network's initial weights.
    - `hidden`: hidden neurons of the DRN.
    - `feedback_delays`: delays of the DRN's fed-back torques.
    - `servo`: the joint servo of the experiments (e.g. `PDServo()`), or `None` (the commands are
        armature voltages).
    - `dt`: sample time [s].
    - `substeps`: RK4 steps per sample.
    """

    robot: Robot
    drn: DRN
    servo: object
    dt: float = eqx.field(static=True)
    substeps: int = eqx.field(static=True)

    def __init__(
        self, robot, *, key, hidden=4, feedback_delays=(1,), servo=None, dt, substeps=10, drn=None
    ):
        if not isinstance(robot, Robot):
            raise TypeError(f"`robot` must be a jaxdrn.Robot; got {type(robot).__name__}.")
        if servo is not None and not callable(servo):
            raise TypeError(f"`servo` must be callable (e.g. jaxdrn.PDServo()); got {servo!r}.")
        if not float(dt) > 0:
            raise ValueError(f"`dt` must be > 0; got {dt!r}.")
        dtype = jnp.result_type(robot.arm.m1)
        if drn is None:
            drn = DRN(hidden, key=key, n_in=6, n_out=2, input_delays=(0,),
                      feedback_delays=feedback_delays, dtype=dtype)  # fmt: skip
            drn = eqx.tree_at(lambda d: (d.w2, d.b2), drn, (0 * drn.w2, 0 * drn.b2))
        elif not isinstance(drn, DRN) or (drn.n_in, drn.n_out) != (6, 2):
            raise TypeError("`drn` must be a DRN with n_in = 6 and n_out = 2.")
        self.robot, self.drn, self.servo = robot, drn, servo
        self.dt, self.substeps = float(dt), int(substeps)

    n_in = 2
    n_out = 2
    # On measured records (`jaxdrn.predict` and what builds on it) the state at sample t is
    # estimated from the measured angles y(t), y(t - 1): the hybrid's "feedback delays" are 2
    # measured samples, so each record's first two samples are its initial window.
    max_input_delay = 0
    max_feedback_delay = 2

    def simulate(self, u, *, x0=None, t0=0.0):
        """Simulate the hybrid; returns `(theta, dtheta, tau)`, each (Q, 2).

        **Arguments:**

        - `u`: commands (or voltages), shape (Q, 2).
        - `x0`: initial state `[theta1, theta2, dtheta1, dtheta2]`; default at rest at 0.
        - `t0`: time of the first sample [s] (for the robot's time-dependent M_u terms).
        """
        u = jnp.asarray(u, jnp.result_type(self.robot.arm.m1))
        if u.ndim != 2 or u.shape[1] != 2:
            raise ValueError(f"`u` must have shape (Q, 2); got {u.shape}.")
        rows = 3 if self.robot.inductance else 2
        state = jnp.zeros((rows, 2), u.dtype)
        if x0 is not None:
            x0 = jnp.ravel(jnp.asarray(x0, u.dtype))
            state = jnp.reshape(jnp.concatenate([x0, state.ravel()[x0.size :]]), (rows, 2))
        return _rollout(self, u, state, jnp.asarray(t0, u.dtype))

    def __call__(self, u, *, u_init=None, y_init=None, y=None, mode="parallel"):
        """Free-run simulated joint angles, shape (Q, 2) (only `mode="parallel"`)."""
        if mode != "parallel" or u_init is not None or y_init is not None:
            raise ValueError("a HybridModel runs in free run only (mode='parallel', no histories).")
        return self.simulate(u)[0]


def _sample(model: HybridModel, x, past, uk, t):
    """One sample of the hybrid: the DRN torque from (command, state, past torques), then the
    robot's RK4 substeps with it held. `past` (hist, 2) holds the normalised past torques, row
    d - 1 = tau(t - d). Returns the new state, the new `past` and the normalised torque."""
    robot, drn, servo, h = model.robot, model.drn, model.servo, model.dt / model.substeps
    step = _rk4_inductive if robot.inductance else _rk4_quasi_static
    z_in = jnp.concatenate([uk, x[0], x[1]]) / jnp.asarray(FEATURE_SCALE, x.dtype)
    z_fb = jnp.concatenate([past[d - 1] for d in drn.feedback_delays])
    c = drn.cell(z_in, z_fb)  # eqs. (9)-(11)
    rob = _with_torque(robot, jnp.asarray(TORQUE_SCALE, x.dtype) * c)
    sub = lambda j, x: step(rob, servo, x, uk, t + j * h, h).astype(x.dtype)  # noqa: E731
    x = jax.lax.fori_loop(0, model.substeps, sub, x)
    return x, jnp.concatenate([c[None], past[:-1]], axis=0), c


def _history_rows(model: HybridModel) -> int:
    return max(model.drn.feedback_delays)


@eqx.filter_jit
def _rollout_states(model: HybridModel, u, state, t0):
    """Free run from `state` (zero past torques): the states after each sample (Q, rows, 2) and
    the normalised torques (Q, 2)."""

    def body(carry, inp):
        x, past = carry
        uk, k = inp
        x, past, c = _sample(model, x, past, uk, t0 + k * model.dt)
        return (x, past), (x, c)

    ks = jnp.arange(u.shape[0], dtype=u.dtype)
    init = (state, jnp.zeros((_history_rows(model), 2), u.dtype))
    _, (xs, cs) = jax.lax.scan(body, init, (u, ks))
    return xs, cs


def _rollout(model: HybridModel, u, state, t0):
    xs, cs = _rollout_states(model, u, state, t0)
    return xs[:, 0], xs[:, 1], jnp.asarray(TORQUE_SCALE, u.dtype) * cs


class HybridProblem(SimulationError):
    """Free-run angle error of a `HybridModel` over its DRN weights, and optionally over
    physical parameters of its robot trained together with them.

    x is the flat network weights (`ravel_pytree` order); with `physics`, the coordinates of the
    selected robot parameters (as for `PhysicsProblem`) come first.

    **Attributes:**

    - `model`: the hybrid whose network is trained.
    - `physics`: `None` (the physics stays fixed) or the `PhysicsProblem` of the robot
        parameters trained jointly with the network.
    """

    model: HybridModel
    physics: PhysicsProblem | None = None

    def model_at(self, x) -> HybridModel:
        """The hybrid at x (network weights, and robot parameters with `physics`)."""
        p = 0 if self.physics is None else self.physics.n_params
        drn = ravel_pytree(self.model.drn)[1](x[p:])
        model = eqx.tree_at(lambda m: m.drn, self.model, drn)
        if self.physics is not None:
            model = eqx.tree_at(lambda m: m.robot, model, self.physics.robot_at(x[:p]))
        return model

    def residuals(self, x, data):
        """theta_sim - theta of every record, flattened and concatenated."""
        m = self.model_at(x)
        out = [jnp.ravel(_rollout(m, r.u, r.x0, r.t0)[0] - r.theta) for r in data]
        return jnp.concatenate(out)


def hybrid_x(model: HybridModel, physics: PhysicsProblem | None = None) -> jax.Array:
    """The x of `HybridProblem(model, physics)` at the model's current values."""
    net = ravel_pytree(model.drn)[0]
    if physics is None:
        return net
    leaves = jax.tree_util.tree_leaves(model.robot)
    current = tuple(leaves[i] for i in physics.indices)
    return jnp.concatenate([physics.coordinates(current).astype(net.dtype), net])


def n_weights(model: HybridModel) -> int:
    """Number of trained weights of the hybrid's network."""
    return int(np.size(ravel_pytree(model.drn)[0]))


@dataclasses.dataclass
class HybridFit:
    """Outcome of `fit_hybrid`.

    **Attributes:**

    - `model`: the trained `HybridModel` (best by validation loss when validation was given).
    - `history`: per-epoch lists, "loss", "val_loss" with validation, "mu" for LM.
    - `stop_reason`: why training stopped.
    - `names`: the robot parameters trained with the network (`where=`), one per scalar, or ().
    """

    model: HybridModel
    history: dict
    stop_reason: object
    names: tuple[str, ...] = ()


def fit_hybrid(
    model: HybridModel,
    u,
    theta=None,
    *,
    x0=None,
    t0=0.0,
    optimiser=None,
    stopping=None,
    validation=None,
    where=None,
    transform="log",
    progress=False,
) -> HybridFit:
    """Train the network of a `HybridModel` on measured joint angles, its physics fixed or
    selected physical parameters trained together with it (a joint fit).

    **Arguments:**

    - `model`: the hybrid (e.g. `HybridModel(fit_physics(...).robot, key=..., dt=...)`).
    - `u`, `theta`, `x0`, `t0`: the training records, as for `fit_physics`.
    - `optimiser`: a `jaxdrn.LevenbergMarquardt` (the default) or an optax transformation.
    - `stopping`: a `jaxdrn.Stopping` (default `Stopping()`).
    - `validation`: optional `(u, theta)` or `(u, theta, x0, t0)` for early stopping.
    - `where`: `None` (train the network only) or robot parameters to train jointly with the
        network, as for `fit_physics` (e.g. `lambda r: (r.arm.mT, r.uncertainty.Fc)`); their
        current values in `model.robot` are the start.
    - `transform`: their reparameterisation, as for `fit_physics`.
    - `progress`: as for `jaxdrn.train`.

    **Returns:**

    A `HybridFit`.
    """
    if not isinstance(model, HybridModel):
        raise TypeError(f"`model` must be a jaxdrn.HybridModel; got {type(model).__name__}.")
    dtype = jnp.result_type(model.robot.arm.m1)
    data = prepare_records(model.robot, u, theta, dt=model.dt, x0=x0, t0=t0, dtype=dtype)
    val = validation_records(model.robot, validation, dt=model.dt, dtype=dtype)
    physics = None
    if where is not None:
        physics, _ = physics_problem(model.robot, where, dt=model.dt, servo=model.servo,
                                     substeps=model.substeps, transform=transform)  # fmt: skip
    problem = HybridProblem(model, physics)
    x_best, hist, stop, _, _ = train_starts(
        problem, hybrid_x(model, physics)[None], data, val, optimiser=optimiser,
        stopping=stopping, progress=progress,
    )  # fmt: skip
    names = () if physics is None else physics.names
    return HybridFit(problem.model_at(x_best), hist, stop, names)
