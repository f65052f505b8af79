"""The protocol between a model and the training engine: `AbstractProblem`.

The engine (`jaxdrn._engine.train`, `train_ensemble`) trains a flat parameter vector x of shape
(P,) and never looks inside a model or its data. A model plugs in by subclassing
`AbstractProblem` and saying how to compute its least-squares loss and derivatives:

- `loss(x, data)`: F(x), the sum of (weighted) squared residuals on `data`.
- `gauss_newton(x, data)`: (F, J^T J, J^T r) with J = dr/dx, so that grad F = 2 J^T r; what
  Levenberg-Marquardt needs (for a recurrent model, J is the forward-in-time sensitivity).
- `loss_and_grad(x, data)`: (F, grad F), what first-order optimisers need; by default from
  `gauss_newton`, which a model with a cheaper gradient overrides.

Two optional hooks let Levenberg-Marquardt reuse work between iterations:
`loss_and_outputs(x, data)` gives F together with what the rollout produced (a PyTree, e.g. the
closed-loop outputs), and `gauss_newton_at(x, data, outputs)` takes those outputs of the same x
instead of recomputing them. The engine hands the accepted trial point's outputs to the next
Gauss-Newton pass. The defaults (no outputs, plain `gauss_newton`) change nothing.

An optional hook, `parallel_members()`, says whether an ensemble's first-order epochs may be
split into parts run from host threads (one per CPU core). Two optional hooks serve
checkpoints: `fingerprint()` (JSON-able values that must agree for a checkpoint to be resumed,
e.g. the model configuration) and `checkpoint_model(x)` (a (config, model) pair stored beside
the state, so `load_model` can read the best model of a checkpoint; None stores no model).

`data` and the validation data are PyTrees of arrays of the problem's own making; the engine passes
them through unchanged, adding a leading member axis only for `train_ensemble(variants=True)`.
The problem itself is an `eqx.Module` handed to `jit`: its arrays are traced, its static fields
(e.g. which derivative to use) key the compiled program. `jaxdrn._train.DRNProblem` is the first
implementation.
"""

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractProblem(eqx.Module):
    """A least-squares identification problem over a flat parameter vector x, shape (P,).

    Subclasses implement `loss` and `gauss_newton`; `loss_and_grad`, `fingerprint` and
    `checkpoint_model` have defaults. All methods must be traceable (they run inside `jit`,
    `vmap` and `lax.while_loop`).
    """

    @abc.abstractmethod
    def loss(self, x: Float[Array, " P"], data) -> Float[Array, ""]:
        """F(x) on `data`, the sum of squared residuals.

        **Arguments:**

        - `x`: the flat parameters.
        - `data`: the problem's data PyTree (training or validation).

        **Returns:**

        The scalar F.
        """

    @abc.abstractmethod
    def gauss_newton(self, x: Float[Array, " P"], data):
        """F, J^T J and J^T r at `x`, with r the residuals and J = dr/dx (grad F = 2 J^T r).

        **Arguments:**

        - `x`: the flat parameters.
        - `data`: the training data PyTree.

        **Returns:**

        (F, J^T J of shape (P, P), J^T r of shape (P,)).
        """

    def loss_and_grad(self, x: Float[Array, " P"], data):
        """F and its gradient at `x` (default: 2 J^T r from `gauss_newton`).

        **Arguments:**

        - `x`: the flat parameters.
        - `data`: the training data PyTree.

        **Returns:**

        (F, grad F of shape (P,)).
        """
        f, _, jtr = self.gauss_newton(x, data)
        return f, 2.0 * jnp.asarray(jtr)

    def loss_and_outputs(self, x: Float[Array, " P"], data):
        """F(x) and the outputs its computation produced, for `gauss_newton_at` (default: none).

        The F must be the number `loss` gives (Levenberg-Marquardt compares trial points by it).

        **Arguments:**

        - `x`: the flat parameters.
        - `data`: the training data PyTree.

        **Returns:**

        (the scalar F, a PyTree of arrays; `()` when nothing is reused).
        """
        return self.loss(x, data), ()

    def gauss_newton_at(self, x: Float[Array, " P"], data, outputs):
        """`gauss_newton(x, data)`, given `loss_and_outputs(x, data)`'s outputs at the same `x`.

        **Arguments:**

        - `x`: the flat parameters.
        - `data`: the training data PyTree.
        - `outputs`: the outputs of `loss_and_outputs(x, data)`.

        **Returns:**

        (F, J^T J of shape (P, P), J^T r of shape (P,)), the numbers of `gauss_newton`.
        """
        return self.gauss_newton(x, data)

    def parallel_members(self) -> bool:
        """Whether an ensemble's first-order epochs may run in parts from host threads.

        True only where every operation of `loss_and_grad` under `vmap` is a fused loop or a
        reduction: a part whose program waits on XLA:CPU's intra-op pool (a large dot, a
        Cholesky solve) can deadlock against the other part (see
        `jaxdrn._rtrl_lanes.in_workers`). Default False.

        **Returns:**

        A bool.
        """
        return False

    def native_lanes(self, dtype) -> bool:
        """Whether an ensemble's epochs run the native lane kernel (`jaxdrn._native`: first-order
        gradients, LM's Gauss-Newton terms and trial losses), which keeps its own blocks of
        members in cache: `train_ensemble` then vmaps more members per first-order call.
        Default False.

        **Arguments:**

        - `dtype`: the parameters' dtype.

        **Returns:**

        A bool.
        """
        return False

    def fingerprint(self) -> dict:
        """JSON-able values a checkpoint must match to be resumed (default: the class name).

        **Returns:**

        A dict of JSON-able values.
        """
        return {"problem": type(self).__name__}

    def checkpoint_model(self, x: Float[Array, " P"]):
        """The model of parameters `x` to store in a checkpoint (default: none).

        **Arguments:**

        - `x`: the flat parameters (the best so far).

        **Returns:**

        (config dict as `jaxdrn.load_model` reads it, model PyTree), or None.
        """
        return None


def check_problem(problem) -> None:
    """Raise TypeError unless `problem` is an `AbstractProblem`."""
    if not isinstance(problem, AbstractProblem):
        name = type(problem).__name__
        raise TypeError(f"`problem` must be a jaxdrn.AbstractProblem; got {name}.")
