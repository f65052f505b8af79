"""Experiment design for grey-box identification: predicted standard errors, and a sweep input.

The standard errors of `fit_physics` are a property of the experiment: sigma^2 (J^T J)^-1 at the
true parameters depends on the input, the noise level and the record length, not on the fitted
data. `predicted_std` evaluates it for a candidate input before any experiment is run, so that
inputs can be compared (or optimised) on the plant model.

`sweep_command` is the input this comparison picked for the servoed robot's payload, armature
resistance and Coulomb friction: both joints ramp slowly between the ends of the command range
and dwell there. With a proportional servo a joint that moves at a steady speed lags its
reference by R (Fc sign(dtheta) + gravity) / (n K_t kp) plus a viscous part that does not
depend on R; Coulomb friction is therefore seen only while a joint moves (the smooth sign is 0 at
rest), best at a steady speed through every configuration in both directions, while the dwells
at the ends show the gravity offset alone (no friction) and the turns excite the inertia. Short
random steps, by contrast, spend most samples accelerating or settling.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._physics import physics_problem
from ._physics_data import prepare_records
from ._physics_fit import _structure, default_rcond, standard_errors
from ._simulate import check_rk4_step, simulate
from ._validate import check_positive, check_positive_int


def sweep_command(
    n_samples: int,
    *,
    period: int = 400,
    amplitude: float = 10.0,
    overshoot: float = 1.2,
    lag: float = 0.0,
):
    """A slow trapezoidal sweep for both joints: ramps between +-amplitude with dwells at the ends.

    A triangle wave of peak `overshoot * amplitude`, clipped at `amplitude`: each joint ramps at a
    constant rate across the command range and rests at each end for a fraction
    (overshoot - 1) / overshoot of a half period.

    **Arguments:**

    - `n_samples`: the length Q.
    - `period`: samples per cycle (up and back down).
    - `amplitude`: the largest command magnitude [V] (the servo's range is +-10 V).
    - `overshoot`: peak of the triangle before clipping, relative to `amplitude` (>= 1; 1 gives a
        triangle without dwells).
    - `lag`: the second joint's delay, as a fraction of a period.

    **Returns:**

    The commands, shape (Q, 2), starting at +amplitude.
    """
    n = check_positive_int("n_samples", n_samples)
    period = check_positive_int("period", period, minimum=2)
    check_positive("amplitude", amplitude)
    if not (isinstance(overshoot, (int, float)) and np.isfinite(overshoot) and overshoot >= 1):
        raise ValueError(f"`overshoot` must be a number >= 1; got {overshoot!r}.")
    if not (isinstance(lag, (int, float)) and np.isfinite(lag)):
        raise ValueError(f"`lag` must be a finite number (a fraction of a period); got {lag!r}.")
    t = np.arange(n) / period
    phase = np.stack([t, t - lag], axis=1) % 1.0
    tri = 2.0 * np.abs(2.0 * phase - 1.0) - 1.0  # +1 at phase 0, -1 at phase 1/2
    return jnp.asarray(np.clip(overshoot * amplitude * tri, -amplitude, amplitude))


def predicted_std(
    robot,
    u,
    *,
    dt: float,
    where,
    noise: float,
    servo=None,
    x0=None,
    t0=0.0,
    substeps: int = 10,
    transform="log",
    rcond: float | None = None,
):
    """Standard errors that `fit_physics` would report for an experiment, before running it.

    The Gauss-Newton covariance noise^2 (J^T J)^-1 at the parameters in `robot` (the truth of a
    simulation study, or the current estimate), J the sensitivity of the simulated angles to the
    selected parameters for the input `u`: the Cramer-Rao bound for white sensor noise of
    standard deviation `noise`, and what `fit_physics`'s `std` approaches for such data.

    **Arguments:**

    - `robot`: the `Robot` at which the experiment is assessed.
    - `u`: the candidate commands (servo) or voltages, (Q, 2), or a list of records.
    - `dt`, `where`, `servo`, `x0`, `t0`, `substeps`, `transform`, `rcond`: as for `fit_physics`.
    - `noise`: the standard deviation of the angle sensor noise [rad].

    **Returns:**

    The standard errors in `where`'s structure (inf for a parameter the experiment does not
    determine, with a warning).
    """
    check_positive("dt", dt)
    check_positive("noise", noise)
    problem, single = physics_problem(
        robot, where, dt=dt, servo=servo, substeps=substeps, transform=transform
    )
    check_rk4_step(robot, servo, float(dt), problem.substeps)
    us = list(u) if isinstance(u, (list, tuple)) else [u]
    x0s = list(x0) if isinstance(x0, (list, tuple)) else [x0] * len(us)
    t0s = list(t0) if isinstance(t0, (list, tuple)) else [t0] * len(us)
    # the noise-free response is the data: F = 0, and J^T J is what the experiment determines
    thetas = [
        simulate(robot, uk, dt=dt, servo=servo, x0=xk, t0=tk, substeps=substeps).theta
        for uk, xk, tk in zip(us, x0s, t0s, strict=True)
    ]
    dtype = problem.scales[0].dtype
    several = isinstance(u, (list, tuple))
    data = prepare_records(robot, us if several else us[0], thetas if several else thetas[0],
                           dt=dt, x0=x0, t0=t0, dtype=dtype)  # fmt: skip
    leaves = jax.tree_util.tree_leaves(robot)
    x = problem.coordinates(tuple(leaves[i] for i in problem.indices))
    rcond = default_rcond(dtype) if rcond is None else float(rcond)
    _, std, _, _ = standard_errors(problem, x, data, rcond=rcond, sigma=float(noise))
    return _structure(problem, std, single)
