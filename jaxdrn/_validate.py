"""Input checks at the public API boundary, shared by every module.

Checks run only on concrete values: under `jit`/`vmap` the arguments are tracers and the checks are
skipped; faults at run time are not raised there but reported in the results (a non-finite loss
stops training with `StopReason.non_finite`, `first_out_of_range` locates a diverged record).
Every message names the argument (TypeError for a wrong type, ValueError for a wrong value), and
non-finite values are located ("u[17, 1] is NaN").
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def is_concrete(x: Any) -> bool:
    """True when no leaf of `x` is a JAX tracer, so its values can be inspected on the host."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _first_bad(name: str, arr: np.ndarray, bad: np.ndarray) -> str:
    index = np.unravel_index(int(np.flatnonzero(bad)[0]), arr.shape) if arr.ndim else ()
    where = f"{name}[{', '.join(str(int(i)) for i in index)}]" if index else name
    value = arr[index] if index else arr
    kind = "NaN" if np.isnan(value) else ("+inf" if value > 0 else "-inf")
    count = int(bad.sum())
    more = f" ({count} non-finite values in all)" if count > 1 else ""
    return f"{where} is {kind}{more}"


def check_finite(name: str, x: Any) -> None:
    """Raise ValueError naming `name` and the first non-finite entry of `x` (skip tracers)."""
    if not is_concrete(x):
        return
    arr = np.asarray(x)
    if arr.dtype.kind not in "fc":
        return
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ValueError(f"{_first_bad(name, arr, bad)}; `{name}` must be finite.")


def first_out_of_range(x: Any, limit: float, *, axis: int = 0) -> int | None:
    """The first index along `axis` where `x` is non-finite or exceeds `limit` in magnitude.

    For long free runs (a DRN rolled out over 1e5 steps, a robot simulated over 1e5 samples): it
    says where a record left the valid range, or `None` when it never did. Host-side (NumPy);
    not for use under `jit`.

    **Arguments:**

    - `x`: an array (for example `Trajectory.theta`, shape (Q, 2), or DRN outputs (Q,)), or a
        PyTree of arrays with the same length along `axis` (for example a whole `Trajectory`).
    - `limit`: the largest valid magnitude, > 0 (`inf` to look for non-finite values only).
    - `axis`: the time axis.

    **Returns:**

    The index (an int), or `None`.
    """
    if not is_concrete(x):
        raise TypeError("`x` must be concrete: first_out_of_range runs on the host, not under jit.")
    limit = float(limit)
    if not limit > 0:
        raise ValueError(f"`limit` must be positive; got {limit!r}.")
    first = None
    for leaf in jax.tree_util.tree_leaves(x):
        arr = np.moveaxis(np.asarray(leaf), axis, 0)
        if arr.ndim == 0 or arr.shape[0] == 0 or arr.dtype.kind not in "fciu":
            continue
        bad = ~(np.abs(arr) <= limit) | ~np.isfinite(arr)  # also NaN, and inf when limit = inf
        rows = np.flatnonzero(bad.reshape(arr.shape[0], -1).any(axis=1))
        if rows.size and (first is None or rows[0] < first):
            first = int(rows[0])
    return first


def check_positive(name: str, x: Any, *, allow_zero: bool = False) -> None:
    """Raise ValueError unless every entry of `x` is finite and > 0 (>= 0 with `allow_zero`)."""
    if not is_concrete(x):
        return
    arr = np.asarray(x)
    if arr.dtype.kind not in "biuf":  # str, None, objects: say so instead of a NumPy ufunc error
        raise TypeError(f"`{name}` must be a real number (or array of them); got {x!r}.")
    check_finite(name, arr)
    bad = arr < 0 if allow_zero else arr <= 0
    if bad.any():
        index = np.unravel_index(int(np.flatnonzero(bad)[0]), arr.shape) if arr.ndim else ()
        where = f"{name}[{', '.join(str(int(i)) for i in index)}]" if index else name
        value = arr[index] if index else arr
        need = "non-negative" if allow_zero else "positive"
        raise ValueError(f"`{name}` must be {need}; got {where} = {float(value)!r}.")


def check_positive_int(name: str, value: Any, *, minimum: int = 1) -> int:
    """Return `value` as an int, or raise naming `name` unless it is an integer >= `minimum`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"`{name}` must be an integer >= {minimum}; got {value!r}.")
    if value < minimum:
        raise ValueError(f"`{name}` must be an integer >= {minimum}; got {value!r}.")
    return int(value)


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    """Raise ValueError naming `name` unless `value` is one of `choices`."""
    if value not in choices:
        options = ", ".join(repr(c) for c in choices)
        raise ValueError(f"`{name}` must be one of {options}; got {value!r}.")
    return value


def check_shape(name: str, x: Any, shape: tuple[int | None, ...]) -> None:
    """Raise ValueError unless `x` has `shape`; `None` entries match any size."""
    actual = tuple(np.shape(x))
    if len(actual) != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, actual, strict=True)
    ):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape)
        want += ",)" if len(shape) == 1 else ")"
        raise ValueError(f"`{name}` must have shape {want}; got shape {actual}.")
