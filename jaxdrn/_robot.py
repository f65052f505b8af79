"""The robot: arm + geared DC drives + M_u, and the consistent voltage equation (eq. 8)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._arm import ArmParams, coriolis, gravity, mass_matrix, solve2
from ._motor import MotorParams, _per_joint
from ._uncertainty import (
    DisturbanceTorque,
    PayloadVariation,
    SumOf,
    Uncertainty,
    default_uncertainty,
)
from ._validate import check_finite, check_positive, check_shape

Vec2 = Float[Array, "2"]


class Robot(eqx.Module):
    """The two-link robot driven by DC servomotors through gears, eqs. (1)-(6) and (8).

    **Arguments:**

    - `arm`: the link parameters (`ArmParams`).
    - `motors`: the drives (`MotorParams`).
    - `B_d`: joint-side viscous friction [N m s/rad], scalar or shape (2,), eq. (6).
    - `uncertainty`: the M_u term of eq. (8) (an `Uncertainty`), or `None` for none.
    - `inductance`: model the armature inductance of eq. (3) (the current becomes a state);
        `False` (default) uses eq. (4), L = 0.
    """

    arm: ArmParams = eqx.field(default_factory=ArmParams)
    motors: MotorParams = eqx.field(default_factory=MotorParams)
    B_d: Float[ArrayLike, "2"] = eqx.field(default=0.1, converter=_per_joint)
    uncertainty: Uncertainty | None = None
    inductance: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        if not isinstance(self.arm, ArmParams):
            raise TypeError(f"`arm` must be an ArmParams; got {type(self.arm).__name__}.")
        if not isinstance(self.motors, MotorParams):
            raise TypeError(f"`motors` must be a MotorParams; got {type(self.motors).__name__}.")
        if self.uncertainty is not None and not isinstance(self.uncertainty, Uncertainty):
            raise TypeError(
                "`uncertainty` must be an Uncertainty term (see jaxdrn.UserTerm) or None."
            )
        check_positive("B_d", self.B_d, allow_zero=True)
        if np.shape(self.B_d)[-1:] != (2,):  # leading axes allowed, as in MotorParams
            shape = np.shape(self.B_d)
            raise ValueError(f"`B_d` must be a scalar or have shape (2,); got shape {shape}.")
        if self.inductance:
            # The exponential current update divides by L (see _simulate.py).
            check_positive("L", self.motors.L)


def default_robot(*, mT: float = 0.0, uncertainty: bool = True, inductance: bool = False) -> Robot:
    """The documented default robot (README, "The plant").

    **Arguments:**

    - `mT`: nominal payload at the tip [kg].
    - `uncertainty`: include the default M_u (time-varying payload, Coulomb friction, disturbance).
    - `inductance`: model the armature inductance (eq. 3) instead of L = 0 (eq. 4).

    **Returns:**

    A `Robot`: Pelican-like arm, maxon RE 40 drives with n = 100, B_d = 0.1 N m s/rad.
    """
    return Robot(
        arm=ArmParams(mT=mT),
        motors=MotorParams(),
        B_d=0.1,
        uncertainty=default_uncertainty() if uncertainty else None,
        inductance=inductance,
    )


def _check_robot(robot) -> None:
    if not isinstance(robot, Robot):
        raise TypeError(f"`robot` must be a jaxdrn.Robot; got {type(robot).__name__}.")


def _check_m_u(m_u):
    # a UserTerm returning the wrong shape would otherwise fail as a broadcasting error in the scan
    if jnp.shape(m_u) != (2,):
        raise ValueError(f"`uncertainty` must return torques of shape (2,); got {jnp.shape(m_u)}.")
    return m_u


def _uncertainty_split(robot: Robot, theta, dtheta, t):
    # M_u is affine in ddtheta: M_u = dH ddtheta + f0. Forward mode gives dH exactly, so the
    # implicit eq. (8) becomes an explicit 2x2 solve (no fixed-point iteration).
    if robot.uncertainty is None:
        zero = jnp.zeros_like(dtheta)
        return jnp.zeros((2, 2), dtype=zero.dtype), zero
    fn = lambda dd: robot.uncertainty(robot.arm, theta, dtheta, dd, t)
    zero = jnp.zeros_like(dtheta)
    f0 = _check_m_u(fn(zero))
    dH = jax.jacfwd(fn)(zero)
    return dH, f0


def joint_acceleration(robot: Robot, theta: Vec2, dtheta: Vec2, current: Vec2, t) -> Vec2:
    """Joint accelerations for given armature currents, from eqs. (1), (2), (5), (6) and M_u.

    **Arguments:**

    - `robot`: the robot.
    - `theta`, `dtheta`: joint angles [rad] and velocities [rad/s], shape (2,).
    - `current`: armature currents [A], shape (2,).
    - `t`: time [s] (for M_u).

    **Returns:**

    Ddtheta, shape (2,) [rad/s^2].
    """
    _check_robot(robot)
    for name, x in (("theta", theta), ("dtheta", dtheta), ("current", current)):
        check_shape(name, x, (2,))
        check_finite(name, x)
    mo = robot.motors
    # eqs. (1), (2), (5): the joint torque is M = n K_t i - n^2 (J_a ddtheta + B_m dtheta), because
    # theta_m = n theta and an ideal gearbox gives the load torque at the motor M_L = M / n.
    dH, f0 = _uncertainty_split(robot, theta, dtheta, t)
    H = mass_matrix(robot.arm, theta) + jnp.diag(mo.reflected_inertia()) + dH
    rhs = (
        mo.n * mo.K_t * current
        - (mo.reflected_damping() + robot.B_d) * dtheta
        - coriolis(robot.arm, theta, dtheta)
        - gravity(robot.arm, theta)
        - f0
    )
    return solve2(H, rhs)


def quasi_static_current(robot: Robot, dtheta: Vec2, voltage: Vec2) -> Vec2:
    """Armature current of eq. (4) (L = 0): `i = (u - K_b n dtheta) / R`.

    **Arguments:**

    - `robot`: the robot.
    - `dtheta`: joint velocities [rad/s], shape (2,); the motor speed is n dtheta by eq. (5).
    - `voltage`: armature voltages [V], shape (2,).

    **Returns:**

    Currents [A], shape (2,).
    """
    mo = robot.motors
    return (voltage - mo.K_b * mo.n * dtheta) / mo.R


def inverse_dynamics(robot: Robot, theta: Vec2, dtheta: Vec2, ddtheta: Vec2, t=0.0) -> Vec2:
    """The armature voltages of eq. (8), in its dimensionally consistent form (L = 0, eq. 4).

    `u = R/(n K_t) {[H + n^2 J_a] ddtheta + (n^2 B_m + B_d + n^2 K_t K_b/R) dtheta + C + G + M_u}`.
    The result is the voltage *demanded*; the amplifier limit `motors.u_max` is not applied. For a
    trajectory, `jax.vmap` over time samples.

    **Arguments:**

    - `robot`: the robot.
    - `theta`, `dtheta`, `ddtheta`: joint angles, velocities, accelerations, shape (2,).
    - `t`: time [s] (for M_u).

    **Returns:**

    Armature voltages u, shape (2,) [V].
    """
    _check_robot(robot)
    for name, x in (("theta", theta), ("dtheta", dtheta), ("ddtheta", ddtheta)):
        check_shape(name, x, (2,))
        check_finite(name, x)
    check_finite("t", t)
    mo, arm = robot.motors, robot.arm
    theta, dtheta, ddtheta = jnp.asarray(theta), jnp.asarray(dtheta), jnp.asarray(ddtheta)
    m_u = (
        jnp.zeros_like(dtheta)
        if robot.uncertainty is None
        else _check_m_u(robot.uncertainty(arm, theta, dtheta, ddtheta, t))
    )
    # eq. (8), consistent form: R n / K_t -> R / (n K_t), J_a -> n^2 J_a, B_m -> n^2 B_m,
    # K_b -> n^2 K_t K_b / R (the back-EMF term of eq. 4 moved inside the braces).
    braces = (
        (mass_matrix(arm, theta) + jnp.diag(mo.reflected_inertia())) @ ddtheta
        + (mo.reflected_damping() + robot.B_d + mo.back_emf_damping()) * dtheta
        + coriolis(arm, theta, dtheta)
        + gravity(arm, theta)
        + m_u
    )
    return mo.R / (mo.n * mo.K_t) * braces


def _deterministic_terms(term):
    # PayloadVariation -> None (its mass goes to mT), DisturbanceTorque -> None, others kept.
    if isinstance(term, SumOf):
        kept = [t for t in (_deterministic_terms(t) for t in term.terms) if t is not None]
        return None if not kept else kept[0] if len(kept) == 1 else SumOf(tuple(kept))
    if isinstance(term, (PayloadVariation, DisturbanceTorque)):
        return None
    return term


def _mean_extra_mass(term) -> float:
    if isinstance(term, SumOf):
        return sum(_mean_extra_mass(t) for t in term.terms)
    if isinstance(term, PayloadVariation):
        # the time average of delta_mass (1 - cos(...)) / 2 over whole periods
        return 0.5 * term.delta_mass
    return 0.0


def deterministic_part(robot: Robot) -> Robot:
    """The part of a robot's M_u that a model driven by the command alone can know.

    The time-varying payload (`PayloadVariation`) is replaced by its time average added to the
    nominal payload `mT`, the disturbance torque (`DisturbanceTorque`) is removed, and every other
    term (friction, user terms) is kept. The free-run FIT of this robot against the full plant on
    a record is the *reference FIT*: the practical limit of any model driven by the command alone,
    since the payload variation and the disturbance follow time, not the input.

    **Arguments:**

    - `robot`: a `Robot` (its `uncertainty` may be `None`).

    **Returns:**

    A `Robot` with the same arm, motors and friction, `mT` raised by the mean extra payload, and
    only the time-independent M_u terms.
    """
    _check_robot(robot)
    if robot.uncertainty is None:
        return robot
    extra = _mean_extra_mass(robot.uncertainty)
    arm = eqx.tree_at(lambda a: a.mT, robot.arm, robot.arm.mT + extra)
    kept = _deterministic_terms(robot.uncertainty)
    out = eqx.tree_at(lambda r: r.arm, robot, arm)
    return eqx.tree_at(lambda r: r.uncertainty, out, kept, is_leaf=lambda x: x is None)
