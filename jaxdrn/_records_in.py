"""Measured records (`IOData`) where the array API takes `(u, y)`: recognising and checking them.

`fit`, `fit_ensemble` (with or without dataset variants), `loss_and_grad`,
`ensemble_loss_and_grad`, `jacobian` and `evaluate` take either arrays (rolled out from zero
initial conditions, as in jaxdrn 0.1) or records, which start from their own first samples
(`jaxdrn._predict.initial_window`), so that logs need not begin at rest.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from ._data import TIME_JITTER, IOData, as_records
from ._predict import initial_window, window_length


def is_records(data) -> bool:
    """Whether `data` is an `IOData` or a list/tuple holding one (the rest is checked later)."""
    if isinstance(data, IOData):
        return True
    return isinstance(data, (list, tuple)) and any(isinstance(r, IOData) for r in data)


def model_records(model, data, y=None, *, name: str = "u", dt: float | None = None):
    """The records in `data` checked against `model`, or None when `data` holds arrays.

    **Arguments:**

    - `model`: the DRN (or a template member of an ensemble).
    - `data`: an `IOData`, a list of them, or array data.
    - `y`: the targets argument; must be None with records (they hold the outputs).
    - `name`: the argument's name for messages.
    - `dt`: the sample time the records must have (e.g. the training data's), or None.

    **Returns:** a list of `IOData`, or None for array data.
    """
    if not is_records(data):
        return None
    if y is not None:
        raise TypeError(
            f"`{name}` is IOData, which holds the outputs too; do not pass `y` as well."
        )
    records = as_records(data, name)  # same channels and dt across the list
    h = window_length(model)
    for i, r in enumerate(records):
        label = f"`{name}`" if isinstance(data, IOData) else f"`{name}`[{i}]"
        if (r.n_in, r.n_out) != (model.n_in, model.n_out):
            raise ValueError(
                f"{label} has {r.n_in} inputs and {r.n_out} outputs but the model takes "
                f"{model.n_in} and gives {model.n_out}."
            )
        if r.n_samples <= h:
            raise ValueError(
                f"{label} has {r.n_samples} samples; the model's delays need {h} for the "
                f"initial window and at least one more."
            )
    if dt is not None and not math.isclose(records[0].dt, dt, rel_tol=TIME_JITTER):
        raise ValueError(f"`{name}` has dt={records[0].dt:g} but the training data has dt={dt:g}.")
    return records


def record_windows(model, records) -> list[tuple]:
    """Every record split into `(u_init, y_init, u, y)` arrays in the model's dtype.

    **Arguments:**

    - `model`: the DRN (or a template member of an ensemble): its delays give the window.
    - `records`: a list of `IOData` (checked by `model_records`).

    **Returns:** one tuple per record, as `jaxdrn._predict.initial_window` splits it.
    """
    dtype = model.w1.dtype
    return [tuple(jnp.asarray(a, dtype) for a in initial_window(model, r)) for r in records]
