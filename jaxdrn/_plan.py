"""The engine's settings split for compilation: the static `Plan` and the traced `Hyper` numbers.

`make_plan` reads the option objects (`LevenbergMarquardt`, a `FirstOrderShorthand` or any optax
transformation, and `Stopping`): what changes the compiled program (the optimiser kind and optax
transformation, the history length, whether there is validation data) goes into the hashable
`Plan`; every number goes into `Hyper` as an array, so sweeping it does not recompile. `settings`
is the JSON form stored in checkpoints.
"""

import dataclasses
from typing import Any, NamedTuple

import jax
import numpy as np
import optax

from ._lm import check_lm_settings
from ._options import (
    FirstOrderShorthand,
    LevenbergMarquardt,
    Stopping,
    check_optimiser,
    check_option,
)

HISTORY_START = 2**16


def history_length(epochs: int) -> int:
    """Length of the history buffers: epochs + 1 rounded up to a power of two (>= 16), so that
    runs with different `epochs` mostly share one compiled program. At most `HISTORY_START` to
    begin with: the host loop grows the buffers (doubling) as the epochs actually run, so a huge
    `epochs` with an early stop never allocates its whole history."""
    return max(16, 1 << min(int(epochs), HISTORY_START - 1).bit_length())


@dataclasses.dataclass(frozen=True)
class Plan:
    """The static part of the settings (it keys compilation).

    **Attributes:**

    - `kind`: `"lm"`, `"shorthand"` (optax.adam/sgd with a traced rate) or `"optax"`.
    - `transform`: the optax transformation (`"optax"`), its factory (`"shorthand"`) or None.
    - `length`: the history buffers' length (see `history_length`).
    - `has_val`: whether validation data is given.
    """

    kind: str
    transform: Any
    length: int
    has_val: bool

    def first_order(self, learning_rate) -> optax.GradientTransformation:
        """The optax transformation, with `learning_rate` for the shorthand kind."""
        return self.transform if self.kind == "optax" else self.transform(learning_rate)


class Hyper(NamedTuple):
    """The numeric settings as arrays (traced by the compiled loop; see `Plan`)."""

    learning_rate: jax.Array
    goal: jax.Array
    min_grad: jax.Array
    mu_dec: jax.Array
    mu_inc: jax.Array
    mu_max: jax.Array
    max_fail: jax.Array
    epochs: jax.Array


_DEFAULT_LM = LevenbergMarquardt()  # mu_dec etc. of a first-order plan: unused, but arrays


def make_plan(optimiser, stopping: Stopping, has_val: bool, dtype) -> tuple[Plan, Hyper, Any]:
    """Split the option objects into the static `Plan`, the `Hyper` arrays and the initial mu.

    **Arguments:**

    - `optimiser`: a `LevenbergMarquardt`, a `FirstOrderShorthand` or an optax transformation.
    - `stopping`: the `Stopping` rules.
    - `has_val`: whether validation data is given.
    - `dtype`: the parameters' dtype.

    **Returns:**

    (plan, hyper, mu as an array of `dtype`).
    """
    check_optimiser(optimiser)
    check_option("stopping", stopping, Stopping)
    lm = optimiser if isinstance(optimiser, LevenbergMarquardt) else _DEFAULT_LM
    lr = 1.0
    if isinstance(optimiser, LevenbergMarquardt):
        kind, transform = "lm", None
        check_lm_settings(
            mu=lm.mu, mu_dec=lm.mu_dec, mu_inc=lm.mu_inc, mu_max=lm.mu_max, dtype=dtype
        )
    elif isinstance(optimiser, FirstOrderShorthand):
        kind, lr = "shorthand", optimiser.learning_rate
        transform = optax.adam if optimiser.method == "adam" else optax.sgd
    else:
        kind, transform = "optax", optimiser
    # NumPy scalars: traced by the jitted runner like JAX arrays, but free to create.
    f = lambda v: np.asarray(v, np.dtype(dtype))
    hyper = Hyper(
        f(lr), f(stopping.goal), f(stopping.min_grad), f(lm.mu_dec), f(lm.mu_inc), f(lm.mu_max),
        np.asarray(stopping.max_fail, np.int32), np.asarray(stopping.epochs, np.int32),
    )  # fmt: skip
    return Plan(kind, transform, history_length(stopping.epochs), has_val), hyper, f(lm.mu)


def settings(optimiser, stopping: Stopping, has_val: bool) -> dict:
    """The settings as JSON-able values, stored in checkpoints and compared on resume (an optax
    transformation's own numbers cannot be read back, so only its kind is compared)."""
    if isinstance(optimiser, LevenbergMarquardt):
        opt = {"lm": [float(optimiser.mu_dec), float(optimiser.mu_inc), float(optimiser.mu_max)]}
    elif isinstance(optimiser, FirstOrderShorthand):
        opt = {optimiser.method: float(optimiser.learning_rate)}
    else:
        opt = {"optax": "GradientTransformation"}
    return {
        "optimiser": opt, "epochs": int(stopping.epochs), "goal": float(stopping.goal),
        "min_grad": float(stopping.min_grad), "max_fail": int(stopping.max_fail),
        "has_val": bool(has_val),
    }  # fmt: skip
