"""`fit_physics`: Levenberg-Marquardt on a `PhysicsProblem`, standard errors, identifiability."""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._engine import train
from ._members import train_ensemble
from ._options import LevenbergMarquardt, Stopping
from ._physics import PhysicsProblem, physics_problem
from ._physics_data import prepare_records, validation_records
from ._simulate import check_rk4_step
from ._validate import check_positive


def identifiability(jtj, names, rcond: float) -> tuple[np.ndarray, list[str]]:
    """Find the directions of x that the data do not determine.

    J^T J is first scaled to unit diagonal (so units and parameter sizes do not matter); an
    eigenvalue below `rcond` times the largest marks an undetermined combination of parameters.

    **Arguments:**

    - `jtj`: J^T J, shape (P, P).
    - `names`: the P parameter names.
    - `rcond`: the relative eigenvalue threshold.

    **Returns:**

    `(bad, notes)`: a boolean mask of the parameters involved in an undetermined direction, and
    one human-readable note per such direction.
    """
    jtj = np.asarray(jtj, dtype=np.float64)
    p = jtj.shape[0]
    d = np.sqrt(np.clip(np.diag(jtj), 0.0, None))
    bad = np.zeros(p, bool)
    notes = []
    if not np.all(np.isfinite(jtj)):
        return np.ones(p, bool), ["J^T J is not finite (the simulation at this point is not)"]
    dead = d <= 1e-300 + 1e-12 * (d.max() if p else 0.0)
    for i in np.flatnonzero(dead):
        bad[i] = True
        notes.append(f"{names[i]} has no effect on the simulated angles")
    live = np.flatnonzero(~dead)
    if live.size:
        c = jtj[np.ix_(live, live)] / np.outer(d[live], d[live])
        w, v = np.linalg.eigh(c)
        for j in np.flatnonzero(w < rcond * w[-1]):
            vec = v[:, j] / np.max(np.abs(v[:, j]))
            involved = np.flatnonzero(np.abs(vec) > 0.1)
            bad[live[involved]] = True
            combo = " ".join(f"{vec[i]:+.2f} {names[live[i]]}" for i in involved)
            notes.append(f"the combination {combo} is undetermined "
                         f"(eigenvalue {w[j] / w[-1]:.1e} of the scaled J^T J)")  # fmt: skip
    return bad, notes


def default_rcond(dtype) -> float:
    """Relative eigenvalue threshold of `identifiability` for a dtype (eps ** 0.6)."""
    return float(np.finfo(np.dtype(dtype)).eps ** 0.6)


@dataclasses.dataclass
class PhysicsFit:
    """Outcome of `fit_physics`.

    **Attributes:**

    - `robot`: the robot with the fitted values.
    - `params`: the fitted values, in the structure `where` returns.
    - `std`: their standard errors from the Gauss-Newton covariance, same structure.
    - `names`: one name per fitted scalar, e.g. "motors.R[1]".
    - `covariance`: covariance of the fitted scalars (physical units), shape (P, P).
    - `sigma`: the estimated noise standard deviation of the angles [rad], sqrt(F / (N - P)).
    - `loss`: F at the fitted values (training records).
    - `history`: per-epoch lists: "loss", and "val_loss" with validation, "mu" for LM.
    - `stop_reason`: why training stopped.
    - `start`: index of the chosen starting guess; `start_losses` the criterion of each start
        (validation loss with validation, else training loss).
    - `problem`, `x`: the `PhysicsProblem` and the fitted flat coordinates.
    """

    robot: Any
    params: Any
    std: Any
    names: tuple[str, ...]
    covariance: np.ndarray
    sigma: float
    loss: float
    history: dict
    stop_reason: Any
    start: int
    start_losses: list
    problem: PhysicsProblem
    x: jax.Array


_gauss_newton = eqx.filter_jit(lambda problem, x, data: problem.gauss_newton(x, data))


def standard_errors(problem: PhysicsProblem, x, data, *, rcond: float, sigma=None):
    """Gauss-Newton covariance of the physical values at x, and the noise estimate.

    Cov(x) = sigma^2 (J^T J)^-1 with sigma^2 = F / (N - P) (or the given `sigma`, for a
    predicted covariance); the physical values p(x) get
    diag(dp/dx) Cov(x) diag(dp/dx) (delta method). Undetermined directions (see
    `identifiability`) give a warning and infinite standard errors for the parameters involved.

    **Returns:**

    `(covariance (P, P), std (P,), sigma, F)` as NumPy arrays / floats, F the loss at x.
    """
    f, jtj, _ = _gauss_newton(problem, x, data)
    n = sum(int(np.size(r.theta)) for r in data)
    p = problem.n_params
    sigma2 = float(f) / max(n - p, 1) if sigma is None else float(sigma) ** 2
    bad, notes = identifiability(jtj, problem.names, rcond)
    jtj = np.asarray(jtj, np.float64)
    d = np.sqrt(np.clip(np.diag(jtj), 1e-300, None))
    good = ~bad
    cov_x = np.full((p, p), np.nan)
    if good.any():
        c = jtj[np.ix_(good, good)] / np.outer(d[good], d[good])
        cov_x[np.ix_(good, good)] = np.linalg.inv(c) / np.outer(d[good], d[good]) * sigma2
    if notes:
        warnings.warn(
            "fit_physics: not identifiable at the fitted point: " + "; ".join(notes)
            + ". Their standard errors are inf.", RuntimeWarning, stacklevel=3,
        )  # fmt: skip
    scale = np.asarray(problem.std_scale(x), np.float64)
    cov = cov_x * np.outer(scale, scale)
    std = np.where(bad, np.inf, np.sqrt(np.abs(np.diag(cov))))
    cov[bad, :] = np.inf
    cov[:, bad] = np.inf
    return cov, std, float(np.sqrt(sigma2)), float(f)


def _structure(problem: PhysicsProblem, flat, single: bool):
    out, start = [], 0
    for shape in problem.shapes:
        size = int(np.prod(shape))
        out.append(np.reshape(np.asarray(flat[start : start + size]), shape))
        start += size
    return out[0] if single else tuple(out)


def train_starts(problem, x_starts, data, val, *, optimiser, stopping, progress=False):
    """Train one or several starting points with the engine; the best by its criterion.

    **Arguments:**

    - `problem`: the `AbstractProblem`.
    - `x_starts`: starting points, shape (K, P).
    - `data`, `val`: training and validation data (validation may be None).
    - `optimiser`, `stopping`, `progress`: as for `jaxdrn.train` (None: the defaults).

    **Returns:**

    `(x_best, history, stop_reason, criteria, best)`: the chosen start's best point, history and
    stop reason, every start's criterion (validation loss with validation, else training loss),
    and the chosen start's index.
    """
    optimiser = LevenbergMarquardt() if optimiser is None else optimiser
    stopping = Stopping() if stopping is None else stopping
    kw = dict(optimiser=optimiser, stopping=stopping, validation=val, progress=progress)
    if x_starts.shape[0] == 1:
        out = train(problem, x_starts[0], data, **kw)
        key = "val_loss" if val is not None else "loss"
        crit = [float(np.nanmin(np.asarray(out.history[key], dtype=float)))]
        return out.x_best, out.history, out.stop_reason, crit, 0
    ens = train_ensemble(problem, x_starts, data, **kw)
    best = int(ens.best)
    out = ens.member(best)
    crit = [float(v) for v in np.asarray(ens.best_val)]
    return out.x_best, out.history, out.stop_reason, crit, best


def fit_physics(
    robot,
    u,
    theta=None,
    *,
    dt: float,
    where,
    servo=None,
    x0=None,
    t0=0.0,
    optimiser=None,
    stopping=None,
    validation=None,
    starts=None,
    transform="log",
    substeps: int = 10,
    rcond: float | None = None,
    progress=False,
) -> PhysicsFit:
    """Fit selected physical parameters of a robot to measured joint angles (grey-box).

    Levenberg-Marquardt on the free-run simulation error of the measured angles, with the exact
    Jacobian from forward sensitivities through the simulation; everything `where` does not
    select stays fixed.

    **Arguments:**

    - `robot`: the `Robot`; its selected values are the starting guess (unless `starts`).
    - `u`, `theta`: commands (servo) or armature voltages (open loop) and measured joint angles,
        (Q, 2) each, or lists for several records; or measured-data records in `u`.
    - `dt`: sample time [s].
    - `where`: the parameters to fit, as for `eqx.tree_at`, e.g.
        `lambda r: (r.arm.mT, r.motors.R, r.uncertainty.Fc)`; per-joint leaves are fitted per
        joint.
    - `servo`: the joint servo of the experiment (e.g. `PDServo()`), `None` for open loop.
    - `x0`: initial state of each record (default at rest at theta = 0), one or one per record.
    - `t0`: time of each record's first sample [s].
    - `optimiser`: a `jaxdrn.LevenbergMarquardt` (the default) or an optax transformation.
    - `stopping`: a `jaxdrn.Stopping` (default `Stopping()`).
    - `validation`: optional `(u, theta)` or `(u, theta, x0, t0)` records for early stopping and
        for choosing among `starts`.
    - `starts`: optional sequence of K starting guesses, each in `where`'s structure; all are
        fitted at once and the best (by validation loss when given, else training loss) is kept.
    - `transform`: reparameterisation, "log" (default: keeps a parameter positive), "softplus"
        or "none", or one per selected leaf.
    - `substeps`: RK4 steps per sample (as for `simulate`).
    - `rcond`: relative eigenvalue threshold of the identifiability check (default eps ** 0.6).
    - `progress`: as for `jaxdrn.train`.

    **Returns:**

    A `PhysicsFit`. Raises ValueError before fitting when J^T J at the start is singular or
    near-singular, naming the parameters involved.
    """
    check_positive("dt", dt)
    problem, single = physics_problem(
        robot, where, dt=dt, servo=servo, substeps=substeps, transform=transform
    )
    # an RK4 step beyond the plant's stability limit at the start is a named error, not NaN
    check_rk4_step(robot, servo, float(dt), problem.substeps)
    dtype = problem.scales[0].dtype
    rcond = default_rcond(dtype) if rcond is None else float(rcond)
    data = prepare_records(robot, u, theta, dt=dt, x0=x0, t0=t0, dtype=dtype)
    val = validation_records(robot, validation, dt=dt, dtype=dtype)
    if starts is None:
        current = tuple(jax.tree_util.tree_leaves(robot)[i] for i in problem.indices)
        x_starts = problem.coordinates(current)[None]
    else:
        x_starts = jnp.stack([problem.coordinates((s,) if single else s) for s in starts])
    # structural problems (a parameter with no effect, collinear parameters) before any work
    _, jtj0, _ = _gauss_newton(problem, x_starts[0], data)
    _, notes = identifiability(jtj0, problem.names, rcond)
    if notes:
        raise ValueError("fit_physics: parameters not identifiable from these data: "
                         + "; ".join(notes) + ". Fix some of them or add excitation.")  # fmt: skip
    x_best, hist, stop, crit, best = train_starts(
        problem, x_starts, data, val, optimiser=optimiser, stopping=stopping, progress=progress
    )
    # F comes with J^T J: one compiled program for both
    cov, std, sigma, loss = standard_errors(problem, x_best, data, rcond=rcond)
    values = np.concatenate([np.ravel(np.asarray(p)) for p in problem.params(x_best)])
    return PhysicsFit(
        robot=problem.robot_at(x_best),
        params=_structure(problem, values, single),
        std=_structure(problem, std, single),
        names=problem.names,
        covariance=cov,
        sigma=sigma,
        loss=loss,
        history=hist,
        stop_reason=stop,
        start=best,
        start_losses=crit,
        problem=problem,
        x=x_best,
    )
