"""The two-link arm of the paper's Section 4: parameters, H, C, G and eq. (6)."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._validate import check_finite, check_positive, check_shape

Scalar = Float[ArrayLike, ""]
Vec2 = Float[Array, "2"]
Mat2 = Float[Array, "2 2"]


def _as_array(x):
    # Python floats become arrays of JAX's default float dtype, so float32 and float64 both work
    # without the library ever touching the global config.
    return jnp.asarray(x) if not hasattr(x, "dtype") else x


class ArmParams(eqx.Module):
    """Physical parameters of the vertical two-link arm (Section 4, Fig. 2).

    Angles are measured from the horizontal (gravity enters as `cos`, as in the paper's G), joint
    2 relative to link 1. The defaults are a CICESE "Pelican"-like arm with no payload (README, "The
    plant").

    **Arguments:**

    - `m1`, `m2`: link masses [kg].
    - `l1`, `l2`: link lengths [m].
    - `a1`, `a2`: distance of link i's centre of mass from joint i [m] (the paper's a_i).
    - `J1`, `J2`: centroidal moments of inertia of the links [kg m^2] (the paper's J_zeta_i).
    - `mT`: payload mass, a point mass at the tip of link 2 [kg].
    - `g`: gravitational acceleration [m/s^2].
    """

    m1: Scalar = eqx.field(default=6.5225, converter=_as_array)
    m2: Scalar = eqx.field(default=2.0458, converter=_as_array)
    l1: Scalar = eqx.field(default=0.26, converter=_as_array)
    l2: Scalar = eqx.field(default=0.26, converter=_as_array)
    a1: Scalar = eqx.field(default=0.0983, converter=_as_array)
    a2: Scalar = eqx.field(default=0.0229, converter=_as_array)
    J1: Scalar = eqx.field(default=0.1213, converter=_as_array)
    J2: Scalar = eqx.field(default=0.0116, converter=_as_array)
    mT: Scalar = eqx.field(default=0.0, converter=_as_array)
    g: Scalar = eqx.field(default=9.81, converter=_as_array)

    def __check_init__(self):
        for name in ("m1", "m2", "l1", "l2", "J1", "J2", "g"):
            check_positive(name, getattr(self, name))
        for name in ("a1", "a2", "mT"):
            check_positive(name, getattr(self, name), allow_zero=True)

    def lumped(self) -> tuple[Scalar, Scalar, Scalar, Scalar, Scalar]:
        """The lumped coefficients of Section 4.

        **Returns:**

        `(a, b, c, d, e)` with `a = m1 a1^2 + (m2 + mT) l1^2 + J1`, `b = m2 a2^2 + mT l2^2 + J2`,
        `c = (m2 a2 + mT l2) l1`, `d = m1 a1 + (m2 + mT) l1`, `e = m2 a2 + mT l2`.
        """
        a = self.m1 * self.a1**2 + (self.m2 + self.mT) * self.l1**2 + self.J1
        b = self.m2 * self.a2**2 + self.mT * self.l2**2 + self.J2
        e = self.m2 * self.a2 + self.mT * self.l2
        c = e * self.l1
        d = self.m1 * self.a1 + (self.m2 + self.mT) * self.l1
        return a, b, c, d, e


def _check_state(arm, **vectors) -> None:
    # Public entry points only (the simulator calls the lumped forms): a wrong shape would
    # otherwise broadcast silently or fail deep inside jnp.stack. Finiteness is skipped for tracers.
    if not isinstance(arm, ArmParams):
        raise TypeError(f"`arm` must be an ArmParams; got {type(arm).__name__}.")
    for name, x in vectors.items():
        check_shape(name, x, (2,))
        check_finite(name, x)


def with_payload(tree, mT):
    """Replace the payload mass of an `ArmParams` or of a `Robot` holding one.

    **Arguments:**

    - `tree`: an `ArmParams`, or any module with an `arm` field (such as `Robot`).
    - `mT`: the new payload mass [kg]; may be a tracer (use under `jax.vmap` for payload variants).

    **Returns:**

    A copy of `tree` with the payload replaced.
    """
    check_positive("mT", mT, allow_zero=True)
    if isinstance(tree, ArmParams):
        return eqx.tree_at(lambda t: t.mT, tree, _as_array(mT))
    if not isinstance(getattr(tree, "arm", None), ArmParams):
        kind = type(tree).__name__
        raise TypeError(f"`tree` must be an ArmParams or hold one as `.arm`; got {kind}.")
    return eqx.tree_at(lambda t: t.arm.mT, tree, _as_array(mT))


def mass_matrix(arm: ArmParams, theta: Vec2) -> Mat2:
    """The inertia matrix H(theta) of Section 4.

    **Arguments:**

    - `arm`: the arm parameters.
    - `theta`: joint angles, shape (2,) [rad].

    **Returns:**

    H, shape (2, 2), symmetric positive definite.
    """
    _check_state(arm, theta=theta)
    a, b, c, _, _ = arm.lumped()
    return lumped_mass_matrix(a, b, c, theta)


def lumped_mass_matrix(a, b, c, theta: Vec2) -> Mat2:
    """H(theta) of Section 4 from the lumped coefficients `a, b, c` (see `ArmParams.lumped`)."""
    c2 = jnp.cos(theta[1])
    h11 = a + b + 2 * c * c2
    h12 = b + c * c2
    b = jnp.broadcast_to(b, h12.shape)
    return jnp.stack([jnp.stack([h11, h12]), jnp.stack([h12, b])])


def coriolis(arm: ArmParams, theta: Vec2, dtheta: Vec2) -> Vec2:
    """The centripetal and Coriolis torques C(theta, dtheta) of Section 4.

    **Arguments:**

    - `arm`: the arm parameters.
    - `theta`, `dtheta`: joint angles [rad] and velocities [rad/s], shape (2,).

    **Returns:**

    C, shape (2,) [N m].
    """
    _check_state(arm, theta=theta, dtheta=dtheta)
    return lumped_coriolis(arm.lumped()[2], theta, dtheta)


def lumped_coriolis(c, theta: Vec2, dtheta: Vec2) -> Vec2:
    """C(theta, dtheta) of Section 4 from the lumped coefficient `c`."""
    s2 = jnp.sin(theta[1])
    c1 = -2 * c * dtheta[0] * dtheta[1] * s2 - c * dtheta[1] ** 2 * s2
    c2 = c * dtheta[0] ** 2 * s2
    return jnp.stack([c1, c2])


def gravity(arm: ArmParams, theta: Vec2) -> Vec2:
    """The gravity torques G(theta) of Section 4.

    **Arguments:**

    - `arm`: the arm parameters.
    - `theta`: joint angles, shape (2,) [rad], from the horizontal.

    **Returns:**

    G, shape (2,) [N m].
    """
    _check_state(arm, theta=theta)
    _, _, _, d, e = arm.lumped()
    return lumped_gravity(d, e, arm.g, theta)


def lumped_gravity(d, e, g, theta: Vec2) -> Vec2:
    """G(theta) of Section 4 from the lumped coefficients `d, e` and gravity `g`."""
    g12 = e * g * jnp.cos(theta[0] + theta[1])
    return jnp.stack([d * g * jnp.cos(theta[0]) + g12, g12])


def forward_dynamics(arm: ArmParams, theta: Vec2, dtheta: Vec2, M: Vec2) -> Vec2:
    """Eq. (6) solved for the joint accelerations, with no friction and no disturbance.

    **Arguments:**

    - `arm`: the arm parameters.
    - `theta`, `dtheta`: joint angles [rad] and velocities [rad/s], shape (2,).
    - `M`: joint torques, shape (2,) [N m].

    **Returns:**

    The joint accelerations, shape (2,) [rad/s^2].
    """
    _check_state(arm, theta=theta, dtheta=dtheta, M=M)
    H = mass_matrix(arm, theta)
    return solve2(H, M - coriolis(arm, theta, dtheta) - gravity(arm, theta))


def solve2(A: Mat2, r: Vec2) -> Vec2:
    """Solve a 2x2 linear system by Cramer's rule.

    A closed form is cheaper than `jnp.linalg.solve` inside `lax.scan` on a CPU and differentiates
    cleanly in both modes.

    **Arguments:**

    - `A`: the matrix, shape (2, 2).
    - `r`: the right-hand side, shape (2,).

    **Returns:**

    `A^{-1} r`, shape (2,).
    """
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    x0 = (A[1, 1] * r[0] - A[0, 1] * r[1]) / det
    x1 = (A[0, 0] * r[1] - A[1, 0] * r[0]) / det
    return jnp.stack([x0, x1])
