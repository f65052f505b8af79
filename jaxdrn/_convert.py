"""Array-likes at the public boundary: one converter, so no input loses information silently.

Users pass NumPy and JAX arrays, but also pandas Series/DataFrames, `array.array`, lists, masked
arrays and complex or wide-range data. `as_array` turns each into a plain real array or refuses it
with an error naming the argument:

- pandas objects become their values (`to_numpy()`); nullable columns with missing values
  become NaN, which the finiteness checks then locate;
- masked arrays with masked entries are refused (the values under a mask would be used as if they
  were data); a masked array without masked entries is unwrapped;
- complex data is refused (the models are real: dropping the imaginary part silently would fit
  something else);
- values that are finite in the input but overflow the dtype they are converted to (`1e300` into
  float32, or into JAX's default float with x64 off) are refused, instead of turning into inf.

JAX arrays and tracers pass through unchanged (their dtype is checked; the value checks need
concrete data and are skipped under `jit`/`vmap`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _where(name: str, arr: np.ndarray, flat_index: int) -> str:
    if arr.ndim == 0:
        return f"`{name}`"
    index = np.unravel_index(flat_index, arr.shape)
    return f"{name}[{', '.join(str(int(i)) for i in index)}]"


def _check_kind(name: str, dtype) -> None:
    if jnp.issubdtype(dtype, jnp.complexfloating):
        raise TypeError(
            f"`{name}` is complex ({dtype}); jaxdrn's models are real and would drop the "
            "imaginary part. Pass its real part (or magnitude) explicitly."
        )
    if not (jnp.issubdtype(dtype, jnp.number) or jnp.issubdtype(dtype, jnp.bool_)):
        raise TypeError(f"`{name}` must be an array of numbers; got dtype {dtype}.")


def _unmask(name: str, x):
    mask = np.ma.getmaskarray(x)
    if mask.any():
        first = _where(name, mask, int(np.flatnonzero(mask)[0]))
        raise ValueError(
            f"`{name}` is a masked array with {int(mask.sum())} masked entries (first: {first}); "
            "the values under the mask would be used as data. Fill them (`x.filled(...)`) or "
            "drop those samples."
        )
    return np.ma.getdata(x)


def check_overflow(name: str, arr: Any, dtype) -> None:
    """Raise ValueError if finite values of `arr` become inf when cast to `dtype`.

    **Arguments:**

    - `name`: the argument's name for the message.
    - `arr`: a concrete array (NumPy or JAX); tracers are skipped.
    - `dtype`: the floating dtype the values will be cast to.

    **Returns:**

    None.
    """
    if isinstance(arr, jax.core.Tracer):
        return
    dtype = jnp.dtype(dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        return
    src = np.dtype(arr.dtype)
    big = float(jnp.finfo(dtype).max)
    if src.kind not in "fiu" or (src.kind == "f" and np.finfo(src).max <= big):
        return  # the target holds every value of the source (checked before any transfer)
    a = np.asarray(arr)
    finite = np.isfinite(a) if a.dtype.kind == "f" else np.ones(a.shape, bool)
    over = finite & (np.abs(a.astype(np.float64)) > big)
    if over.any():
        k = int(np.flatnonzero(over)[0])
        value = a.reshape(-1)[k]
        raise ValueError(
            f"{_where(name, a, k)} = {float(value):.3g} overflows {dtype} (largest "
            f"{big:.3g}), so it would become inf ({int(over.sum())} such values in all); "
            "rescale the data, or use a float64 model with JAX's x64 mode on."
        )


def as_array(name: str, x: Any, *, dtype=None):
    """Convert an array-like public argument to an array, refusing what would lose information.

    **Arguments:**

    - `name`: the argument's name, used in every message.
    - `x`: a NumPy or JAX array, a tracer, a pandas Series/DataFrame, an `array.array`, a
        (nested) list or tuple of numbers, or a NumPy masked array without masked entries.
    - `dtype`: optional floating dtype the caller will cast to: values that would overflow it
        raise. Without it, the check is against the dtype JAX would store the values in.

    **Returns:**

    A JAX array (or the tracer) holding the same real values; floats keep their precision where
    JAX's mode allows it.

    Raises TypeError for non-numeric or complex data (and `None`), ValueError for masked entries
    and overflow.
    """
    if isinstance(x, jax.Array):  # includes tracers
        _check_kind(name, x.dtype)
        if dtype is not None:
            check_overflow(name, x, dtype)
        return x
    if x is None:
        raise TypeError(f"`{name}` must be an array of numbers; got None.")
    if isinstance(x, np.ma.MaskedArray):
        x = _unmask(name, x)
    elif hasattr(x, "to_numpy") and not isinstance(x, np.ndarray):  # pandas, polars, xarray
        x = x.to_numpy()
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError):  # ragged lists
        raise TypeError(f"`{name}` must be an array of numbers; got {type(x).__name__}.") from None
    if arr.dtype == object:  # pandas nullable/object columns, lists holding None or strings
        try:
            arr = arr.astype(np.float64)
        except (TypeError, ValueError):
            raise TypeError(
                f"`{name}` must be an array of numbers; got {type(x).__name__} of objects."
            ) from None
    _check_kind(name, arr.dtype)
    target = dtype if dtype is not None else jax.dtypes.canonicalize_dtype(arr.dtype)
    check_overflow(name, arr, target)
    return jnp.asarray(arr)


def as_experiments(x: Any, *, label: str, dtype=None, name: str = ""):
    """`as_array` for data in jaxdrn's experiments convention: one array-like, or a list/tuple.

    An array-like is one experiment; a list or tuple is several (each converted on its own, named
    e.g. "validation u[2]"), and stays a list. `None` stays `None`.

    **Arguments:**

    - `x`: the data.
    - `label`: the argument's name ("u", "y").
    - `dtype`: as for `as_array` (the model's dtype).
    - `name`: a prefix for the messages (e.g. "validation").

    **Returns:**

    A JAX array, or a list of them.
    """
    if x is None:
        return None
    pre = f"{name} " if name else ""
    if isinstance(x, (list, tuple)):
        return [as_array(f"{pre}{label}[{i}]", a, dtype=dtype) for i, a in enumerate(x)]
    return as_array(f"{pre}{label}", x, dtype=dtype)
