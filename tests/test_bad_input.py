"""Bad input at every public entry point: the exception type and a message naming the argument.

One case per row (issue 6). Each case raises before anything is compiled, so the file stays fast.
The last tests show that the checks, skipped for tracers, leave `jit` and `vmap` working.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdrn
from jaxdrn import (
    DRN,
    ArmParams,
    CoulombFriction,
    DisturbanceTorque,
    MotorParams,
    PayloadVariation,
    PDServo,
    Robot,
    SumOf,
    UserTerm,
)

KEY = jax.random.PRNGKey(0)
ARM = ArmParams()
ROBOT = jaxdrn.default_robot()
Z2 = jnp.zeros(2)
NAN2 = jnp.array([0.0, jnp.nan])
M = DRN(3, key=KEY)
MS = jaxdrn.init_ensemble(jax.random.split(KEY, 2), 3)
U = np.linspace(-1.0, 1.0, 20)
Y = np.sin(U)


def _with(x, index, value):
    x = np.array(x, dtype=float)
    x[index] = value
    return x


def _file(tmp_path, name, blob):
    path = tmp_path / name
    path.write_bytes(blob)
    return path


# (id, call, exception, pattern the message must contain: it names the argument)
# fmt: off
CASES = [
    # --- arm (eq. 6) ---
    ("mass_matrix-theta-shape", lambda: jaxdrn.mass_matrix(ARM, jnp.zeros(3)), ValueError,
     "`theta`"),
    ("mass_matrix-theta-scalar", lambda: jaxdrn.mass_matrix(ARM, 0.0), ValueError, "`theta`"),
    ("mass_matrix-theta-nan", lambda: jaxdrn.mass_matrix(ARM, NAN2), ValueError,
     r"theta\[1\] is NaN"),
    ("mass_matrix-arm-type", lambda: jaxdrn.mass_matrix("arm", Z2), TypeError, "`arm`"),
    ("coriolis-dtheta-shape", lambda: jaxdrn.coriolis(ARM, Z2, jnp.zeros(3)), ValueError,
     "`dtheta`"),
    ("coriolis-dtheta-nan", lambda: jaxdrn.coriolis(ARM, Z2, NAN2), ValueError, r"dtheta\[1\]"),
    ("gravity-theta-shape", lambda: jaxdrn.gravity(ARM, jnp.zeros(1)), ValueError, "`theta`"),
    ("gravity-theta-inf", lambda: jaxdrn.gravity(ARM, jnp.array([0.0, jnp.inf])), ValueError,
     r"theta\[1\] is \+inf"),
    ("forward_dynamics-M-shape", lambda: jaxdrn.forward_dynamics(ARM, Z2, Z2, jnp.zeros(3)),
     ValueError, "`M`"),
    ("forward_dynamics-M-nan", lambda: jaxdrn.forward_dynamics(ARM, Z2, Z2, NAN2), ValueError,
     r"M\[1\] is NaN"),
    ("ArmParams-m1-zero", lambda: ArmParams(m1=0.0), ValueError, "`m1`"),
    ("ArmParams-g-nan", lambda: ArmParams(g=float("nan")), ValueError, "g is NaN"),
    ("ArmParams-mT-negative", lambda: ArmParams(mT=-1.0), ValueError, "`mT`"),
    ("with_payload-negative", lambda: jaxdrn.with_payload(ROBOT, -1.0), ValueError, "`mT`"),
    ("with_payload-nan", lambda: jaxdrn.with_payload(ARM, float("nan")), ValueError, "mT is NaN"),
    ("with_payload-tree-type", lambda: jaxdrn.with_payload("robot", 1.0), TypeError, "`tree`"),
    # --- motors, robot (eqs. 1-5, 8) ---
    ("MotorParams-R-shape", lambda: MotorParams(R=(1.0, 2.0, 3.0)), ValueError, "`R`"),
    ("MotorParams-R-nan", lambda: MotorParams(R=float("nan")), ValueError, r"R\[0\] is NaN"),
    ("MotorParams-n-zero", lambda: MotorParams(n=0.0), ValueError, "`n`"),
    ("MotorParams-L-negative", lambda: MotorParams(L=-1.0), ValueError, "`L`"),
    ("Robot-arm-type", lambda: Robot(arm="arm"), TypeError, "`arm`"),
    ("Robot-B_d-negative", lambda: Robot(B_d=-1.0), ValueError, "`B_d`"),
    ("Robot-B_d-shape", lambda: Robot(B_d=(1.0, 2.0, 3.0)), ValueError, "`B_d`"),
    ("Robot-uncertainty-type", lambda: Robot(uncertainty=lambda *a: 0.0), TypeError,
     "`uncertainty`"),
    ("Robot-inductance-L-zero", lambda: Robot(motors=MotorParams(L=0.0), inductance=True),
     ValueError, "`L`"),
    ("default_robot-mT-nan", lambda: jaxdrn.default_robot(mT=float("nan")), ValueError, "mT"),
    ("joint_acceleration-robot-type", lambda: jaxdrn.joint_acceleration(ARM, Z2, Z2, Z2, 0.0),
     TypeError, "`robot`"),
    ("joint_acceleration-current-shape",
     lambda: jaxdrn.joint_acceleration(ROBOT, Z2, Z2, jnp.zeros(3), 0.0), ValueError, "`current`"),
    ("joint_acceleration-current-nan", lambda: jaxdrn.joint_acceleration(ROBOT, Z2, Z2, NAN2, 0.0),
     ValueError, r"current\[1\] is NaN"),
    ("inverse_dynamics-robot-type", lambda: jaxdrn.inverse_dynamics(ARM, Z2, Z2, Z2), TypeError,
     "`robot`"),
    ("inverse_dynamics-ddtheta-shape", lambda: jaxdrn.inverse_dynamics(ROBOT, Z2, Z2, Z2[:1]),
     ValueError, "`ddtheta`"),
    ("inverse_dynamics-t-nan", lambda: jaxdrn.inverse_dynamics(ROBOT, Z2, Z2, Z2, float("nan")),
     ValueError, "t is NaN"),
    # --- uncertainty terms M_u ---
    ("CoulombFriction-v_eps-zero", lambda: CoulombFriction(v_eps=0.0), ValueError, "`v_eps`"),
    ("CoulombFriction-Fc-nan", lambda: CoulombFriction(Fc=float("nan")), ValueError, "Fc is NaN"),
    ("CoulombFriction-Fc-shape", lambda: CoulombFriction(Fc=(1.0, 2.0, 3.0)), ValueError, "`Fc`"),
    ("PayloadVariation-period-zero", lambda: PayloadVariation(period=0.0), ValueError, "`period`"),
    ("PayloadVariation-delta-negative", lambda: PayloadVariation(delta_mass=-1.0), ValueError,
     "`delta_mass`"),
    ("DisturbanceTorque-shape", lambda: DisturbanceTorque(amplitude=(1.0, 2.0, 3.0)), ValueError,
     "`amplitude`"),
    ("DisturbanceTorque-mismatch",
     lambda: DisturbanceTorque(amplitude=np.ones((3, 2)), frequency=(0.1, 0.2)), ValueError,
     "frequency"),
    ("DisturbanceTorque-nan", lambda: DisturbanceTorque(frequency=(float("nan"), 0.1)), ValueError,
     r"frequency\[0\] is NaN"),
    ("UserTerm-fn-type", lambda: UserTerm(3), TypeError, "`fn`"),
    ("UserTerm-output-shape",
     lambda: jaxdrn.simulate(Robot(uncertainty=UserTerm(lambda *a: jnp.zeros(3))), np.zeros((3, 2)),
                             dt=0.01),
     ValueError, "`uncertainty`"),
    ("SumOf-term-type", lambda: SumOf((CoulombFriction(), 3)), TypeError, r"`terms\[1\]`"),
    ("add-non-term", lambda: CoulombFriction() + "friction", TypeError, r"`terms\[1\]`"),
    # --- simulate ---
    ("simulate-robot-type", lambda: jaxdrn.simulate(ARM, np.zeros((5, 2)), dt=0.01), TypeError,
     "`robot`"),
    ("simulate-u-shape", lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 3)), dt=0.01), ValueError,
     "`u`"),
    ("simulate-u-empty", lambda: jaxdrn.simulate(ROBOT, np.zeros((0, 2)), dt=0.01), ValueError,
     "`u` is empty"),
    ("simulate-u-nan", lambda: jaxdrn.simulate(ROBOT, _with(np.zeros((20, 2)), (17, 1), np.nan),
                                               dt=0.01), ValueError, r"u\[17, 1\] is NaN"),
    ("simulate-dt-zero", lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=0.0), ValueError,
     "`dt`"),
    ("simulate-dt-type", lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt="10ms"), TypeError,
     "`dt`"),
    ("simulate-dt-none", lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=None), TypeError,
     "`dt`"),
    ("simulate-substeps-zero",
     lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=0.01, substeps=0), ValueError,
     "`substeps`"),
    ("simulate-substeps-float",
     lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=0.01, substeps=2.5), TypeError,
     "`substeps`"),
    ("simulate-t0-nan", lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=0.01, t0=np.nan),
     ValueError, "t0 is NaN"),
    ("simulate-x0-shape",
     lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=0.01, x0=np.zeros(6)), ValueError,
     "`x0`"),
    ("simulate-x0-nan", lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=0.01,
                                                x0=_with(np.zeros(4), 2, np.nan)), ValueError,
     r"x0\[2\] is NaN"),
    ("simulate-servo-type", lambda: jaxdrn.simulate(ROBOT, np.zeros((5, 2)), dt=0.01, servo=3),
     TypeError, "`servo`"),
    # --- signals ---
    ("aprbs-n-zero", lambda: jaxdrn.aprbs(0, 0), ValueError, "`n_samples`"),
    ("aprbs-n-float", lambda: jaxdrn.aprbs(0, 2.5), TypeError, "`n_samples`"),
    ("aprbs-amplitude-nan", lambda: jaxdrn.aprbs(0, 10, amplitude=np.nan), ValueError,
     "amplitude is NaN"),
    ("aprbs-channels-zero", lambda: jaxdrn.aprbs(0, 10, channels=0), ValueError, "`channels`"),
    ("aprbs-hold-order", lambda: jaxdrn.aprbs(0, 10, hold_min=5, hold_max=2), ValueError,
     "`hold_max`"),
    ("aprbs-key-str", lambda: jaxdrn.aprbs("seed", 10), TypeError, "`key`"),
    ("aprbs-key-float", lambda: jaxdrn.aprbs(1.5, 10), TypeError, "`key`"),
    ("random_steps-hold-zero", lambda: jaxdrn.random_steps(0, 10, hold=0), ValueError, "`hold`"),
    ("random_steps-key-none", lambda: jaxdrn.random_steps(None, 10), TypeError, "`key`"),
    ("multisine-dt-zero", lambda: jaxdrn.multisine(0, 10, dt=0.0), ValueError, "`dt`"),
    ("multisine-band", lambda: jaxdrn.multisine(0, 10, dt=0.1, f_min=1.0, f_max=0.5), ValueError,
     "`f_max`"),
    ("multisine-n_freqs-zero", lambda: jaxdrn.multisine(0, 10, dt=0.1, n_freqs=0), ValueError,
     "`n_freqs`"),
    ("chirp-dt-none", lambda: jaxdrn.chirp(10, dt=None), TypeError, "`dt`"),
    ("chirp-f0-negative", lambda: jaxdrn.chirp(10, dt=0.1, f0=-1.0), ValueError, "`f0`"),
    ("chirp-phase-nan", lambda: jaxdrn.chirp(10, dt=0.1, phase=np.nan), ValueError,
     "phase is NaN"),
    # --- experiment ---
    ("PDServo-kp-zero", lambda: PDServo(kp=0.0), ValueError, "`kp`"),
    ("PDServo-kd-negative", lambda: PDServo(kd=-1.0), ValueError, "`kd`"),
    ("PDServo-kp-shape", lambda: PDServo(kp=(1.0, 2.0, 3.0)), ValueError, "`kp`"),
    ("home_command-robot-type", lambda: jaxdrn.home_command(ARM, None), TypeError, "`robot`"),
    ("home_command-servo-type", lambda: jaxdrn.home_command(ROBOT, 3), TypeError, "`servo`"),
    ("make_signal-name", lambda: jaxdrn.make_signal("saw", 0, 10, dt=0.1, amplitude=1.0,
                                                    hold_min=1, hold_max=2), ValueError,
     "`signal`"),
    ("make_signal-dt-zero", lambda: jaxdrn.make_signal("chirp", 0, 10, dt=0.0, amplitude=1.0,
                                                       hold_min=1, hold_max=2), ValueError, "`dt`"),
    ("make_signal-hold-zero", lambda: jaxdrn.make_signal("chirp", 0, 10, dt=0.1, amplitude=1.0,
                                                         hold_min=0, hold_max=2), ValueError,
     "`hold_min`"),
    ("make_dataset-robot-type", lambda: jaxdrn.make_dataset(ARM), TypeError, "`robot`"),
    ("make_dataset-servo-type", lambda: jaxdrn.make_dataset(servo="pd"), TypeError, "`servo`"),
    ("make_dataset-mode", lambda: jaxdrn.make_dataset(mode="closed"), ValueError, "`mode`"),
    ("make_dataset-on_violation", lambda: jaxdrn.make_dataset(on_violation="warn"), ValueError,
     "`on_violation`"),
    ("make_dataset-n_train-zero", lambda: jaxdrn.make_dataset(n_train=0), ValueError, "`n_train`"),
    ("make_dataset-n_val-float", lambda: jaxdrn.make_dataset(n_val=10.5), TypeError, "`n_val`"),
    ("make_dataset-settle-negative", lambda: jaxdrn.make_dataset(settle=-1), ValueError,
     "`settle`"),
    ("make_dataset-dt-nan", lambda: jaxdrn.make_dataset(dt=np.nan), ValueError, "dt is NaN"),
    ("make_dataset-amplitude-high", lambda: jaxdrn.make_dataset(amplitude=12.0), ValueError,
     "`amplitude`"),
    ("make_dataset-amplitude-type", lambda: jaxdrn.make_dataset(amplitude="9 V"), TypeError,
     "`amplitude`"),
    ("make_dataset-hold-zero", lambda: jaxdrn.make_dataset(n_train=10, n_val=10, hold_min=0),
     ValueError, "`hold_min`"),
    ("make_dataset-key-str", lambda: jaxdrn.make_dataset(key="zero"), TypeError, "`key`"),
    ("make_dataset-signal-nan",
     lambda: jaxdrn.make_dataset(
         n_train=20, train_signal=_with(np.zeros((20, 2)), (17, 0), np.nan)
     ),
     ValueError, r"train_signal\[17, 0\] is NaN"),
    ("make_dataset-signal-length",
     lambda: jaxdrn.make_dataset(n_val=10, val_signal=np.zeros((9, 2))), ValueError,
     "`val_signal`"),
    ("make_dataset-signal-range",
     lambda: jaxdrn.make_dataset(n_train=10, train_signal=np.full((10, 2), 11.0)), ValueError,
     "`train_signal`"),
    ("make_dataset-payloads-negative", lambda: jaxdrn.make_dataset(payloads=[0.0, -1.0]),
     ValueError, "`payloads`"),
    ("make_dataset-payloads-nan", lambda: jaxdrn.make_dataset(payloads=[0.0, np.nan]), ValueError,
     r"payloads\[1\] is NaN"),
    ("make_dataset-payloads-empty", lambda: jaxdrn.make_dataset(payloads=[]), ValueError,
     "`payloads` is empty"),
    ("make_dataset-substeps-zero", lambda: jaxdrn.make_dataset(n_train=5, n_val=5, substeps=0),
     ValueError, "`substeps`"),
    # --- the DRN (eqs. 9-11) ---
    ("DRN-key-none", lambda: DRN(3, key=None), TypeError, "`key`"),
    ("DRN-hidden-zero", lambda: DRN(0, key=KEY), ValueError, "`hidden`"),
    ("DRN-hidden-float", lambda: DRN(2.5, key=KEY), TypeError, "`hidden`"),
    ("DRN-n_in-zero", lambda: DRN(3, key=KEY, n_in=0), ValueError, "`n_in`"),
    ("DRN-n_out-zero", lambda: DRN(3, key=KEY, n_out=0), ValueError, "`n_out`"),
    ("DRN-input_delays-empty", lambda: DRN(3, key=KEY, input_delays=()), ValueError,
     "`input_delays`"),
    ("DRN-input_delays-float", lambda: DRN(3, key=KEY, input_delays=(0.5, 1)), TypeError,
     "`input_delays`"),
    ("DRN-input_delays-str", lambda: DRN(3, key=KEY, input_delays="01"), TypeError,
     "`input_delays`"),
    ("DRN-feedback_delays-zero", lambda: DRN(3, key=KEY, feedback_delays=(0, 1)), ValueError,
     "`feedback_delays`"),
    ("DRN-feedback_delays-repeated", lambda: DRN(3, key=KEY, feedback_delays=(1, 1)), ValueError,
     "`feedback_delays`"),
    ("DRN-scaling-single", lambda: DRN(3, key=KEY, input_scaling=(0.0,)), ValueError,
     "`input_scaling`"),
    ("DRN-scaling-length", lambda: DRN(3, key=KEY, n_in=2, input_scaling=([0.0] * 3, 1.0)),
     ValueError, "`input_scaling`"),
    ("DRN-scaling-nan", lambda: DRN(3, key=KEY, output_scaling=(np.nan, 1.0)), ValueError,
     "output_scaling"),
    ("DRN-scaling-zero", lambda: DRN(3, key=KEY, output_scaling=(0.0, 0.0)), ValueError,
     "output_scaling"),
    ("DRN-dtype-int", lambda: DRN(3, key=KEY, dtype=jnp.int32), ValueError, "`dtype`"),
    ("DRN-dtype-unknown", lambda: DRN(3, key=KEY, dtype="float99"), TypeError, "`dtype`"),
    ("DRN-call-u-nan", lambda: M(_with(U, 17, np.nan)), ValueError, r"u\[17, 0\] is NaN"),
    ("DRN-call-u-shape", lambda: M(np.zeros((10, 2))), ValueError, "`u`"),
    ("DRN-call-u-empty", lambda: M(np.zeros(0)), ValueError, "`u` is empty"),
    ("DRN-call-u-type", lambda: M("signal"), TypeError, "`u`"),
    ("DRN-call-u-none", lambda: M(None), TypeError, "`u`"),
    ("DRN-call-mode", lambda: M(U, mode="closed"), ValueError, "`mode`"),
    ("DRN-call-u_init-shape", lambda: M(U, u_init=np.zeros(3)), ValueError, "`u_init`"),
    ("DRN-call-y_init-nan", lambda: M(U, y_init=np.array([0.0, np.nan])), ValueError,
     r"y_init\[1, 0\] is NaN"),
    ("DRN-call-y-missing", lambda: M(U, mode="series-parallel"), ValueError, "`y`"),
    ("DRN-call-y-length", lambda: M(U, y=Y[:-1], mode="series-parallel"), ValueError, "`y`"),
    ("paper_drn-which", lambda: jaxdrn.paper_drn(3), ValueError, "`which`"),
    # --- derivatives ---
    ("loss_and_grad-model-type", lambda: jaxdrn.loss_and_grad("net", U, Y), TypeError, "`model`"),
    ("loss_and_grad-model-batched", lambda: jaxdrn.loss_and_grad(MS, U, Y), TypeError, "`model`"),
    ("loss_and_grad-method", lambda: jaxdrn.loss_and_grad(M, U, Y, method="fd"), ValueError,
     "`method`"),
    ("loss_and_grad-length", lambda: jaxdrn.loss_and_grad(M, U, Y[:-1]), ValueError, "`y`"),
    ("loss_and_grad-empty", lambda: jaxdrn.loss_and_grad(M, U[:0], Y[:0]), ValueError,
     "`u` is empty"),
    ("loss_and_grad-y-inf", lambda: jaxdrn.loss_and_grad(M, U, _with(Y, 3, np.inf)), ValueError,
     r"y\[3, 0\] is \+inf"),
    ("loss_and_grad-u_init-nan", lambda: jaxdrn.loss_and_grad(M, U, Y, u_init=np.array([np.nan])),
     ValueError, r"u_init\[0\] is NaN"),
    ("loss_and_grad-list-mixed", lambda: jaxdrn.loss_and_grad(M, [U], Y), TypeError, "`u`"),
    ("loss_and_grad-list-empty", lambda: jaxdrn.loss_and_grad(M, [], []), ValueError, "`u`"),
    ("loss_and_grad-list-count", lambda: jaxdrn.loss_and_grad(M, [U, U], [Y]), ValueError, "`y`"),
    ("loss_and_grad-list-nan", lambda: jaxdrn.loss_and_grad(M, [U, _with(U, 4, np.nan)], [Y, Y]),
     ValueError, r"u\[1\]\[4"),
    ("jacobian-model-type", lambda: jaxdrn.jacobian("net", U), TypeError, "`model`"),
    ("jacobian-sensitivity", lambda: jaxdrn.jacobian(M, U, sensitivity="fd"), ValueError,
     "`sensitivity`"),
    ("jacobian-y_init-nan", lambda: jaxdrn.jacobian(M, U, y_init=np.array([np.nan, 0.0])),
     ValueError, r"y_init\[0\] is NaN"),
    ("ensemble_loss_and_grad-single", lambda: jaxdrn.ensemble_loss_and_grad(M, U, Y), TypeError,
     "`models`"),
    ("ensemble_loss_and_grad-block", lambda: jaxdrn.ensemble_loss_and_grad(MS, U, Y, block=0),
     ValueError, "`block`"),
    ("ensemble_loss_and_grad-nan",
     lambda: jaxdrn.ensemble_loss_and_grad(MS, _with(U, 0, np.nan), Y), ValueError,
     r"u\[0, 0\] is NaN"),
    # --- training ---
    ("fit-model-type", lambda: jaxdrn.fit("net", U, Y), TypeError, "`model`"),
    ("fit-model-batched", lambda: jaxdrn.fit(MS, U, Y), TypeError, "`model`"),
    ("fit-method", lambda: jaxdrn.fit(M, U, Y, method="sgd"), ValueError, "`method`"),
    ("fit-gradient", lambda: jaxdrn.fit(M, U, Y, gradient="fd"), ValueError, "`gradient`"),
    ("fit-epochs-zero", lambda: jaxdrn.fit(M, U, Y, epochs=0), ValueError, "`epochs`"),
    ("fit-epochs-bool", lambda: jaxdrn.fit(M, U, Y, epochs=True), TypeError, "`epochs`"),
    ("fit-learning_rate-type", lambda: jaxdrn.fit(M, U, Y, learning_rate="fast"), TypeError,
     "`learning_rate`"),
    ("fit-mu-zero", lambda: jaxdrn.fit(M, U, Y, mu=0.0), ValueError, "`mu`"),
    ("fit-mu_max-nan", lambda: jaxdrn.fit(M, U, Y, mu_max=np.nan), ValueError, "mu_max is NaN"),
    ("fit-goal-negative", lambda: jaxdrn.fit(M, U, Y, goal=-1.0), ValueError, "`goal`"),
    ("fit-max_fail-zero", lambda: jaxdrn.fit(M, U, Y, max_fail=0), ValueError, "`max_fail`"),
    ("fit-chunk-zero", lambda: jaxdrn.fit(M, U, Y, chunk=0), ValueError, "`chunk`"),
    ("fit-checkpoint_every-zero", lambda: jaxdrn.fit(M, U, Y, checkpoint_every=0), ValueError,
     "`checkpoint_every`"),
    ("fit-length", lambda: jaxdrn.fit(M, U, Y[:-3]), ValueError, "`y`"),
    ("fit-u-nan", lambda: jaxdrn.fit(M, _with(U, 17, np.nan), Y), ValueError, r"u\[17, 0\] is NaN"),
    ("fit-validation-type", lambda: jaxdrn.fit(M, U, Y, validation=U), TypeError, "`validation`"),
    ("fit-validation-nan", lambda: jaxdrn.fit(M, U, Y, validation=(U, _with(Y, 5, np.nan))),
     ValueError, r"validation y\[5, 0\] is NaN"),
    ("fit-checkpoint-folder", lambda: jaxdrn.fit(M, U, Y, checkpoint="/nonexistent/run.ckpt"),
     FileNotFoundError, "`checkpoint`"),
    ("fit_ensemble-checkpoint-folder",
     lambda: jaxdrn.fit_ensemble(MS, U, Y, checkpoint="/nonexistent/run.ckpt"), FileNotFoundError,
     "`checkpoint`"),
    ("fit-resume-missing", lambda: jaxdrn.fit(M, U, Y, resume="/nonexistent/run.ckpt"),
     FileNotFoundError, "`path`"),
    ("init_ensemble-keys-empty", lambda: jaxdrn.init_ensemble(jnp.zeros((0, 2), jnp.uint32)),
     ValueError, "`keys`"),
    ("init_ensemble-keys-int", lambda: jaxdrn.init_ensemble(3), ValueError, "`keys`"),
    ("init_ensemble-hidden-zero", lambda: jaxdrn.init_ensemble(jax.random.split(KEY, 2), 0),
     ValueError, "`hidden`"),
    ("fit_ensemble-single", lambda: jaxdrn.fit_ensemble(M, U, Y), TypeError, "`models`"),
    ("fit_ensemble-empty-list", lambda: jaxdrn.fit_ensemble([], U, Y), TypeError, "`models`"),
    ("fit_ensemble-epochs", lambda: jaxdrn.fit_ensemble(MS, U, Y, epochs=-1), ValueError,
     "`epochs`"),
    ("fit_ensemble-mu", lambda: jaxdrn.fit_ensemble(MS, U, Y, mu=-1.0), ValueError, "`mu`"),
    ("fit_ensemble-u-nan", lambda: jaxdrn.fit_ensemble(MS, _with(U, 2, np.inf), Y), ValueError,
     r"u\[2, 0\] is \+inf"),
    ("fit_ensemble-variants-type", lambda: jaxdrn.fit_ensemble(MS, U, Y, variants=True), TypeError,
     "`u`"),
    ("fit_ensemble-variants-empty", lambda: jaxdrn.fit_ensemble(MS, [], [], variants=True),
     ValueError, "`u`"),
    ("fit_ensemble-variants-validation",
     lambda: jaxdrn.fit_ensemble(MS, [U], [Y], variants=True, validation=(U, Y)), ValueError,
     "`validation`"),
    # --- metrics ---
    ("metrics-shape", lambda: jaxdrn.metrics(Y, Y[:-1]), ValueError, "`y_hat`"),
    ("metrics-nan", lambda: jaxdrn.metrics(_with(Y, 0, np.nan), Y), ValueError,
     r"y\[0, 0\] is NaN"),
    ("metrics-empty", lambda: jaxdrn.metrics(Y[:0], Y[:0]), ValueError, "`y` is empty"),
    ("evaluate-model-type", lambda: jaxdrn.evaluate("net", U, Y), TypeError, "`model`"),
    ("evaluate-mode", lambda: jaxdrn.evaluate(M, U, Y, mode="open"), ValueError, "`mode`"),
    ("evaluate-length", lambda: jaxdrn.evaluate(M, U, Y[:-1]), ValueError, "`y`"),
    ("evaluate-nan", lambda: jaxdrn.evaluate(M, U, _with(Y, 1, np.nan)), ValueError,
     r"y\[1, 0\] is NaN"),
    ("evaluate-experiments", lambda: jaxdrn.evaluate(M, [U], Y), ValueError, "`y`"),
    # --- first_out_of_range ---
    ("first_out_of_range-limit", lambda: jaxdrn.first_out_of_range(U, 0.0), ValueError, "`limit`"),
    ("first_out_of_range-tracer", lambda: jax.jit(lambda x: jaxdrn.first_out_of_range(x, 1.0))(U),
     TypeError, "`x`"),
]
# fmt: on


@pytest.mark.parametrize(("call", "exc", "pattern"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])  # fmt: skip
def test_bad_input(call, exc, pattern):
    with pytest.raises(exc, match=pattern):
        call()


FILE_CASES = [
    # (id, contents, exception, pattern)
    ("empty", b"", ValueError, "not a jaxdrn file"),
    ("foreign", b"PK\x03\x04 a zip archive", ValueError, "not a jaxdrn file"),
    ("magic-only", b"JAXDRN-FILE 1\n", ValueError, "header"),
    ("header-not-json", b"JAXDRN-FILE 1\n{not json\n", ValueError, "header"),
    ("header-list", b"JAXDRN-FILE 1\n[1, 2]\n", ValueError, "header"),
    ("sections-not-list", b'JAXDRN-FILE 1\n{"sections": 3}\n', ValueError, "header"),
    (
        "section-incomplete",
        b'JAXDRN-FILE 1\n{"kind": "model", "sections": [{"name": "model"}]}\n',
        ValueError,
        "header",
    ),
    (
        "wrong-kind",
        b'JAXDRN-FILE 1\n{"kind": "notes", "sections": []}\n',
        ValueError,
        "no jaxdrn model",
    ),
]


@pytest.mark.parametrize(("blob", "exc", "pattern"), [c[1:] for c in FILE_CASES],
                         ids=[c[0] for c in FILE_CASES])  # fmt: skip
def test_bad_file(tmp_path, blob, exc, pattern):
    with pytest.raises(exc, match=pattern):
        jaxdrn.load_model(_file(tmp_path, "bad.jaxdrn", blob))


def test_bad_paths_and_truncated_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="`path`"):
        jaxdrn.load_model(tmp_path / "missing.jaxdrn")
    with pytest.raises(TypeError, match="`path`"):
        jaxdrn.load_model(None)
    with pytest.raises(IsADirectoryError, match="`path`"):
        jaxdrn.load_model(tmp_path)
    with pytest.raises(IsADirectoryError, match="`path`"):
        jaxdrn.save_model(tmp_path, M)
    with pytest.raises(TypeError, match="`path`"):
        jaxdrn.save_model(None, M)
    with pytest.raises(FileNotFoundError, match="`path`"):
        jaxdrn.save_model(tmp_path / "no" / "net.jaxdrn", M)
    with pytest.raises(TypeError, match="`model`"):
        jaxdrn.save_model(tmp_path / "net.jaxdrn", {"w1": 1})
    path = tmp_path / "net.jaxdrn"
    jaxdrn.save_model(path, M)
    blob = path.read_bytes()
    with pytest.raises(ValueError, match="truncated"):
        jaxdrn.load_model(_file(tmp_path, "cut", blob[:-7]))
    flipped = bytearray(blob)
    flipped[-3] ^= 0xFF
    with pytest.raises(ValueError, match="corrupt"):
        jaxdrn.load_model(_file(tmp_path, "flip", bytes(flipped)))
    with pytest.raises(ValueError, match="`resume`"):  # a model file is not a checkpoint
        jaxdrn.fit(M, U, Y, resume=path)


def test_checks_skip_tracers_under_jit_and_vmap():
    # Plant: the shape checks run at trace time, the value checks are skipped for tracers.
    q = jnp.array([[0.1, 0.2], [0.3, -0.4], [1.0, 0.5]])
    H = jax.jit(jax.vmap(lambda t: jaxdrn.mass_matrix(ARM, t)))(q)
    np.testing.assert_allclose(H[1], jaxdrn.mass_matrix(ARM, q[1]), rtol=1e-12)
    G = jax.vmap(lambda m: jaxdrn.gravity(jaxdrn.with_payload(ARM, m), Z2))(jnp.array([0.0, 1.0]))
    assert G.shape == (2, 2) and G[1, 0] > G[0, 0]
    acc = jax.jit(jax.vmap(lambda t: jaxdrn.joint_acceleration(ROBOT, t, Z2, Z2, 0.0)))(q)
    assert acc.shape == (3, 2) and np.isfinite(acc).all()
    volts = jax.jit(lambda t: jaxdrn.inverse_dynamics(ROBOT, t, Z2, Z2))(q[0])
    np.testing.assert_allclose(volts, jaxdrn.inverse_dynamics(ROBOT, q[0], Z2, Z2), rtol=1e-12)
    fric = jax.vmap(lambda v: CoulombFriction(v_eps=v)(ARM, Z2, Z2 + 1.0, Z2, 0.0))(
        jnp.array([0.05, 0.5])
    )
    assert fric.shape == (2, 2)
    # Model and derivatives: u_init, y_init and data traced.
    u = jnp.asarray(U)
    out = jax.jit(lambda a, yi: M(a, y_init=yi))(u, jnp.zeros(2))
    np.testing.assert_allclose(out, M(u), rtol=1e-12)
    f, _ = jax.jit(lambda a, b, ui: jaxdrn.loss_and_grad(M, a, b, u_init=ui))(u, Y, jnp.zeros(1))
    np.testing.assert_allclose(f, jaxdrn.loss_and_grad(M, U, Y)[0], rtol=1e-12)
    fs = jax.vmap(lambda b: jaxdrn.loss_and_grad(M, u, b)[0])(jnp.stack([Y, 2 * Y]))
    assert fs.shape == (2,) and np.isfinite(fs).all()
    sig = jax.jit(lambda a: jaxdrn.chirp(10, dt=0.1, amplitude=a))(2.0)
    assert float(jnp.max(jnp.abs(sig))) <= 2.0
