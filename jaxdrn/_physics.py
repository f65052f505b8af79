"""Grey-box identification: the robot's physical parameters as a least-squares problem.

The selected parameters (chosen with a `where` function, as in `eqx.tree_at`) become one flat
vector x in reparameterised coordinates (log or softplus for positive parameters, a scaled value
otherwise). The residuals are the free-run simulation errors of the measured joint angles,
theta_sim(t; x) - theta(t), one record after another. Their exact Jacobian comes from forward-mode
sensitivities: `jax.jacfwd` pushes P tangent directions through the same `lax.scan` rollout that
simulates the robot (RK4 substeps, zero-order hold, servo), so the scan carries the state and its
P sensitivities d(state)/dx, and nothing of length Q is stored besides the residuals and J itself.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._problem import AbstractProblem
from ._robot import Robot
from ._simulate import _simulate

TRANSFORMS = ("log", "softplus", "none")


class Record(NamedTuple):
    """One measured record, prepared for `PhysicsProblem` (all arrays in the problem's dtype).

    **Attributes:**

    - `u`: commands (servo) or armature voltages (open loop), shape (Q, 2).
    - `theta`: measured joint angles [rad], shape (Q, 2).
    - `x0`: initial state, shape (2, 2) rows (theta, dtheta), or (3, 2) with inductance.
    - `t0`: time of the first sample [s], a scalar array.
    """

    u: jax.Array
    theta: jax.Array
    x0: jax.Array
    t0: jax.Array


def _inverse_softplus(p):
    # log(exp(p) - 1), written to stay finite for large p
    return p + jnp.log(-jnp.expm1(-p))


def _forward(kind: str, z, scale):
    if kind == "log":
        return jnp.exp(z)
    if kind == "softplus":
        return scale * jax.nn.softplus(z)
    return scale * z


def _backward(kind: str, p, scale):
    if kind == "log":
        return jnp.log(p)
    if kind == "softplus":
        return _inverse_softplus(p / scale)
    return p / scale


def _derivative(kind: str, z, scale):
    # dp/dz, for the standard errors of the physical values (delta method)
    if kind == "log":
        return jnp.exp(z)
    if kind == "softplus":
        return scale * jax.nn.sigmoid(z)
    return jnp.broadcast_to(scale, jnp.shape(z))


class SimulationError(AbstractProblem):
    """Base of least-squares problems on a simulation error: subclasses give `residuals(x, data)`.

    The loss is F = r^T r, +inf (never NaN) when a simulation is not finite, so that an optimiser
    rejects such a trial point; J = dr/dx comes from forward sensitivities of `residuals`.
    """

    def residuals(self, x, data):
        """The residuals at x, shape (N,)."""
        raise NotImplementedError

    def loss(self, x, data):
        """F(x), the sum of squared residuals (+inf when not finite)."""
        r = self.residuals(x, data)
        f = jnp.sum(r * r)
        return jnp.where(jnp.isfinite(f), f, jnp.inf)

    def gauss_newton(self, x, data):
        """F, J^T J and J^T r, with the exact forward-mode Jacobian J = dr/dx (N, P)."""
        r, jac = _residuals_and_jacobian(self, x, data)
        f = jnp.sum(r * r)
        return jnp.where(jnp.isfinite(f), f, jnp.inf), jac.T @ jac, jac.T @ r

    def loss_and_grad(self, x, data):
        """F and grad F = 2 J^T r, from one forward-sensitivity pass."""
        f, _, jtr = self.gauss_newton(x, data)
        return f, 2.0 * jtr


class PhysicsProblem(SimulationError):
    """Free-run simulation error of the measured joint angles over selected robot parameters.

    Build it with `physics_problem`. The flat vector x holds the selected parameters in
    reparameterised coordinates, in the order `where` returns them, each leaf row-major.

    **Attributes:**

    - `robot`: the robot whose other parameters stay fixed.
    - `servo`: the joint servo (`None`: the inputs are armature voltages).
    - `scales`: one scale per selected leaf (softplus and "none" coordinates are relative to it).
    - `indices`: positions of the selected leaves among the robot's leaves.
    - `shapes`: their shapes.
    - `transforms`: their reparameterisations, "log", "softplus" or "none".
    - `names`: one name per entry of x, e.g. "motors.R[1]".
    - `dt`: sample time [s].
    - `substeps`: RK4 steps per sample.
    """

    robot: Robot
    servo: Any
    scales: tuple
    indices: tuple[int, ...] = eqx.field(static=True)
    shapes: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    transforms: tuple[str, ...] = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    substeps: int = eqx.field(static=True)

    @property
    def n_params(self) -> int:
        """P, the length of x."""
        return len(self.names)

    def params(self, x) -> tuple:
        """The physical values of the selected leaves at x, in `where`'s order."""
        out, start = [], 0
        for shape, kind, scale in zip(self.shapes, self.transforms, self.scales, strict=True):
            size = int(np.prod(shape))
            z = jnp.reshape(x[start : start + size], shape)
            out.append(_forward(kind, z, scale))
            start += size
        return tuple(out)

    def coordinates(self, params) -> jax.Array:
        """The flat x of physical values given in `where`'s structure (inverse of `params`)."""
        params = tuple(params)
        if len(params) != len(self.shapes):
            raise ValueError(f"expected {len(self.shapes)} parameter leaves; got {len(params)}.")
        parts = []
        for i, (p, shape, kind, scale) in enumerate(
            zip(params, self.shapes, self.transforms, self.scales, strict=True)
        ):
            p = jnp.broadcast_to(jnp.asarray(p, scale.dtype), shape)
            if kind != "none" and not bool(jnp.all(p > 0)):
                raise ValueError(
                    f"`{self.names_of(i)}` must be > 0 for its {kind} reparameterisation; got "
                    f"{np.asarray(p)} (use transform='none' for a parameter that may be 0)."
                )
            parts.append(jnp.ravel(_backward(kind, p, scale)))
        return jnp.concatenate(parts)

    def names_of(self, leaf: int) -> str:
        """The name of selected leaf `leaf` (without an element index)."""
        start = sum(int(np.prod(s)) for s in self.shapes[:leaf])
        return self.names[start].split("[")[0]

    def std_scale(self, x) -> jax.Array:
        """dp/dx per entry of x (diagonal of the reparameterisation's Jacobian)."""
        out, start = [], 0
        for shape, kind, scale in zip(self.shapes, self.transforms, self.scales, strict=True):
            size = int(np.prod(shape))
            z = jnp.reshape(x[start : start + size], shape)
            out.append(jnp.ravel(_derivative(kind, z, scale)))
            start += size
        return jnp.concatenate(out)

    def robot_at(self, x) -> Robot:
        """The robot with the selected parameters set to their values at x."""
        leaves, treedef = jax.tree_util.tree_flatten(self.robot)
        for i, p in zip(self.indices, self.params(x), strict=True):
            leaves[i] = p.astype(leaves[i].dtype)
        return jax.tree_util.tree_unflatten(treedef, leaves)

    def simulate(self, x, record: Record) -> jax.Array:
        """Simulated joint angles of one record at x, shape (Q, 2)."""
        robot = self.robot_at(x)
        # the rollout itself: `simulate`'s host-side checks cannot run on traced parameters, and a
        # non-finite trial point must reach the optimiser as F = inf, not as an exception
        traj, _ = _simulate(
            robot, record.u, self.dt, record.x0, self.servo, self.substeps, record.t0
        )
        return traj.theta

    def residuals(self, x, data) -> jax.Array:
        """theta_sim - theta of every record, flattened and concatenated, shape (N,)."""
        return jnp.concatenate([jnp.ravel(self.simulate(x, r) - r.theta) for r in data])


def _residuals_and_jacobian(problem: PhysicsProblem, x, data):
    # jacfwd = vmap of jvp over the P unit tangents: one rollout whose scan carries the state and
    # its P sensitivities (forward sensitivity analysis), giving r and J together.
    fn = lambda z: problem.residuals(z, data)
    jvp = lambda t: jax.jvp(fn, (x,), (t,))
    eye = jnp.eye(x.shape[0], dtype=x.dtype)
    rs, cols = jax.vmap(jvp, out_axes=(None, 1))(eye)
    return rs, cols


def _leaf_names(robot) -> list[str]:
    paths = jax.tree_util.tree_flatten_with_path(robot)[0]
    return [jax.tree_util.keystr(p).lstrip(".") for p, _ in paths]


def select(robot: Robot, where: Callable) -> tuple[tuple[int, ...], bool]:
    """Positions of the leaves that `where` selects among the robot's leaves.

    **Arguments:**

    - `robot`: the `Robot`.
    - `where`: `robot -> leaf` or `robot -> tuple of leaves`, as for `eqx.tree_at`.

    **Returns:**

    `(indices, single)`: the leaf positions in `where`'s order, and whether `where` returned one
    leaf rather than a sequence. Raises ValueError for a selection of nothing (or of something
    that is not in the robot) and TypeError for a selected node that is not a floating array.
    """
    if not callable(where):
        raise TypeError(f"`where` must be a callable robot -> leaves; got {type(where).__name__}.")
    try:
        picked = where(robot)
    except Exception as err:
        raise ValueError(f"`where` could not select from the robot: {err!r}.") from err
    single = not isinstance(picked, (tuple, list))
    picked = (picked,) if single else tuple(picked)
    if not picked:
        raise ValueError("`where` selects nothing; return at least one parameter array.")
    leaves = jax.tree_util.tree_leaves(robot)
    names = _leaf_names(robot)
    indices = []
    for k, node in enumerate(picked):
        if not eqx.is_inexact_array(node):
            raise TypeError(
                f"`where` selected a {type(node).__name__} at position {k}; select floating "
                "array leaves of the robot, e.g. `lambda r: (r.arm.mT, r.motors.R)`."
            )
        hits = [i for i, leaf in enumerate(leaves) if leaf is node]
        if not hits:
            raise ValueError(f"`where`: the array at position {k} is not a leaf of `robot`.")
        if len(hits) > 1:
            shared = ", ".join(names[i] for i in hits)
            raise ValueError(f"`where`: the array at position {k} is shared by {shared}.")
        if hits[0] in indices:
            raise ValueError(f"`where` selects {names[hits[0]]} twice.")
        indices.append(hits[0])
    return tuple(indices), single


def physics_problem(
    robot: Robot,
    where: Callable,
    *,
    dt: float,
    servo=None,
    substeps: int = 10,
    transform: str | tuple[str, ...] = "log",
) -> tuple[PhysicsProblem, bool]:
    """Build the `PhysicsProblem` of the parameters `where` selects in `robot`.

    **Arguments:**

    - `robot`: the `Robot`; its selected values give the scales of the coordinates.
    - `where`: the selection, as for `eqx.tree_at`.
    - `dt`: sample time [s].
    - `servo`: the joint servo (e.g. `PDServo()`), or `None` for armature voltages.
    - `substeps`: RK4 steps per sample.
    - `transform`: "log" (default), "softplus" or "none", or one per selected leaf.

    **Returns:**

    `(problem, single)`, `single` as for `select`.
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"`robot` must be a jaxdrn.Robot; got {type(robot).__name__}.")
    indices, single = select(robot, where)
    leaves = jax.tree_util.tree_leaves(robot)
    names = _leaf_names(robot)
    kinds = (transform,) * len(indices) if isinstance(transform, str) else tuple(transform)
    if len(kinds) != len(indices):
        raise ValueError(
            f"`transform` gives {len(kinds)} entries for {len(indices)} selected parameters."
        )
    for kind in kinds:
        if kind not in TRANSFORMS:
            raise ValueError(f"`transform` entries must be one of {TRANSFORMS}; got {kind!r}.")
    dtype = jnp.result_type(*(leaves[i] for i in indices))
    scales, shapes, flat_names = [], [], []
    for i, kind in zip(indices, kinds, strict=True):
        value = np.asarray(leaves[i], dtype=np.float64)
        if kind != "none" and not np.all(value > 0):
            raise ValueError(
                f"`{names[i]}` = {value} must be > 0 for its {kind} reparameterisation "
                "(start from a positive guess, or use transform='none' for it)."
            )
        scale = np.where(value != 0, np.abs(value), 1.0)
        scales.append(jnp.asarray(scale, dtype))
        shapes.append(value.shape)
        flat_names += [names[i]] if not value.shape else [
            f"{names[i]}[{', '.join(map(str, ix))}]" for ix in np.ndindex(value.shape)
        ]  # fmt: skip
    problem = PhysicsProblem(
        robot=robot,
        servo=servo,
        scales=tuple(scales),
        indices=indices,
        shapes=tuple(shapes),
        transforms=kinds,
        names=tuple(flat_names),
        dt=float(dt),
        substeps=int(substeps),
    )
    return problem, single
