"""Training data in the network's normalised units, and the performance index F of eq. (12).

A `SeqData` holds one sequence (or, with a leading axis, several padded to a common length): the
delayed-input regressors, the initial output history, the normalised targets and per-sample
weights. The weights carry the output scaling (F is measured in physical units:
e = scale * (y_n - c_n)) and the padding mask (padded samples weigh 0; padding at the end never
changes earlier outputs of a causal rollout).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._drn import DRN, as_history, as_signal
from ._validate import check_finite, is_concrete


class SeqData(NamedTuple):
    """One sequence prepared for a given DRN configuration (all fields in the network's dtype)."""

    z_in: Float[Array, "Q di"]
    c0: Float[Array, "h n_out"]
    yn: Float[Array, "Q n_out"]
    w: Float[Array, "Q n_out"]


def _signals(model: DRN, u, y, name: str, prefix: str = ""):
    """(Q, n_in) inputs and (Q, n_out) targets of equal length, with named errors otherwise."""
    pre = f"{prefix} " if prefix else ""  # e.g. "validation `u` has ..."
    u_arr = as_signal(f"{pre}u{name}", u, model.n_in)
    y_arr = as_signal(f"{pre}y{name}", y, model.n_out)
    if u_arr.shape[0] != y_arr.shape[0]:
        raise ValueError(
            f"{pre}`u{name}` has {u_arr.shape[0]} samples but {pre}`y{name}` has "
            f"{y_arr.shape[0]}; they must have the same length."
        )
    return u_arr, y_arr


def prepare(
    model: DRN, u, y, *, u_init=None, y_init=None, name: str = "", prefix: str = ""
) -> SeqData:
    """Validate one input/target pair and bring it to the network's normalised units.

    **Arguments:**

    - `model`: the DRN whose configuration (delays, scaling, dtype) the data is prepared for.
    - `u`, `y`: inputs (Q,)/(Q, n_in) and targets (Q,)/(Q, n_out).
    - `u_init`, `y_init`: initial histories as in `DRN.__call__` (default zeros).
    - `name`: suffix for error messages (e.g. "[2]" for the third experiment).
    - `prefix`: prefix for error messages (e.g. "validation").

    **Returns:**

    A `SeqData`.
    """
    u_arr, y_arr = _signals(model, u, y, name, prefix)
    dtype = model.w1.dtype
    z_in = model.input_regressors(u_arr, u_init)
    c0 = model.initial_outputs(y_init, dtype)
    yn = model.normalise_output(y_arr.astype(dtype))
    sc = 1.0 if model.output_scaling is None else jnp.asarray(model.output_scaling[1], dtype)
    w = jnp.ones_like(yn) * jnp.asarray(sc, dtype) ** 2
    return SeqData(z_in, c0, yn, w)


def stack(seqs: list[SeqData]) -> SeqData:
    """Pad sequences at the end (weight 0) to a common length and stack them on a leading axis.

    **Arguments:**

    - `seqs`: prepared sequences of one configuration.

    **Returns:**

    A `SeqData` whose fields have a leading experiment axis.
    """
    q = max(s.z_in.shape[0] for s in seqs)

    def pad(a):
        return jnp.pad(a, [(0, q - a.shape[0])] + [(0, 0)] * (a.ndim - 1))

    return SeqData(
        jnp.stack([pad(s.z_in) for s in seqs]),
        jnp.stack([s.c0 for s in seqs]),
        jnp.stack([pad(s.yn) for s in seqs]),
        jnp.stack([pad(s.w) for s in seqs]),
    )


def sse(model: DRN, data: SeqData) -> Float[Array, ""]:
    """F of eq. (12) for a closed-loop rollout: sum of weighted squared errors over one sequence.

    **Arguments:**

    - `model`: the DRN.
    - `data`: one prepared sequence (no leading axis).

    **Returns:**

    The scalar F.
    """
    return sse_and_outputs(model, data)[0]


def sse_and_outputs(model: DRN, data: SeqData):
    """`sse` together with the closed-loop outputs it compared, (Q, n_out) in normalised units
    (Levenberg-Marquardt hands them to the next Gauss-Newton pass instead of rolling out again).
    """
    c = model.rollout(data.z_in, data.c0)
    return jnp.sum(data.w * (data.yn - c) ** 2), c


def _experiments(u, y, u_init, y_init, name: str):
    """Check the one-or-several-experiments convention of `as_dataset` and list the pairs.

    **Returns:**

    A list of (u, y, u_init, y_init, suffix) with suffix e.g. "[2]" (or "").
    """
    pre = f"{name} " if name else ""
    if isinstance(u, (list, tuple)) != isinstance(y, (list, tuple)):
        raise TypeError(
            f"{pre}`u` and `y` must both be arrays (one experiment) or both lists/tuples of arrays "
            f"(several experiments); got {type(u).__name__} and {type(y).__name__}."
        )
    if isinstance(u, (list, tuple)):
        if len(u) == 0:
            raise ValueError(f"{pre}`u` is an empty list; give at least one experiment.")
        if len(u) != len(y):
            raise ValueError(f"{pre}`u` has {len(u)} experiments but `y` has {len(y)}.")
        if u_init is not None or y_init is not None:
            raise ValueError("`u_init`/`y_init` are supported for a single experiment only.")
        return [(a, b, None, None, f"[{i}]") for i, (a, b) in enumerate(zip(u, y, strict=True))]
    return [(u, y, u_init, y_init, "")]


def as_dataset(model: DRN, u, y, *, u_init=None, y_init=None, name: str = "") -> SeqData:
    """Prepare one sequence or several and stack them on a leading experiment axis.

    The convention used throughout jaxdrn: an array `u` is one experiment; a list or tuple of
    arrays is several experiments (e.g. payload variants), then `y` must be a list/tuple of the
    same length and each pair (u[i], y[i]) is rolled out from its own initial conditions.
    Lengths may differ.

    **Arguments:**

    - `model`: the DRN.
    - `u`, `y`: one array each, or equally long lists/tuples of arrays.
    - `u_init`, `y_init`: initial histories (one experiment only; default zeros).
    - `name`: prefix for error messages (e.g. "validation" gives "validation u[0]").

    **Returns:**

    A `SeqData` with a leading experiment axis.
    """
    pairs = _experiments(u, y, u_init, y_init, name)
    kw = dict(prefix=name)
    seqs = [prepare(model, a, b, u_init=ui, y_init=yi, name=n, **kw) for a, b, ui, yi, n in pairs]
    return stack(seqs)


class RawSeq(NamedTuple):
    """One sequence as given (physical units), with the short initial histories normalised.

    What the RTRL scan streams when it does the delaying and scaling itself, one step at a time:
    nothing of length Q is built from the data (`jaxdrn._rtrl.rtrl_scan`).
    """

    u: Float[Array, "Q n_in"]
    y: Float[Array, "Q n_out"]
    p0: Float[Array, "hi n_in"]
    c0: Float[Array, "h n_out"]


def raw_sequences(model: DRN, u, y, *, u_init=None, y_init=None) -> list[RawSeq]:
    """Validate one experiment or several (the convention of `as_dataset`) without preparing them.

    **Arguments:**

    - `model`: the DRN.
    - `u`, `y`: one array each, or equally long lists/tuples of arrays.
    - `u_init`, `y_init`: initial histories (one experiment only; default zeros).

    **Returns:**

    A list of `RawSeq`, one per experiment (no padding: each keeps its own length).
    """
    out = []
    for a, b, ui, yi, name in _experiments(u, y, u_init, y_init, ""):
        u_arr, y_arr = _signals(model, a, b, name)
        dtype = model.w1.dtype
        hist = model.max_input_delay
        if ui is None:
            p0 = jnp.zeros((hist, model.n_in), dtype)
        else:
            p0 = model.normalise_input(as_history("u_init", ui, hist, model.n_in).astype(dtype))
        out.append(RawSeq(u_arr, y_arr, p0, model.initial_outputs(yi, dtype)))
    return out


def check_data(u, y=None, *, name: str = "") -> None:
    """Eagerly locate non-finite values in one sequence or a list of them (skipped for tracers).

    Called at the public API boundary, before anything is jitted, so that a NaN in measured data is
    reported as e.g. "u[17, 0] is NaN" rather than surfacing as a NaN loss.

    **Arguments:**

    - `u`, `y`: arrays or lists/tuples of arrays (`y` may be None).
    - `name`: prefix for the messages (e.g. "validation").

    **Returns:**

    None; raises ValueError naming the first non-finite entry.
    """
    pre = f"{name} " if name else ""
    for label, x in (("u", u), ("y", y)):
        if x is None:
            continue
        if isinstance(x, (list, tuple)):
            for i, a in enumerate(x):
                check_finite(f"{pre}{label}[{i}]", a)
        elif is_concrete(x):  # NumPy view: no device round trip for the check
            a = np.asarray(x)
            check_finite(f"{pre}{label}", a[:, None] if a.ndim == 1 else a)


def check_drn(model, *, batched: bool = False, name: str = "model") -> None:
    """Raise TypeError unless `model` is a single DRN (or, with `batched`, DRNs stacked on a
    leading member axis as `init_ensemble` makes them); the one place jaxdrn checks this.

    **Arguments:**

    - `model`: the value to check.
    - `batched`: whether a leading member axis is wanted.
    - `name`: the argument's name, for the message.

    **Returns:**

    None.
    """
    want = 3 if batched else 2
    if isinstance(model, DRN) and model.w1.ndim == want:
        return
    if batched:
        raise TypeError(f"`{name}` must be a DRN with a leading member axis (see init_ensemble).")
    what = "a batched DRN" if isinstance(model, DRN) else type(model).__name__
    hint = " (use the ensemble functions for several networks)" if isinstance(model, DRN) else ""
    raise TypeError(f"`{name}` must be a single jaxdrn.DRN; got {what}{hint}.")
