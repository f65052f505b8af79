"""Identification experiments of Section 4: the PD joint servo, and `make_dataset`."""

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._arm import with_payload
from ._convert import as_array
from ._motor import _per_joint
from ._robot import Robot, default_robot, inverse_dynamics
from ._sharding import gather_members, member_sharding, resolve_mesh, shard_members
from ._signals import _key, aprbs, chirp, multisine, random_steps
from ._simulate import check_rk4_step, simulate
from ._validate import (
    check_choice,
    check_finite,
    check_positive,
    check_positive_int,
    check_shape,
    first_out_of_range,
)

THETA_LIMIT = 1.57
COMMAND_LIMIT = 10.0
SIGNALS = ("aprbs", "random_steps", "multisine", "chirp")


class PDServo(eqx.Module):
    """A decentralized PD joint servo (the paper's introduction names PD joint control).

    A command p [V] in [-10, 10] is a position reference `theta_ref = p * pi/20` rad (so +-10 V maps
    to +-pi/2 rad); the armature voltage is `kp (theta_ref - theta) - kd dtheta` per joint, and the
    amplifier saturates it at `motors.u_max` (done by `simulate`). Evaluated at every RK4 stage: an
    analog (or kHz-rate digital) servo loop, much faster than the identification sample.

    With the default `kd = 0` this is a **proportional (P) servo**: the damping of the servoed
    joint comes from the motors' back-EMF and friction alone, not from a derivative term.
    `PServo()` builds the same servo under that name; pass `kd > 0` for a true PD servo.

    **Arguments:**

    - `kp`: proportional gains [V/rad], scalar or shape (2,).
    - `kd`: derivative gains [V s/rad], scalar or shape (2,).
    - `ref_scale`: reference per command volt [rad/V].
    """

    kp: Float[ArrayLike, "2"] = eqx.field(default=(8.0, 8.0), converter=_per_joint)
    kd: Float[ArrayLike, "2"] = eqx.field(default=(0.0, 0.0), converter=_per_joint)
    ref_scale: Float[ArrayLike, ""] = eqx.field(default=np.pi / 20, converter=jnp.asarray)

    def __check_init__(self):
        check_positive("kp", self.kp)
        check_positive("kd", self.kd, allow_zero=True)
        check_positive("ref_scale", self.ref_scale)
        for name in ("kp", "kd"):  # leading axes allowed (batched servos), as in MotorParams
            if np.shape(getattr(self, name))[-1:] != (2,):
                shape = np.shape(getattr(self, name))
                msg = f"`{name}` must be a scalar or have shape (2,); got shape {shape}."
                raise ValueError(msg)

    def __call__(self, theta, dtheta, command):
        """Armature voltage demanded for `command` at state (`theta`, `dtheta`), shape (2,)."""
        return self.kp * (self.ref_scale * command - theta) - self.kd * dtheta


class PServo(PDServo):
    """The default joint servo under its proper name: proportional only (`PDServo` with kd = 0).

    `PServo(kp)` equals `PDServo(kp, kd=0.0)` and is accepted wherever a `PDServo` is.

    **Arguments:**

    - `kp`: proportional gains [V/rad], scalar or shape (2,).
    - `ref_scale`: reference per command volt [rad/V].
    """

    def __init__(self, kp=(8.0, 8.0), ref_scale=np.pi / 20):
        self.kp = kp
        self.kd = (0.0, 0.0)
        self.ref_scale = ref_scale


@dataclasses.dataclass(frozen=True)
class DataReport:
    """What `make_dataset` did to keep the data in range.

    **Arguments:**

    - `theta_limit`, `command_limit`: the bounds [rad], [V].
    - `clipped_train`, `clipped_val`: number of output samples clipped to `theta_limit`.
    - `max_abs_theta`: the largest |theta| before clipping [rad].
    - `saturated_fraction`: fraction of samples with the armature voltage at its limit.
    - `messages`: human-readable notes.
    - `first_clipped_train`, `first_clipped_val`: the first sample index at which an output
      left the range (see `first_out_of_range`), or `None`.
    """

    theta_limit: float
    command_limit: float
    clipped_train: int
    clipped_val: int
    max_abs_theta: float
    saturated_fraction: float
    messages: tuple[str, ...] = ()
    first_clipped_train: int | None = None
    first_clipped_val: int | None = None


class Dataset(eqx.Module):
    """Training block and validation record of one identification experiment.

    Arrays carry a leading payload axis (P, ...) when `make_dataset` got several payloads.

    **Arguments:**

    - `u_train`, `y_train`: commands p [V] and joint angles [rad], (Q_train, 2); column j is the
      input and output of DRN j+1.
    - `u_val`, `y_val`: the same for the validation record, driven by a different signal.
    - `v_train`, `v_val`: the armature voltages applied [V].
    - `dt`: sample time [s].
    - `mode`: `"servo"` or `"open_loop"`.
    - `payloads`: the nominal payloads [kg], shape (P,), or `None`.
    - `report`: a `DataReport`.
    """

    u_train: Float[Array, "... Q 2"]
    y_train: Float[Array, "... Q 2"]
    u_val: Float[Array, "... Q 2"]
    y_val: Float[Array, "... Q 2"]
    v_train: Float[Array, "... Q 2"]
    v_val: Float[Array, "... Q 2"]
    dt: float = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    payloads: Float[Array, " P"] | None
    report: DataReport = eqx.field(static=True)


def _check_robot_servo(robot, servo) -> None:
    if not isinstance(robot, Robot):
        raise TypeError(f"`robot` must be a jaxdrn.Robot; got {type(robot).__name__}.")
    if servo is not None and not isinstance(servo, PDServo):
        raise TypeError(f"`servo` must be a jaxdrn.PDServo or None; got {type(servo).__name__}.")


def home_command(robot: Robot, servo: PDServo | None):
    """The command that holds the arm at rest at theta = 0 (gravity only, no M_u).

    **Arguments:**

    - `robot`: the robot.
    - `servo`: the `PDServo`, or `None` for open-loop voltages.

    **Returns:**

    The command, shape (2,): armature volts (open loop), or servo command volts.
    """
    _check_robot_servo(robot, servo)
    bare = eqx.tree_at(lambda r: r.uncertainty, robot, None, is_leaf=lambda x: x is None)
    zero = jnp.zeros(2, dtype=jnp.result_type(robot.arm.m1))
    volts = inverse_dynamics(bare, zero, zero, zero, 0.0)
    if servo is None:
        return volts
    return volts / (servo.kp * servo.ref_scale)


def make_signal(name, key, n_samples, *, dt, amplitude, hold_min, hold_max):
    """One of the named excitation signals for both joints (independent channels), shape (Q, 2).

    **Arguments:**

    - `name`: `"aprbs"`, `"random_steps"`, `"multisine"` or `"chirp"`.
    - `key`: a `jax.random` key or int seed.
    - `n_samples`: Q.
    - `dt`: sample time [s].
    - `amplitude`: peak magnitude [V].
    - `hold_min`, `hold_max`: hold times in samples (APRBS; random steps use their mean); the
      multisine and chirp span 0.5 / (hold_max dt) ... 1 / (hold_min dt) Hz.

    **Returns:**

    The signal, shape (Q, 2).
    """
    check_choice("signal", name, SIGNALS)
    # checked here because the frequency band below divides by them
    check_positive("dt", dt)
    hold_min = check_positive_int("hold_min", hold_min)
    hold_max = check_positive_int("hold_max", hold_max, minimum=hold_min)
    f_lo, f_hi = 0.5 / (hold_max * dt), 1.0 / (hold_min * dt)
    if name == "aprbs":
        return aprbs(
            key, n_samples, amplitude=amplitude, hold_min=hold_min, hold_max=hold_max, channels=2
        )
    if name == "random_steps":
        hold = (hold_min + hold_max) // 2
        return random_steps(key, n_samples, amplitude=amplitude, hold=hold, channels=2)
    if name == "multisine":
        return multisine(
            key, n_samples, dt=dt, amplitude=amplitude, f_min=f_lo, f_max=f_hi, channels=2
        )
    phase = jax.random.uniform(_key(key), (2,), maxval=6.28)
    return jnp.stack(
        [chirp(n_samples, dt=dt, amplitude=amplitude, f0=f_lo, f1=f_hi, phase=p) for p in phase], 1
    )


def _signal(arg, name, key, n, **kw):
    if isinstance(arg, str):
        return make_signal(arg, key, n, **kw)
    arg = as_array(name, arg)
    check_shape(name, arg, (n, 2))
    check_finite(name, arg)
    return jnp.asarray(arg)


def _payload_runs(run, payloads, mesh):
    # vmap over the payloads; with a mesh, jit over the sharded (padded) payload axis, so that
    # XLA's SPMD partitioner gives each device its own variants (they never interact).
    runs = jax.vmap(run)
    if mesh is None:
        return runs(payloads)
    n = payloads.shape[0]
    sharding = member_sharding(mesh)
    out = jax.jit(runs, out_shardings=sharding)(shard_members(payloads, mesh))
    if out[0].shape[0] == n and jax.process_count() == 1:
        return out
    return gather_members(out, n, mesh)  # replicated: readable on the host, on every process


def make_dataset(
    robot: Robot | None = None,
    *,
    mode: str = "servo",
    n_train: int = 1000,
    n_val: int = 1000,
    dt: float = 0.05,
    key=0,
    train_signal="aprbs",
    val_signal="aprbs",
    amplitude: float = 9.0,
    hold_min: int = 5,
    hold_max: int = 20,
    servo: PDServo | None = None,
    payloads: Float[ArrayLike, " P"] | None = None,
    settle: int = 100,
    substeps: int = 10,
    on_violation: str = "clip",
    mesh=None,
) -> Dataset:
    """Run the identification experiment of Section 4 and return training and validation data.

    The validation record is driven by a different signal (another seed, and optionally another
    kind) than the training block. Each record starts at rest at theta = 0: `settle` samples
    holding `home_command` are simulated first and dropped. Outputs are kept in [-1.57, 1.57] rad
    and commands in [-10, 10] V; a violation is clipped and reported (with a warning) or raises,
    per `on_violation`.

    **Arguments:**

    - `robot`: the robot; default `default_robot()` (with the default M_u).
    - `mode`: `"servo"` (PD joint servo, the default: it keeps the outputs within +-1.57 rad for
        +-10 V commands) or `"open_loop"` (the commands are armature voltages; the arm falls).
    - `n_train`, `n_val`: samples in the training block and validation record.
    - `dt`: sample time [s]. 50 ms by default: the servoed arm's dominant pole is ~1.3 1/s, so
        1000 samples then span 50 s of motion (at 10 ms they span only ~6 full-range moves).
    - `key`: a `jax.random` key or int seed for the signals.
    - `train_signal`, `val_signal`: a signal name (see `make_signal`) or commands, shape (Q, 2).
    - `amplitude`: peak command [V], at most 10.
    - `hold_min`, `hold_max`: hold times of the step signals, in samples.
    - `servo`: the servo of `"servo"` mode; default `PDServo()`.
    - `payloads`: optional nominal payloads [kg], shape (P,): all variants are simulated at once
        under `jax.vmap` and the arrays gain a leading P axis.
    - `settle`: samples simulated at `home_command` and dropped before each record.
    - `substeps`: RK4 steps per sample (5 ms at the default dt; 2e-5 rad from a 0.5 ms run).
    - `on_violation`: `"clip"` (clip outputs to +-1.57 rad, report) or `"raise"` (ValueError).
    - `mesh`: with `payloads`, None, `"auto"` or a `jax.sharding.Mesh` (as for `fit_ensemble`):
        the payload variants are split over the mesh's devices (padded with copies of the last
        payload to a multiple of the device count). The arrays stay sharded over the payload
        axis when no padding was needed (and one process runs); otherwise they are gathered.

    **Returns:**

    A `Dataset`.
    """
    robot = default_robot() if robot is None else robot
    mesh = resolve_mesh(mesh)
    _check_robot_servo(robot, servo)
    check_choice("mode", mode, ("servo", "open_loop"))
    check_choice("on_violation", on_violation, ("clip", "raise"))
    n_train = check_positive_int("n_train", n_train)
    n_val = check_positive_int("n_val", n_val)
    settle = check_positive_int("settle", settle, minimum=0)
    check_positive("dt", dt)
    check_positive("amplitude", amplitude)
    if amplitude > COMMAND_LIMIT:
        raise ValueError(f"`amplitude` must be <= {COMMAND_LIMIT} V; got {amplitude!r}.")
    if mode == "servo":
        servo = PDServo() if servo is None else servo
    else:
        servo = None
    k_train, k_val = jax.random.split(_key(key))
    kw = dict(dt=dt, amplitude=amplitude, hold_min=hold_min, hold_max=hold_max)
    u_tr = _signal(train_signal, "train_signal", k_train, n_train, **kw)
    u_va = _signal(val_signal, "val_signal", k_val, n_val, **kw)
    for name, u in (("train_signal", u_tr), ("val_signal", u_va)):
        peak = float(jnp.max(jnp.abs(u)))
        if peak > COMMAND_LIMIT:
            raise ValueError(f"`{name}` leaves [-10, 10] V (peak {peak:.3g} V).")
    if (
        isinstance(train_signal, str)
        and isinstance(val_signal, str)
        and bool(jnp.array_equal(u_tr[: min(n_train, n_val)], u_va[: min(n_train, n_val)]))
    ):
        raise ValueError("`val_signal` must differ from `train_signal`.")

    def run(rob, u, t0):
        # Settle at the home position theta = 0 (the state a DRN rolled out from zero initial
        # conditions assumes): hold the command whose voltage balances gravity there, eq. (8) at
        # rest without M_u (which only adds a small offset).
        home = jnp.broadcast_to(home_command(rob, servo), (settle, 2)).astype(u.dtype)
        full = jnp.concatenate([home, u], axis=0)
        tr = simulate(rob, full, dt=dt, servo=servo, substeps=substeps, t0=t0 - settle * dt)
        return tr.theta[settle:], tr.voltage[settle:]

    def both(rob):
        y1, v1 = run(rob, u_tr, 0.0)
        y2, v2 = run(rob, u_va, n_train * dt)
        return y1, v1, y2, v2

    if payloads is None:
        y_tr, v_tr, y_va, v_va = both(robot)
        pl = None
    else:
        pl = as_array("payloads", payloads)
        check_shape("payloads", pl, (None,))
        if pl.shape[0] == 0:
            raise ValueError("`payloads` is empty; give at least one payload, or None.")
        check_positive("payloads", pl, allow_zero=True)
        # simulate cannot check the RK4 step under vmap: check the lightest and heaviest variant
        for m in {float(jnp.min(pl)), float(jnp.max(pl))}:
            check_rk4_step(with_payload(robot, m), servo, dt, substeps)
        y_tr, v_tr, y_va, v_va = _payload_runs(lambda m: both(with_payload(robot, m)), pl, mesh)
        u_tr = jnp.broadcast_to(u_tr, (pl.shape[0], n_train, 2))
        u_va = jnp.broadcast_to(u_va, (pl.shape[0], n_val, 2))

    check_finite("simulated theta (train)", y_tr)
    check_finite("simulated theta (val)", y_va)
    peak = float(max(jnp.max(jnp.abs(y_tr)), jnp.max(jnp.abs(y_va))))
    n_tr = int(jnp.sum(jnp.abs(y_tr) > THETA_LIMIT))
    n_va = int(jnp.sum(jnp.abs(y_va) > THETA_LIMIT))
    u_max = robot.motors.u_max
    sat = float(
        jnp.mean(
            jnp.concatenate(
                [
                    jnp.abs(v_tr).ravel() >= 0.999 * jnp.max(u_max),
                    jnp.abs(v_va).ravel() >= 0.999 * jnp.max(u_max),
                ]
            )
        )
    )
    # time is axis 1 when a leading payload axis is present
    time_axis = 0 if pl is None else 1
    first_tr = first_out_of_range(y_tr, THETA_LIMIT, axis=time_axis)
    first_va = first_out_of_range(y_va, THETA_LIMIT, axis=time_axis)
    messages = []
    if n_tr or n_va:
        where = ", ".join(
            f"first at {rec} sample {k}"
            for rec, k in (("training", first_tr), ("validation", first_va))
            if k is not None
        )
        msg = (
            f"outputs left [-{THETA_LIMIT}, {THETA_LIMIT}] rad (peak {peak:.3f} rad) in "
            f"{n_tr} training and {n_va} validation samples ({where})"
        )
        if on_violation == "raise":
            raise ValueError(f"{msg}; lower `amplitude`, or use on_violation='clip'.")
        messages.append(msg + "; clipped")
        warnings.warn(msg + "; clipped to the limit (see Dataset.report).", stacklevel=2)
        y_tr = jnp.clip(y_tr, -THETA_LIMIT, THETA_LIMIT)
        y_va = jnp.clip(y_va, -THETA_LIMIT, THETA_LIMIT)
    report = DataReport(
        THETA_LIMIT, COMMAND_LIMIT, n_tr, n_va, peak, sat, tuple(messages), first_tr, first_va
    )
    return Dataset(u_tr, y_tr, u_va, y_va, v_tr, v_va, float(dt), mode, pl, report)
