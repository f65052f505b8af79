"""Measured records for grey-box identification: arrays, lists of them, or measured-data records."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._physics import Record
from ._validate import check_finite, check_shape


def _is_record_like(obj) -> bool:
    # measured-data records (u, y, dt attributes), without importing their module
    return hasattr(obj, "u") and hasattr(obj, "y") and not isinstance(obj, (np.ndarray, jax.Array))


def _as_list(x, n: int, name: str) -> list:
    if isinstance(x, (list, tuple)):
        if len(x) != n:
            raise ValueError(f"`{name}` gives {len(x)} entries for {n} records.")
        return list(x)
    return [x] * n


def prepare_records(robot, u, theta, *, dt, x0=None, t0=0.0, dtype, name="") -> tuple:
    """Check measured records and bring them to `Record`s of `dtype`.

    **Arguments:**

    - `robot`: the robot (its state size, with or without inductance).
    - `u`, `theta`: commands and measured joint angles, (Q, 2) each, or lists of them for several
        records; or `u` a measured-data record (with `.u`, `.y`, `.dt`) or a list of them and
        `theta` None.
    - `dt`: the sample time [s] (checked against a record's own `dt`).
    - `x0`: None (at rest at theta = 0), one initial state for every record, or one per record.
    - `t0`: the time of each record's first sample [s], a number or one per record.
    - `dtype`: the floating dtype of the problem.
    - `name`: prefix of the argument names in error messages (e.g. "validation").

    **Returns:**

    A tuple of `Record`s.
    """
    pre = f"{name} " if name else ""
    many_rec = isinstance(u, (list, tuple)) and u and all(_is_record_like(r) for r in u)
    if _is_record_like(u) or many_rec:
        recs = list(u) if many_rec else [u]
        if theta is not None:
            raise ValueError(f"`{pre}theta` must be None when `{pre}u` holds measured records.")
        for k, rec in enumerate(recs):
            rec_dt = getattr(rec, "dt", None)
            if rec_dt is not None and not np.isclose(float(rec_dt), float(dt)):
                raise ValueError(f"`{pre}u`: record {k} has dt = {rec_dt}, not dt = {dt}.")
        us, ys = [np.asarray(r.u) for r in recs], [np.asarray(r.y) for r in recs]
    else:
        several = isinstance(u, (list, tuple))
        if several != isinstance(theta, (list, tuple)):
            raise TypeError(f"`{pre}u` and `{pre}theta` must both be arrays or both be lists.")
        us, ys = (list(u), list(theta)) if several else ([u], [theta])
        if len(us) != len(ys) or not us:
            raise ValueError(
                f"`{pre}u` and `{pre}theta` must hold the same number (>= 1) of records."
            )
    n = len(us)
    x0s, t0s = _as_list(x0, n, f"{pre}x0"), _as_list(t0, n, f"{pre}t0")
    rows = 3 if robot.inductance else 2
    out = []
    for k, (uk, yk, xk, tk) in enumerate(zip(us, ys, x0s, t0s, strict=True)):
        tag = f"[{k}]" if n > 1 else ""
        for arg, val in ((f"{pre}u{tag}", uk), (f"{pre}theta{tag}", yk)):
            try:
                arr = np.asarray(val)
            except (TypeError, ValueError):
                raise TypeError(f"`{arg}` must be an array of numbers.") from None
            if arr.dtype.kind not in "fiu":
                raise TypeError(f"`{arg}` must be an array of real numbers; got dtype {arr.dtype}.")
            check_shape(arg, arr, (None, 2))
            check_finite(arg, arr)
        if np.shape(uk)[0] != np.shape(yk)[0] or np.shape(uk)[0] == 0:
            raise ValueError(
                f"`{pre}u{tag}` has {np.shape(uk)[0]} samples and `{pre}theta{tag}` "
                f"{np.shape(yk)[0]}; they must be equal and non-zero."
            )
        if xk is None:
            state = jnp.zeros((rows, 2), dtype)
        else:
            sizes = (4, 6) if robot.inductance else (4,)
            if np.ndim(xk) != 1 or np.shape(xk)[0] not in sizes:
                raise ValueError(
                    f"`{pre}x0{tag}` must have shape ({sizes[0]},); got {np.shape(xk)}."
                )
            check_finite(f"{pre}x0{tag}", xk)
            flat = jnp.concatenate(
                [jnp.asarray(xk, dtype), jnp.zeros(2 * rows - np.size(xk), dtype)]
            )
            state = jnp.reshape(flat, (rows, 2))
        check_finite(f"{pre}t0{tag}", tk)
        out.append(
            Record(jnp.asarray(uk, dtype), jnp.asarray(yk, dtype), state, jnp.asarray(tk, dtype))
        )
    return tuple(out)


def validation_records(robot, validation, *, dt, dtype):
    """`validation` as `(u, theta)`, `(u, theta, x0, t0)` or measured records, as `Record`s."""
    if validation is None:
        return None
    if _is_record_like(validation) or (
        isinstance(validation, list) and all(_is_record_like(v) for v in validation)
    ):
        return prepare_records(robot, validation, None, dt=dt, dtype=dtype, name="validation")
    if not isinstance(validation, tuple) or len(validation) not in (2, 4):
        raise TypeError("`validation` must be (u, theta) or (u, theta, x0, t0).")
    x0, t0 = (validation[2], validation[3]) if len(validation) == 4 else (None, 0.0)
    return prepare_records(robot, validation[0], validation[1], dt=dt, x0=x0, t0=t0,
                           dtype=dtype, name="validation")  # fmt: skip
