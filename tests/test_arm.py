"""The arm (Section 4) and the consistent voltage equation (eq. 8)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

import jaxdrn
from jaxdrn import ArmParams, coriolis, gravity, mass_matrix


def _random_arm(rng):
    return ArmParams(
        m1=rng.uniform(0.5, 8),
        m2=rng.uniform(0.5, 4),
        l1=rng.uniform(0.1, 0.6),
        l2=rng.uniform(0.1, 0.6),
        a1=rng.uniform(0.0, 0.3),
        a2=rng.uniform(0.0, 0.3),
        J1=rng.uniform(0.01, 0.2),
        J2=rng.uniform(0.005, 0.05),
        mT=rng.uniform(0, 3),
        g=9.81,
    )


def _lagrangian(arm, q, dq):
    # Independent of Section 4's lumped coefficients: Cartesian centres of mass, angles from the
    # horizontal, y up; the payload is a point mass at the tip of link 2.
    def points(q):
        p1 = arm.a1 * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])])
        elbow = arm.l1 * jnp.array([jnp.cos(q[0]), jnp.sin(q[0])])
        dirn2 = jnp.array([jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])])
        return p1, elbow + arm.a2 * dirn2, elbow + arm.l2 * dirn2

    vels = jax.jvp(points, (q,), (dq,))[1]
    pos = points(q)
    masses = (arm.m1, arm.m2, arm.mT)
    T = sum(0.5 * m * v @ v for m, v in zip(masses, vels, strict=True))
    T = T + 0.5 * arm.J1 * dq[0] ** 2 + 0.5 * arm.J2 * (dq[0] + dq[1]) ** 2
    V = arm.g * sum(m * p[1] for m, p in zip(masses, pos, strict=True))
    return T - V


def _euler_lagrange(arm, q, dq):
    L = lambda q, dq: _lagrangian(arm, q, dq)
    H = jax.hessian(L, argnums=1)(q, dq)
    mixed = jax.jacfwd(jax.grad(L, argnums=1), argnums=0)(q, dq)
    dLdq = jax.grad(L, argnums=0)(q, dq)
    # d/dt dL/ddq = H ddq + mixed dq, so H ddq + (mixed dq - dL/dq) = M.
    rest = mixed @ dq - dLdq
    _, G = jnp.zeros(2), -jax.grad(L, argnums=0)(q, jnp.zeros(2))
    return H, rest - G, G


def test_hcg_match_lagrangian():
    rng = np.random.default_rng(0)
    both = jax.jit(
        lambda arm, q, dq: (
            _euler_lagrange(arm, q, dq),
            (mass_matrix(arm, q), coriolis(arm, q, dq), gravity(arm, q)),
        )
    )
    for _ in range(20):
        arm = _random_arm(rng)
        q = jnp.asarray(rng.uniform(-np.pi, np.pi, 2))
        dq = jnp.asarray(rng.uniform(-3, 3, 2))
        independent, paper = both(arm, q, dq)
        assert tree_allclose(paper, independent, rtol=1e-10, atol=1e-12)


def test_mass_matrix_spd():
    rng = np.random.default_rng(1)
    for _ in range(50):
        arm = _random_arm(rng)
        H = np.asarray(mass_matrix(arm, jnp.asarray(rng.uniform(-np.pi, np.pi, 2))))
        np.testing.assert_allclose(H, H.T)
        assert np.all(np.linalg.eigvalsh(H) > 0)


def test_forward_dynamics_inverts_eq6():
    arm = ArmParams(mT=1.0)
    q, dq, M = jnp.array([0.3, -0.7]), jnp.array([1.0, -2.0]), jnp.array([5.0, 1.0])
    dd = jaxdrn.forward_dynamics(arm, q, dq, M)
    back = mass_matrix(arm, q) @ dd + coriolis(arm, q, dq) + gravity(arm, q)
    assert tree_allclose(back, M)


def test_lumped_coefficients_section4():
    arm = ArmParams(mT=2.0)
    a, b, c, d, e = arm.lumped()
    assert np.isclose(a, 6.5225 * 0.0983**2 + (2.0458 + 2) * 0.26**2 + 0.1213)
    assert np.isclose(b, 2.0458 * 0.0229**2 + 2 * 0.26**2 + 0.0116)
    assert np.isclose(c, (2.0458 * 0.0229 + 2 * 0.26) * 0.26)
    assert np.isclose(d, 6.5225 * 0.0983 + (2.0458 + 2) * 0.26)
    assert np.isclose(e, 2.0458 * 0.0229 + 2 * 0.26)
    # README claim: the static joint-1 torque holding the arm horizontal with 2 kg is ~22 N m.
    assert 21.5 < float(gravity(arm, jnp.zeros(2))[0]) < 22.5


def test_default_drive_holds_2kg_payload():
    robot = jaxdrn.default_robot(mT=2.0, uncertainty=False)
    u = jaxdrn.inverse_dynamics(robot, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))
    assert np.all(np.abs(np.asarray(u)) < 0.5 * 10.0)


def test_inverse_dynamics_consistent_form():
    # eq. (8) consistent form equals the motor equations (1), (2), (4), (5) applied step by step.
    rng = np.random.default_rng(2)
    robot = jaxdrn.Robot(
        arm=_random_arm(rng),
        motors=jaxdrn.MotorParams(
            R=[1.0, 2.0],
            K_t=[0.05, 0.07],
            K_b=[0.06, 0.05],
            J_a=[1e-5, 3e-5],
            B_m=[1e-5, 2e-5],
            n=[80.0, 50.0],
        ),
        B_d=[0.2, 0.1],
        uncertainty=jaxdrn.CoulombFriction(Fc=0.4) + jaxdrn.PayloadVariation(0.7, 3.0),
    )
    q, dq, ddq, t = jnp.array([0.2, 0.5]), jnp.array([0.3, -1.0]), jnp.array([2.0, -4.0]), 0.8
    u = jaxdrn.inverse_dynamics(robot, q, dq, ddq, t)
    arm, mo = robot.arm, robot.motors
    M = (
        mass_matrix(arm, q) @ ddq
        + coriolis(arm, q, dq)
        + gravity(arm, q)
        + robot.B_d * dq
        + robot.uncertainty(arm, q, dq, ddq, t)
    )  # eq. (6)
    M_L = M / mo.n  # eq. (5)
    i = (mo.J_a * mo.n * ddq + mo.B_m * mo.n * dq + M_L) / mo.K_t  # eqs. (1), (2)
    assert tree_allclose(u, mo.R * i + mo.K_b * mo.n * dq)  # eq. (4)


@pytest.mark.parametrize("field", ["m1", "m2", "l1", "l2", "J1", "J2", "g"])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_arm_parameters(field, bad):
    with pytest.raises(ValueError, match=field):
        ArmParams(**{field: bad})


@pytest.mark.parametrize("field", ["R", "K_t", "K_b", "J_a", "n", "u_max"])
def test_bad_motor_parameters(field):
    with pytest.raises(ValueError, match=field):
        jaxdrn.MotorParams(**{field: -1.0})
    with pytest.raises(ValueError, match=field):
        jaxdrn.MotorParams(**{field: float("nan")})
    with pytest.raises(ValueError, match=field):
        jaxdrn.MotorParams(**{field: [1.0, 2.0, 3.0]})


def test_negative_payload_and_inverse_dynamics_shapes():
    with pytest.raises(ValueError, match="mT"):
        ArmParams(mT=-0.1)
    robot = jaxdrn.default_robot()
    with pytest.raises(ValueError, match="theta"):
        jaxdrn.inverse_dynamics(robot, jnp.zeros(3), jnp.zeros(2), jnp.zeros(2))
    with pytest.raises(ValueError, match="ddtheta"):
        jaxdrn.inverse_dynamics(robot, jnp.zeros(2), jnp.zeros(2), jnp.array([0.0, jnp.nan]))


def test_params_construct_under_vmap_and_jit():
    # __check_init__ skips tracers, so payload variants can be built inside transformations.
    f = jax.jit(jax.vmap(lambda m: gravity(ArmParams(mT=m), jnp.zeros(2))))
    out = f(jnp.array([0.0, 1.0, 2.0]))
    assert out.shape == (3, 2)
    assert tree_allclose(out[2], gravity(ArmParams(mT=2.0), jnp.zeros(2)))


def test_user_term_and_sum_of_terms():
    # A user callable gives the same M_u as the built-in term it re-implements, also under jit.
    fn = lambda arm, q, dq, ddq, t: 0.3 * jnp.tanh(dq / 0.05)
    builtin = jaxdrn.default_robot(uncertainty=False)
    builtin = jaxdrn.Robot(
        arm=builtin.arm, motors=builtin.motors, uncertainty=jaxdrn.CoulombFriction()
    )
    user = jaxdrn.Robot(uncertainty=jaxdrn.UserTerm(fn))
    q, dq, ddq = jnp.array([0.1, 0.2]), jnp.array([0.3, -0.4]), jnp.array([1.0, 2.0])
    f = jax.jit(lambda r: jaxdrn.inverse_dynamics(r, q, dq, ddq, 0.5))
    assert tree_allclose(f(user), f(builtin))
    total = jaxdrn.CoulombFriction() + jaxdrn.DisturbanceTorque() + jaxdrn.UserTerm(fn)
    parts = [jaxdrn.CoulombFriction(), jaxdrn.DisturbanceTorque(), jaxdrn.UserTerm(fn)]
    arm = ArmParams()
    assert tree_allclose(total(arm, q, dq, ddq, 0.5), sum(p(arm, q, dq, ddq, 0.5) for p in parts))
    with pytest.raises(TypeError, match="uncertainty"):
        jaxdrn.Robot(uncertainty=fn)


def test_deterministic_part_of_default_robot():
    robot = jaxdrn.default_robot()
    det = jaxdrn.deterministic_part(robot)
    assert float(det.arm.mT) == pytest.approx(float(robot.arm.mT) + 0.25)
    assert isinstance(det.uncertainty, jaxdrn.CoulombFriction)
    assert jaxdrn.deterministic_part(jaxdrn.default_robot(uncertainty=False)).uncertainty is None
    with pytest.raises(TypeError, match="robot"):
        jaxdrn.deterministic_part("robot")
