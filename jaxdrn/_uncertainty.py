"""The uncertainty torque M_u(theta, dtheta, ddtheta, t) of eq. (8): payload, friction, disturbance.

Every term is an `eqx.Module` called as `term(arm, theta, dtheta, ddtheta, t) -> (2,)` torques at
the joints, entering eq. (6) on the left like `M_d`. Terms add with `+`. A term must be affine in
`ddtheta` (inertial terms are); the simulator separates the `ddtheta` part exactly by a forward-mode
derivative, so eq. (8) stays an explicit ODE.
"""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._arm import ArmParams, lumped_coriolis, lumped_gravity, lumped_mass_matrix
from ._validate import check_finite, check_positive, is_concrete

Vec2 = Float[Array, "2"]


def _arr(x):
    return jnp.asarray(x) if not hasattr(x, "dtype") else x


class Uncertainty(eqx.Module):
    """Base class of M_u terms; subclasses implement `__call__`."""

    def __call__(self, arm: ArmParams, theta: Vec2, dtheta: Vec2, ddtheta: Vec2, t) -> Vec2:
        """M_u at one instant.

        **Arguments:**

        - `arm`: the nominal arm.
        - `theta`, `dtheta`, `ddtheta`: joint angles, velocities, accelerations, shape (2,).
        - `t`: time [s].

        **Returns:**

        Joint torques, shape (2,) [N m].
        """
        raise NotImplementedError

    def __add__(self, other: "Uncertainty") -> "Uncertainty":
        return SumOf((self, other))


def _check_terms(terms) -> None:
    for i, term in enumerate(terms):
        if not isinstance(term, Uncertainty):
            raise TypeError(
                f"`terms[{i}]` must be an Uncertainty term (see jaxdrn.UserTerm); "
                f"got {type(term).__name__}."
            )


class SumOf(Uncertainty):
    """The sum of several M_u terms."""

    terms: tuple[Uncertainty, ...]

    def __check_init__(self):
        _check_terms(self.terms)

    def __call__(self, arm, theta, dtheta, ddtheta, t):
        total = jnp.zeros_like(theta)
        for term in self.terms:
            total = total + term(arm, theta, dtheta, ddtheta, t)
        return total

    def __add__(self, other):
        return SumOf((*self.terms, other))


class PayloadVariation(Uncertainty):
    """A payload that varies smoothly in time on top of the arm's nominal `mT`.

    The extra mass is `delta_mass * (1 - cos(2 pi t / period + phase)) / 2`, between 0 and
    `delta_mass`; its torque is the difference of eq. (6)'s H, C, G with and without it, so the
    paper's "payload variation" enters through M_u exactly as eq. (8) describes.

    **Arguments:**

    - `delta_mass`: the largest extra payload [kg].
    - `period`: the period of the variation [s].
    - `phase`: phase offset [rad].
    """

    delta_mass: Float[ArrayLike, ""] = eqx.field(default=0.5, converter=_arr)
    period: Float[ArrayLike, ""] = eqx.field(default=7.0, converter=_arr)
    phase: Float[ArrayLike, ""] = eqx.field(default=0.0, converter=_arr)

    def __check_init__(self):
        check_positive("delta_mass", self.delta_mass, allow_zero=True)
        check_positive("period", self.period)
        check_finite("phase", self.phase)

    def extra_mass(self, t):
        """The extra payload [kg] at time `t` [s]."""
        return 0.5 * self.delta_mass * (1 - jnp.cos(2 * jnp.pi * t / self.period + self.phase))

    def __call__(self, arm, theta, dtheta, ddtheta, t):
        return _tip_mass_torque(arm, self.extra_mass(t), theta, dtheta, ddtheta)


def _tip_mass_torque(arm: ArmParams, dm, theta, dtheta, ddtheta) -> Vec2:
    """Joint torques of an extra point mass `dm` at the tip: eq. (6)'s H, C, G for it alone."""
    # H, C, G are linear in mT: a payload-only arm (all link terms zero) gives the difference.
    l1, l2 = arm.l1, arm.l2
    # Section 4's a, b, c, d, e for a point mass dm at the tip and massless links.
    a, b, c, d, e = dm * l1**2, dm * l2**2, dm * l2 * l1, dm * l1, dm * l2
    return (
        lumped_mass_matrix(a, b, c, theta) @ ddtheta
        + lumped_coriolis(c, theta, dtheta)
        + lumped_gravity(d, e, arm.g, theta)
    )


class CoulombFriction(Uncertainty):
    """Smooth Coulomb friction `Fc tanh(dtheta / v_eps)` at the joints.

    **Arguments:**

    - `Fc`: Coulomb friction torque per joint [N m], scalar or shape (2,).
    - `v_eps`: velocity scale of the smooth sign [rad/s].
    """

    Fc: Float[ArrayLike, "2"] = eqx.field(default=0.3, converter=_arr)
    v_eps: Float[ArrayLike, ""] = eqx.field(default=0.05, converter=_arr)

    def __check_init__(self):
        check_positive("Fc", self.Fc, allow_zero=True)
        check_positive("v_eps", self.v_eps)  # divides the velocity
        if jnp.ndim(self.Fc) and jnp.shape(self.Fc)[-1] != 2:
            raise ValueError(f"`Fc` must be a scalar or have shape (2,); got {jnp.shape(self.Fc)}.")

    def __call__(self, arm, theta, dtheta, ddtheta, t):
        return self.Fc * jnp.tanh(dtheta / self.v_eps)


class DisturbanceTorque(Uncertainty):
    """An external disturbance torque: a sum of sinusoids per joint (the paper's M_d).

    **Arguments:**

    - `amplitude`: amplitudes [N m], shape (K, 2) or (2,) for one sinusoid per joint.
    - `frequency`: frequencies [Hz], same shape.
    - `phase`: phases [rad], same shape.
    """

    amplitude: Float[ArrayLike, "K 2"] = eqx.field(default=(0.5, 0.2), converter=_arr)
    frequency: Float[ArrayLike, "K 2"] = eqx.field(default=(0.13, 0.21), converter=_arr)
    phase: Float[ArrayLike, "K 2"] = eqx.field(default=(0.0, 1.0), converter=_arr)

    def __check_init__(self):
        shapes = {n: jnp.shape(getattr(self, n)) for n in ("amplitude", "frequency", "phase")}
        if shapes["amplitude"][-1:] != (2,) or len(set(shapes.values())) != 1:
            raise ValueError(
                "`amplitude`, `frequency` and `phase` must have one shape, (K, 2) or (2,); got "
                + ", ".join(f"{n} {s}" for n, s in shapes.items())
                + "."
            )
        for name in shapes:
            check_finite(name, getattr(self, name))

    def __call__(self, arm, theta, dtheta, ddtheta, t):
        w = self.amplitude * jnp.sin(2 * jnp.pi * self.frequency * t + self.phase)
        return jnp.reshape(w, (-1, 2)).sum(axis=0)


class UserTerm(Uncertainty):
    """Wrap a user callable `fn(arm, theta, dtheta, ddtheta, t) -> (2,)` as an M_u term.

    `fn` is static (part of the tree structure), so a `Robot` holding it still passes through
    `jax.jit`; its numerical constants should be closed over, or given in `params` to be traced.

    **Arguments:**

    - `fn`: the callable; called as `fn(arm, theta, dtheta, ddtheta, t)` or, when `params` is not
        `None`, `fn(params, arm, theta, dtheta, ddtheta, t)`.
    - `params`: an optional PyTree of arrays passed to `fn` (differentiable, vmappable).
    """

    fn: Callable = eqx.field(static=True)
    params: object = None

    def __check_init__(self):
        if not callable(self.fn):
            raise TypeError(f"`fn` must be callable; got {type(self.fn).__name__}.")

    def __call__(self, arm, theta, dtheta, ddtheta, t):
        if self.params is None:
            return jnp.asarray(self.fn(arm, theta, dtheta, ddtheta, t))
        return jnp.asarray(self.fn(self.params, arm, theta, dtheta, ddtheta, t))


class PayloadSchedule(Uncertainty):
    """A payload that follows a piecewise-linear schedule in time on top of the arm's nominal `mT`.

    The extra mass is interpolated linearly between the breakpoints `(times[k], masses[k])` and
    held at the first / last value outside them; a repeated time makes a step there (the mass
    jumps from the earlier to the later entry). A slow drift from 0 to 2 kg over a record of
    `T` seconds is `PayloadSchedule((0.0, T), (0.0, 2.0))`; a 1 kg step at 100 s is
    `PayloadSchedule((100.0, 100.0), (0.0, 1.0))`. Its torque enters M_u as for
    `PayloadVariation` (eq. 8).

    **Arguments:**

    - `times`: breakpoints [s], non-decreasing, shape (K,).
    - `masses`: the extra payload at each breakpoint [kg], non-negative, shape (K,).
    """

    times: Float[ArrayLike, " K"] = eqx.field(converter=_arr)
    masses: Float[ArrayLike, " K"] = eqx.field(converter=_arr)

    def __check_init__(self):
        for name in ("times", "masses"):
            value = getattr(self, name)
            if jnp.ndim(value) != 1 or jnp.shape(value)[0] == 0:
                raise ValueError(f"`{name}` must have shape (K,), K >= 1; got {jnp.shape(value)}.")
        if jnp.shape(self.times) != jnp.shape(self.masses):
            raise ValueError(
                f"`times` and `masses` must have one shape; got {jnp.shape(self.times)} and "
                f"{jnp.shape(self.masses)}."
            )
        check_finite("times", self.times)
        check_positive("masses", self.masses, allow_zero=True)
        if is_concrete(self.times) and bool(jnp.any(jnp.diff(self.times) < 0)):
            raise ValueError(f"`times` must be non-decreasing; got {self.times}.")

    def extra_mass(self, t):
        """The extra payload [kg] at time `t` [s]."""
        times, masses = self.times, self.masses
        if times.shape[0] == 1:
            return masses[0] + 0.0 * t
        # side="right": at a repeated time the later segment (after the step) is the one used
        i = jnp.clip(jnp.searchsorted(times, t, side="right"), 1, times.shape[0] - 1)
        t0, t1, m0, m1 = times[i - 1], times[i], masses[i - 1], masses[i]
        span = jnp.where(t1 > t0, t1 - t0, 1.0)
        # a zero-length segment is a step: the later mass from its time on
        frac = jnp.where(t1 > t0, jnp.clip((t - t0) / span, 0.0, 1.0), t >= t1)
        return m0 + frac * (m1 - m0)

    def __call__(self, arm, theta, dtheta, ddtheta, t):
        return _tip_mass_torque(arm, self.extra_mass(t), theta, dtheta, ddtheta)


def default_uncertainty() -> Uncertainty:
    """The default M_u of the experiments: modest payload variation, friction and disturbance.

    **Returns:**

    `PayloadVariation(0.5 kg, 7 s) + CoulombFriction(0.3 N m) + DisturbanceTorque(0.5 / 0.2 N m)`.
    """
    return PayloadVariation() + CoulombFriction() + DisturbanceTorque()
