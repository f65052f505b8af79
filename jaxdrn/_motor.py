"""Armature-controlled DC servomotors and gearboxes, eqs. (1)-(5)."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._validate import check_positive

PerJoint = Float[ArrayLike, "2"]


def _per_joint(x):
    # Scalars are broadcast to one value per joint; batched leaves (for vmap) keep leading axes.
    x = jnp.asarray(x) if not hasattr(x, "dtype") else x
    return jnp.broadcast_to(x, (2,)) if jnp.ndim(x) == 0 else x


class MotorParams(eqx.Module):
    """The two joint drives: DC motor, gearbox and amplifier limit, one value per joint.

    Each field is a scalar (same for both joints) or shape (2,). Defaults: a maxon RE 40 (148877,
    48 V winding, 150 W) through an ideal n = 100 gearbox (README, "The plant").

    **Arguments:**

    - `R`: armature resistance [Ohm], eq. (3).
    - `L`: armature inductance [H], eq. (3); only used when the robot models inductance.
    - `K_t`: torque constant [N m/A], eq. (1).
    - `K_b`: back-EMF constant [V s/rad], eq. (3).
    - `J_a`: rotor (plus gearhead input) inertia [kg m^2], eq. (2).
    - `B_m`: motor-side viscous damping [N m s/rad], eq. (2).
    - `n`: gear ratio theta_m / theta (> 1 reduces speed), eq. (5).
    - `u_max`: armature voltage limit of the amplifier [V]; the applied voltage saturates at it.
    """

    R: PerJoint = eqx.field(default=1.16, converter=_per_joint)
    L: PerJoint = eqx.field(default=0.33e-3, converter=_per_joint)
    K_t: PerJoint = eqx.field(default=0.0603, converter=_per_joint)
    K_b: PerJoint = eqx.field(default=0.0603, converter=_per_joint)
    J_a: PerJoint = eqx.field(default=1.34e-5, converter=_per_joint)
    B_m: PerJoint = eqx.field(default=2.0e-6, converter=_per_joint)
    n: PerJoint = eqx.field(default=100.0, converter=_per_joint)
    u_max: PerJoint = eqx.field(default=10.0, converter=_per_joint)

    def __check_init__(self):
        for name in ("R", "K_t", "K_b", "J_a", "n", "u_max"):
            check_positive(name, getattr(self, name))
        for name in ("L", "B_m"):
            check_positive(name, getattr(self, name), allow_zero=True)
        for name in ("R", "L", "K_t", "K_b", "J_a", "B_m", "n", "u_max"):
            shape = np.shape(getattr(self, name))
            if not shape or shape[-1] != 2:
                raise ValueError(
                    f"`{name}` must be a scalar or have shape (2,); got shape {shape}."
                )

    def reflected_inertia(self) -> Float[Array, "2"]:
        """The rotor inertia seen at the joint, n^2 J_a (eq. 8, consistent form)."""
        return self.n**2 * self.J_a

    def reflected_damping(self) -> Float[Array, "2"]:
        """Motor damping seen at the joint, n^2 B_m (eq. 8, consistent form)."""
        return self.n**2 * self.B_m

    def back_emf_damping(self) -> Float[Array, "2"]:
        """Electrical damping of a voltage-driven motor at the joint, n^2 K_t K_b / R (eq. 8)."""
        return self.n**2 * self.K_t * self.K_b / self.R
