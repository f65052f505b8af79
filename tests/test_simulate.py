"""Simulation: physics invariants, round trips, transformations, derivatives, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, tree_allclose

import jaxdrn
import jaxdrn._simulate as simmod
from jaxdrn import ArmParams, MotorParams, Robot, simulate, with_payload
from jaxdrn._robot import joint_acceleration, quasi_static_current


def _conservative_robot():
    # No friction anywhere and (practically) no back-EMF, so with u = 0 no torque acts on the arm.
    motors = MotorParams(K_b=1e-12, B_m=0.0)
    return Robot(arm=ArmParams(mT=0.5), motors=motors, B_d=0.0, uncertainty=None)


def _energy(robot, theta, dtheta):
    arm = robot.arm
    _, _, _, d, e = arm.lumped()
    H = jax.vmap(lambda q: jaxdrn.mass_matrix(arm, q))(theta)
    H = H + jnp.diag(robot.motors.reflected_inertia())
    T = 0.5 * jnp.einsum("qi,qij,qj->q", dtheta, H, dtheta)
    V = arm.g * (d * jnp.sin(theta[:, 0]) + e * jnp.sin(theta[:, 0] + theta[:, 1]))
    return T + V


def test_energy_conservation():
    """With no friction and no actuation the total energy is conserved.

    Measured (float64, dt = 10 ms, 10 RK4 substeps, 10 s from a 0.5/0.3 rad release): relative drift
    of the energy (w.r.t. the kinetic energy scale of the swing) about 1e-9.
    """
    robot = _conservative_robot()
    x0 = jnp.array([0.5, 0.3, 0.0, 0.0])
    tr = simulate(robot, jnp.zeros((1000, 2)), dt=0.01, x0=x0)
    E = np.asarray(_energy(robot, tr.theta, tr.dtheta))
    E0 = float(_energy(robot, x0[None, :2], x0[None, 2:])[0])
    scale = np.ptp(np.asarray(_energy(robot, tr.theta, 0 * tr.dtheta)))  # potential swing
    drift = np.max(np.abs(E - E0)) / scale
    assert scale > 1.0  # the arm really swings
    assert drift < 1e-6, drift


def test_joint_acceleration_inverts_inverse_dynamics():
    robot = jaxdrn.default_robot(mT=1.0)
    q, dq, u, t = jnp.array([0.3, -0.2]), jnp.array([0.5, -1.0]), jnp.array([4.0, -3.0]), 1.3
    dd = joint_acceleration(robot, q, dq, quasi_static_current(robot, dq, u), t)
    assert tree_allclose(jaxdrn.inverse_dynamics(robot, q, dq, dd, t), u, rtol=1e-10)


def test_inverse_dynamics_simulate_round_trip():
    # Hold each voltage for 40 samples of 1 ms; inside a hold, central differences of the simulated
    # velocity give the acceleration, and inverse_dynamics must give back the voltage.
    robot = jaxdrn.default_robot(mT=0.5)
    levels = jnp.array([[3.0, -2.0], [-4.0, 5.0], [6.0, 1.0]])
    u = jnp.repeat(levels, 40, axis=0)
    dt = 1e-3
    tr = simulate(robot, u, dt=dt, substeps=4, x0=jnp.array([0.2, 0.1, 0.0, 0.0]))
    k = np.array([25, 30, 35, 70, 75, 110, 115])  # late in each hold; row k is time (k + 1) dt
    dd = (tr.dtheta[k + 1] - tr.dtheta[k - 1]) / (2 * dt)
    t = (k + 1) * dt
    back = jax.vmap(lambda q, v, a, s: jaxdrn.inverse_dynamics(robot, q, v, a, s))(
        tr.theta[k], tr.dtheta[k], dd, t
    )
    np.testing.assert_allclose(np.asarray(back), np.asarray(u[k]), atol=2e-3)


def test_vmap_over_payloads_equals_loop():
    robot = jaxdrn.default_robot()
    u = jaxdrn.aprbs(0, 100, amplitude=8.0, hold_min=10, hold_max=20, channels=2)
    payloads = jnp.array([0.0, 0.7, 2.0])
    servo = jaxdrn.PDServo()
    f = lambda m: simulate(with_payload(robot, m), u, dt=0.01, servo=servo).theta
    batched = jax.vmap(f)(payloads)
    looped = jnp.stack([f(m) for m in payloads])
    assert tree_allclose(batched, looped, rtol=1e-10, atol=1e-12)
    assert not tree_allclose(batched[0], batched[2])


def _loss(robot, u, servo=None):
    x0 = jnp.array([0.1, -0.1, 0.0, 0.0])
    tr = simulate(robot, u, dt=0.01, servo=servo, x0=x0, substeps=4)
    return jnp.sum(tr.theta**2) + 0.1 * jnp.sum(tr.dtheta[-1] ** 2)


def test_grad_matches_finite_differences():
    robot = jaxdrn.default_robot()
    u = jaxdrn.aprbs(1, 40, amplitude=5.0, hold_min=5, hold_max=10, channels=2)

    def f(p):
        r = with_payload(robot, p[0])
        r = eqx.tree_at(lambda r: r.motors.K_t, r, r.motors.K_t * p[1])
        return _loss(r, u.at[3, 0].add(p[2]))

    p0 = np.array([0.8, 1.0, 0.0])
    g = np.asarray(jax.grad(f)(jnp.asarray(p0)))
    fd = central_difference(lambda p: f(jnp.asarray(p)), p0, eps=1e-6)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_jvp_matches_grad():
    robot = jaxdrn.default_robot(uncertainty=False)
    u = jaxdrn.aprbs(2, 30, amplitude=5.0, hold_min=5, hold_max=10, channels=2)
    servo = jaxdrn.PDServo()
    f = lambda m: _loss(with_payload(robot, m), u, servo)
    _, tangent = jax.jit(lambda m: jax.jvp(f, (m,), (jnp.ones_like(m),)))(jnp.array(1.0))
    grad = jax.jit(jax.grad(f))
    assert np.isclose(float(tangent), float(grad(jnp.array(1.0))), rtol=1e-10)


@pytest.mark.slow
def test_vmap_grad_matches_grad_per_member():
    robot = jaxdrn.default_robot()
    u = jaxdrn.aprbs(2, 30, amplitude=5.0, hold_min=5, hold_max=10, channels=2)
    f = lambda m: _loss(with_payload(robot, m), u, jaxdrn.PDServo())
    grad = jax.jit(jax.grad(f))
    ms = jnp.array([0.0, 1.0, 2.0])
    assert tree_allclose(jax.jit(jax.vmap(jax.grad(f)))(ms), jnp.stack([grad(m) for m in ms]))


def test_second_call_does_not_retrace():
    robot = jaxdrn.default_robot()
    u = jnp.ones((20, 2))
    simulate(robot, u, dt=0.01)
    before = eqx.debug.get_num_traces(simmod._simulate_scan)
    simulate(with_payload(robot, 1.5), 2 * u, dt=0.01)
    assert eqx.debug.get_num_traces(simmod._simulate_scan) == before

    sim = lambda r, u: simulate(r, u, dt=0.01)
    g = eqx.filter_jit(eqx.debug.assert_max_traces(sim, max_traces=1))
    g(robot, u)
    g(with_payload(robot, 0.3), -u)


def test_float32():
    robot64 = jaxdrn.default_robot()
    robot32 = jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32) if eqx.is_inexact_array(x) else x, robot64
    )
    u = jaxdrn.aprbs(3, 200, amplitude=8.0, hold_min=10, hold_max=40, channels=2)
    servo = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), jaxdrn.PDServo())
    tr32 = simulate(robot32, u.astype(jnp.float32), dt=0.01, servo=servo)
    tr64 = simulate(robot64, u, dt=0.01, servo=jaxdrn.PDServo())
    assert tr32.theta.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(tr32.theta), np.asarray(tr64.theta), atol=1e-4)


def test_inductance_stable_and_consistent():
    # L/R = 0.28 ms against an internal step of 1 ms: explicit RK4 on the current would diverge.
    u = jaxdrn.aprbs(4, 300, amplitude=8.0, hold_min=10, hold_max=40, channels=2)
    servo = jaxdrn.PDServo()
    quasi = simulate(jaxdrn.default_robot(), u, dt=0.01, servo=servo)
    ind = simulate(jaxdrn.default_robot(inductance=True), u, dt=0.01, servo=servo)
    assert ind.current.shape == (300, 2)
    assert np.all(np.isfinite(np.asarray(ind.theta)))
    np.testing.assert_allclose(np.asarray(ind.theta), np.asarray(quasi.theta), atol=2e-3)
    # A slow winding (L/R = 4 ms) against a 40x finer run of the same scheme.
    slow = jaxdrn.Robot(motors=MotorParams(L=5e-3), inductance=True)
    coarse = simulate(slow, u[:100], dt=0.01, servo=servo, substeps=10)
    fine = simulate(slow, u[:100], dt=0.01, servo=servo, substeps=200)
    np.testing.assert_allclose(np.asarray(coarse.theta), np.asarray(fine.theta), atol=3e-3)
    # The current right after a voltage step is the least accurate quantity (a few % of its peak).
    peak = float(np.max(np.abs(np.asarray(fine.current))))
    np.testing.assert_allclose(
        np.asarray(coarse.current), np.asarray(fine.current), atol=0.05 * peak
    )


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(u=jnp.zeros((10, 3)), dt=0.01), "u"),
        (dict(u=jnp.zeros(10), dt=0.01), "u"),
        (dict(u=jnp.zeros((10, 2)).at[4, 1].set(jnp.nan), dt=0.01), r"u\[4, 1\]"),
        (dict(u=jnp.zeros((10, 2)).at[2, 0].set(jnp.inf), dt=0.01), r"u\[2, 0\]"),
        (dict(u=jnp.zeros((10, 2)), dt=0.0), "dt"),
        (dict(u=jnp.zeros((10, 2)), dt=-0.01), "dt"),
        (dict(u=jnp.zeros((10, 2)), dt=float("nan")), "dt"),
        (dict(u=jnp.zeros((10, 2)), dt=0.01, x0=jnp.zeros(3)), "x0"),
        (dict(u=jnp.zeros((10, 2)), dt=0.01, x0=jnp.array([0, 0, jnp.nan, 0])), "x0"),
        (dict(u=jnp.zeros((10, 2)), dt=0.01, substeps=0), "substeps"),
    ],
)
def test_bad_input(kwargs, name):
    u = kwargs.pop("u")
    with pytest.raises(ValueError, match=name):
        simulate(jaxdrn.default_robot(), u, **kwargs)


def test_checks_do_not_break_jit_or_vmap():
    robot = jaxdrn.default_robot()
    f = jax.jit(lambda u, dt: simulate(robot, u, dt=dt).theta)
    assert f(jnp.zeros((5, 2)), 0.01).shape == (5, 2)
    v = jax.vmap(lambda u: simulate(robot, u, dt=0.01).theta)(jnp.zeros((3, 5, 2)))
    assert v.shape == (3, 5, 2)
    with pytest.raises(ValueError, match="inductance|L"):
        Robot(motors=MotorParams(L=0.0), inductance=True)
