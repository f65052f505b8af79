"""Placing a member axis (ensemble members, payload variants) on several devices.

jaxdrn shards only one thing: the leading member axis of a PyTree, split evenly over every device
of a `jax.sharding.Mesh` (over all of its axes at once). Everything else is replicated. Members
never interact, so each device computes its own share: `make_dataset` is a `jit` of a `vmap` that
XLA's SPMD partitioner splits along the sharded axis, `fit_ensemble` a `shard_map` per device.

A member count that does not divide evenly is padded with copies of the last real member; the
copies compute exactly what that member computes (so they cannot fail on their own) and are cut
off before anything is returned.
"""

import functools

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec


def member_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis `"members"` over `devices` (default: all of `jax.devices()`).

    **Arguments:**

    - `devices`: a sequence of devices, or None for every device of every process.

    **Returns:**

    A `jax.sharding.Mesh` with `Auto` axis type.
    """
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), ("members",), axis_types=(AxisType.Auto,))


def resolve_mesh(mesh, name: str = "mesh") -> Mesh | None:
    """Check a `mesh=` argument; return the mesh to shard over, or None for the unsharded path.

    `"auto"` is a 1-D mesh over all devices, and None when there is only one. A user's mesh is
    rebuilt with `Auto` axis types over the same devices: jaxdrn only uses which devices it holds,
    and with `Auto` axes the library needs no explicit-sharding annotations inside its `jit`s
    (`jax.make_mesh` gives `Explicit` axes by default).

    **Arguments:**

    - `mesh`: None, `"auto"` or a `jax.sharding.Mesh`.
    - `name`: the argument's name, for the error message.

    **Returns:**

    A `Mesh` with one or more devices, or None.
    """
    if mesh is None:
        return None
    if isinstance(mesh, str):
        if mesh != "auto":
            raise ValueError(f"`{name}` must be None, 'auto' or a jax.sharding.Mesh; got {mesh!r}.")
        return member_mesh() if len(jax.devices()) > 1 else None
    if not isinstance(mesh, Mesh):
        raise TypeError(
            f"`{name}` must be None, 'auto' or a jax.sharding.Mesh; got {type(mesh).__name__}."
        )
    if mesh.devices.size == 1:
        return None
    types = (AxisType.Auto,) * len(mesh.axis_names)
    return Mesh(mesh.devices, mesh.axis_names, axis_types=types)


def member_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over all the mesh's axes, the other axes whole."""
    return NamedSharding(mesh, PartitionSpec(mesh.axis_names))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec())


def padded_size(n: int, mesh: Mesh) -> int:
    """n rounded up to a multiple of the mesh's device count."""
    d = mesh.devices.size
    return -(-n // d) * d


def pad_members(tree, size: int):
    """Pad every leaf's leading axis to `size` with copies of its last entry (host side).

    **Arguments:**

    - `tree`: a PyTree of arrays with a common leading axis.
    - `size`: the wanted length (>= the current one).

    **Returns:**

    The padded PyTree of NumPy arrays.
    """

    def pad(a):
        a = np.asarray(a)
        extra = size - a.shape[0]
        return a if extra == 0 else np.concatenate([a, np.repeat(a[-1:], extra, axis=0)])

    return jax.tree_util.tree_map(pad, tree)


def put(tree, sharding: NamedSharding):
    """Place host (or single-device) arrays on the mesh with `sharding`.

    Built with `jax.make_array_from_callback`, JAX's multi-controller way to make a global array:
    every process holds the same full value and hands each of its devices the slice it owns.

    **Arguments:**

    - `tree`: a PyTree of arrays, the same on every process.
    - `sharding`: where they go.

    **Returns:**

    The PyTree of global `jax.Array`s.
    """

    def one(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])

    return jax.tree_util.tree_map(one, tree)


def shard_members(tree, mesh: Mesh):
    """Pad a PyTree's leading member axis to a multiple of the device count and shard it.

    **Arguments:**

    - `tree`: a PyTree of arrays with a common leading axis.
    - `mesh`: the mesh (see `resolve_mesh`).

    **Returns:**

    The padded, sharded PyTree (its leading axis is `padded_size(n, mesh)`).
    """
    n = jax.tree_util.tree_leaves(tree)[0].shape[0]
    return put(pad_members(tree, padded_size(n, mesh)), member_sharding(mesh))


def place_state(tree, mesh: Mesh):
    """Pad and place a training state in the layout of `constrain_members`: leaves with one
    number per member replicated (the host loop reads them), the others sharded.

    **Arguments:**

    - `tree`: a PyTree of arrays with a common leading member axis.
    - `mesh`: the mesh.

    **Returns:**

    The padded PyTree of global arrays.
    """
    n = jax.tree_util.tree_leaves(tree)[0].shape[0]
    padded = pad_members(tree, padded_size(n, mesh))
    shard, rep = member_sharding(mesh), replicated(mesh)
    return jax.tree_util.tree_map(lambda a: put(a, rep if a.ndim == 1 else shard), padded)


def gather_members(tree, n: int, mesh: Mesh):
    """The first n members of a sharded PyTree, as a full copy on every device.

    A fully replicated array is addressable by every process, so the host can read it (also
    with several processes, where a sharded array is not).

    **Arguments:**

    - `tree`: a PyTree sharded by `shard_members`.
    - `n`: the number of real (unpadded) members.
    - `mesh`: the mesh.

    **Returns:**

    The PyTree cut to n members, replicated.
    """
    return _cut(tree, n, replicated(mesh))


def constrain_members(tree, mesh: Mesh):
    """Inside `jit`: shard a PyTree's leading member axis, but replicate one-number-per-member
    leaves (epoch, done flag, best loss, ...), so that the host loop can read them on every
    process for the price of gathering a few numbers.

    **Arguments:**

    - `tree`: a PyTree of traced arrays with a common leading axis.
    - `mesh`: the mesh.

    **Returns:**

    The PyTree with sharding constraints.
    """
    shard, rep = member_sharding(mesh), replicated(mesh)
    return jax.tree_util.tree_map(
        lambda a: jax.lax.with_sharding_constraint(a, rep if a.ndim == 1 else shard), tree
    )


@functools.partial(jax.jit, static_argnums=(1, 2))
def _cut(tree, n, sharding):
    return jax.tree_util.tree_map(lambda a: jax.lax.with_sharding_constraint(a[:n], sharding), tree)
