"""Property-based tests (hypothesis): plant invariants over random physical parameters and states,
and the DRN's shapes and behaviour over random sizes and delay sets.

Compilation per new shape or structure is the cost here, so parameters vary as values (one compiled
program) and DRN configurations come from a small fixed set.
"""

import jax
import jax.numpy as jnp
import numpy as np
from helpers import flat
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxdrn
from jaxdrn import DRN, ArmParams, CoulombFriction, MotorParams, Robot

pos = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)
angle = pos(-np.pi, np.pi)
vec2 = lambda lo, hi: st.tuples(pos(lo, hi), pos(lo, hi)).map(jnp.asarray)


@st.composite
def arms(draw):
    l1, l2 = draw(pos(0.05, 1.0)), draw(pos(0.05, 1.0))
    return ArmParams(
        m1=draw(pos(0.1, 20.0)), m2=draw(pos(0.1, 20.0)), l1=l1, l2=l2,
        a1=draw(pos(0.0, 1.0)) * l1, a2=draw(pos(0.0, 1.0)) * l2,
        J1=draw(pos(1e-4, 1.0)), J2=draw(pos(1e-4, 1.0)), mT=draw(pos(0.0, 5.0)),
    )  # fmt: skip


H_SIM = 1e-3  # the internal RK4 step of the simulations below (dt = 10 ms, 10 substeps)


@st.composite
def robots(draw):
    R, K_t, K_b = draw(pos(0.2, 5.0)), draw(pos(0.01, 0.2)), draw(pos(0.01, 0.2))
    n, B_m, B_d = draw(pos(10.0, 200.0)), draw(pos(0.0, 1e-4)), draw(pos(0.0, 1.0))
    Fc, v_eps = draw(pos(0.0, 1.0)), draw(pos(0.01, 0.5))
    # Explicit RK4 needs (damping / inertia) h well below 2.8: the rotor inertia alone keeps
    # that ratio <= 0.2 here, whatever the other draws (the links only add inertia).
    damping = n**2 * (K_t * K_b / R + B_m) + B_d + Fc / v_eps
    J_a = max(draw(pos(1e-6, 1e-4)), 5 * H_SIM * damping / n**2)
    motors = MotorParams(R=R, K_t=K_t, K_b=K_b, J_a=J_a, B_m=B_m, n=n)
    # Coulomb friction dissipates, like B_d: the structure (hence the compiled program) is fixed.
    friction = CoulombFriction(Fc=Fc, v_eps=v_eps)
    return Robot(arm=draw(arms()), motors=motors, B_d=B_d, uncertainty=friction)


# --- plant ---


@settings(max_examples=40, deadline=None)
@given(arm=arms(), theta=vec2(-np.pi, np.pi))
def test_mass_matrix_symmetric_positive_definite(arm, theta):
    H = np.asarray(jaxdrn.mass_matrix(arm, theta))
    assert H[0, 1] == H[1, 0]
    assert np.all(np.linalg.eigvalsh(H) > 0)


@settings(max_examples=40, deadline=None)
@given(arm=arms(), theta=vec2(-np.pi, np.pi), dtheta=vec2(-5, 5), M=vec2(-50, 50))
def test_forward_dynamics_round_trip(arm, theta, dtheta, M):
    dd = jaxdrn.forward_dynamics(arm, theta, dtheta, M)
    back = (
        jaxdrn.mass_matrix(arm, theta) @ dd
        + jaxdrn.coriolis(arm, theta, dtheta)
        + jaxdrn.gravity(arm, theta)
    )
    np.testing.assert_allclose(back, M, rtol=1e-9, atol=1e-9 * (1 + np.abs(M).max()))


@settings(max_examples=25, deadline=None)
@given(robot=robots(), theta=vec2(-np.pi, np.pi), dtheta=vec2(-2, 2), dd=vec2(-5, 5))
def test_inverse_dynamics_joint_acceleration_round_trip(robot, theta, dtheta, dd):
    # eq. (8) gives the voltage for (theta, dtheta, ddtheta); eq. (4) its current; the forward
    # model must then return the same ddtheta (Coulomb friction included in M_u).
    mo = robot.motors
    u = jaxdrn.inverse_dynamics(robot, theta, dtheta, dd, 0.3)
    current = (u - mo.K_b * mo.n * dtheta) / mo.R
    back = jaxdrn.joint_acceleration(robot, theta, dtheta, current, 0.3)
    np.testing.assert_allclose(back, dd, rtol=1e-8, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(arm=arms(), theta=vec2(-np.pi, np.pi), extra=pos(0.0, 3.0))
def test_payload_gravity_affine_and_monotone(arm, theta, extra):
    # G is affine in mT with slope g [l1 cos t1 + l2 cos(t1+t2), l2 cos(t1+t2)] (Section 4's d, e);
    # at the horizontal home position both torques grow with the payload, and so does H.
    heavier = jaxdrn.with_payload(arm, arm.mT + extra)
    c1, c12 = np.cos(theta[0]), np.cos(theta[0] + theta[1])
    slope = float(arm.g) * np.array([float(arm.l1) * c1 + float(arm.l2) * c12, float(arm.l2) * c12])
    dG = jaxdrn.gravity(heavier, theta) - jaxdrn.gravity(arm, theta)
    np.testing.assert_allclose(dG, extra * slope, rtol=1e-9, atol=1e-9)
    home = jnp.zeros(2)
    assert np.all(np.asarray(jaxdrn.gravity(heavier, home) - jaxdrn.gravity(arm, home)) >= 0)
    dH = np.asarray(jaxdrn.mass_matrix(heavier, theta) - jaxdrn.mass_matrix(arm, theta))
    assert np.all(np.linalg.eigvalsh(dH) >= -1e-12)


def _energy(robot, theta, dtheta):
    # kinetic energy of links and reflected rotors, plus the potential whose gradient is G
    arm, mo = robot.arm, robot.motors
    _, _, _, d, e = arm.lumped()
    H = jax.vmap(lambda q: jaxdrn.mass_matrix(arm, q))(theta) + jnp.diag(mo.reflected_inertia())
    kinetic = 0.5 * jnp.einsum("ti,tij,tj->t", dtheta, H, dtheta)
    potential = arm.g * (d * jnp.sin(theta[:, 0]) + e * jnp.sin(theta[:, 0] + theta[:, 1]))
    return kinetic + potential


@settings(max_examples=10, deadline=None)
@given(robot=robots(), theta0=vec2(-np.pi, np.pi), dtheta0=vec2(-2, 2))
def test_energy_non_increasing_with_friction_and_no_input(robot, theta0, dtheta0):
    # With zero armature voltage the back-EMF, B_d, B_m and Coulomb friction only dissipate.
    x0 = jnp.concatenate([theta0, dtheta0])
    tr = jaxdrn.simulate(robot, jnp.zeros((40, 2)), dt=0.01, x0=x0, substeps=10)
    theta = jnp.concatenate([theta0[None], tr.theta])
    dtheta = jnp.concatenate([dtheta0[None], tr.dtheta])
    E = np.asarray(_energy(robot, theta, dtheta))
    scale = 1.0 + np.abs(E).max()
    assert np.all(np.diff(E) <= 1e-9 * scale)


# --- DRN ---

# A fixed set of configurations: (hidden, n_in, n_out, input_delays, feedback_delays).
CONFIGS = [
    (1, 1, 1, (0,), (1,)),
    (3, 1, 1, (0, 1), (1, 2)),
    (2, 2, 1, (1, 3), (2,)),
    (3, 1, 2, (0,), (1, 3)),
    (2, 2, 2, (0, 2), (2, 3)),
]
Q = 9


def _model(cfg, seed):
    hidden, n_in, n_out, di, df = cfg
    return DRN(hidden, key=jax.random.PRNGKey(seed), n_in=n_in, n_out=n_out,
               input_delays=di, feedback_delays=df)  # fmt: skip


def _data(model, seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed + 7))
    u = jax.random.normal(k1, (Q, model.n_in))
    y = jax.random.normal(k2, (Q, model.n_out))
    return u, y


configs = st.sampled_from(CONFIGS)
seeds = st.integers(0, 2**16)


@settings(max_examples=10, deadline=None)
@given(cfg=configs, seed=seeds)
def test_drn_shapes_and_first_steps(cfg, seed):
    model = _model(cfg, seed)
    u, y = _data(model, seed)
    want = (Q,) if model.n_out == 1 else (Q, model.n_out)
    par = model(u)
    ser = model(u, y=y, mode="series-parallel")
    assert par.shape == ser.shape == want
    # Before the smallest feedback delay, both modes feed back only the (zero) initial history.
    # (To rounding: the closed loop adds b1 in another order than `cell`.)
    first = min(model.feedback_delays)
    np.testing.assert_allclose(par[:first], ser[:first], rtol=1e-13, atol=1e-15)
    # Teacher forcing with the network's own outputs is the closed loop.
    np.testing.assert_allclose(model(u, y=par, mode="series-parallel"), par, rtol=1e-12)


@settings(max_examples=10, deadline=None)
@given(cfg=configs, seed=seeds, t0=st.integers(0, Q - 1))
def test_drn_causal_and_deterministic(cfg, seed, t0):
    model = _model(cfg, seed)
    u, _ = _data(model, seed)
    zero = jnp.zeros_like(u)
    np.testing.assert_array_equal(np.asarray(model(zero)), np.asarray(model(zero)))
    # Changing the input from t0 on leaves earlier outputs untouched, and at t0 a change only
    # reaches the output through a zero input delay.
    bumped = np.asarray(model(u.at[t0:].add(1.0)))
    base = np.asarray(model(u))
    np.testing.assert_array_equal(bumped[:t0], base[:t0])
    lag = min(model.input_delays)
    np.testing.assert_array_equal(bumped[: t0 + lag], base[: t0 + lag])


@settings(max_examples=10, deadline=None)
@given(cfg=configs, seed=seeds)
def test_rtrl_equals_bptt(cfg, seed):
    model = _model(cfg, seed)
    u, y = _data(model, seed)
    f_r, g_r = jaxdrn.loss_and_grad(model, u, y, gradient="rtrl")
    f_b, g_b = jaxdrn.loss_and_grad(model, u, y, gradient="bptt")
    np.testing.assert_allclose(f_r, f_b, rtol=1e-12)
    np.testing.assert_allclose(flat(g_r), flat(g_b), rtol=1e-9, atol=1e-11)
