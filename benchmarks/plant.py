"""Plant benchmark: simulated robot-samples per second for batches of payload variants, vs MuJoCo.

jaxdrn: `jax.jit(jax.vmap(simulate))` over B payload variants (B = 1, 64, 4096), Q samples of
dt = 10 ms each, 10 RK4 substeps (1 ms internal step), the default servo (`PDServo()`, kd = 0:
a P servo) + saturating amplifier + L = 0 motor model (eq. 8), compiled first, then the median
of several `block_until_ready` timings. Two plant variants are timed: with the default M_u
(payload variation, Coulomb friction, disturbance) and without (the one MuJoCo can express
exactly).

MuJoCo: an MJCF of the same two links (masses, centres of mass, centroidal inertias, payload),
hinge `armature` = n^2 J_a, joint `damping` = n^2 K_t K_b / R + n^2 B_m + B_d, and one actuator per
joint with gear n K_t / R whose scalar force is the PD voltage `kp (ref - theta) - kd dtheta`,
clamped to +-10 V by `forcerange`: with L = 0 this *is* eq. (8) with that servo and no M_u.
Integrator RK4 at 1 ms, `mj_step(nstep=10)` per sample from Python, robots stepped one after
another (serial, one thread). The trajectories of both are compared (max |theta| difference),
so the ratio is between the same simulation.

    python benchmarks/plant.py [--quick] [--out benchmarks/results/plant.json]
"""

from __future__ import annotations

import time

import _common as C
import jax
import jax.numpy as jnp
import numpy as np

import jaxdrn

DT, SUBSTEPS = 0.01, 10


def _jaxdrn_runner(robot, u, servo):
    f = lambda m: (
        jaxdrn.simulate(
            jaxdrn.with_payload(robot, m), u, dt=DT, servo=servo, substeps=SUBSTEPS
        ).theta
    )
    return jax.jit(jax.vmap(f))


def _mjcf(robot, servo, mT):
    arm, mo = robot.arm, robot.motors
    f = lambda x: float(np.asarray(x).ravel()[0])
    g = lambda x, j: float(np.asarray(x)[j])
    gear = [g(mo.n * mo.K_t / mo.R, j) for j in range(2)]
    damping = [g(mo.back_emf_damping() + mo.reflected_damping() + robot.B_d, j) for j in range(2)]
    armature = [g(mo.reflected_inertia(), j) for j in range(2)]
    kp, kd, scale = servo.kp, servo.kd, f(servo.ref_scale)
    J1, J2 = f(arm.J1), f(arm.J2)
    tiny = 1e-9
    payload = (
        f'<body pos="{f(arm.l2)} 0 0"><inertial pos="0 0 0" mass="{mT}" '
        f'diaginertia="{tiny} {tiny} {tiny}"/></body>'
        if mT > 0
        else ""
    )
    # Hinge axes along -y so that positive angles lift the links (angles from the horizontal x).
    # MuJoCo's actuator length and velocity are gear * q and gear * dq, hence biasprm / gear.
    joint = [
        f'type="hinge" axis="0 -1 0" damping="{damping[j]}" armature="{armature[j]}"'
        for j in range(2)
    ]
    act = [
        f'gear="{gear[j]}" gainprm="{g(kp, j) * scale}" biastype="affine" '
        f'biasprm="0 {-g(kp, j) / gear[j]} {-g(kd, j) / gear[j]}" '
        'forcelimited="true" forcerange="-10 10"'
        for j in range(2)
    ]
    return f"""
<mujoco>
  <option timestep="{DT / SUBSTEPS}" integrator="RK4" gravity="0 0 {-f(arm.g)}"/>
  <worldbody>
    <body name="link1">
      <joint name="j1" {joint[0]}/>
      <inertial pos="{f(arm.a1)} 0 0" mass="{f(arm.m1)}" diaginertia="{J1} {J1} {J1}"/>
      <body name="link2" pos="{f(arm.l1)} 0 0">
        <joint name="j2" {joint[1]}/>
        <inertial pos="{f(arm.a2)} 0 0" mass="{f(arm.m2)}" diaginertia="{J2} {J2} {J2}"/>
        {payload}
      </body>
    </body>
  </worldbody>
  <actuator>
    <general joint="j1" {act[0]}/>
    <general joint="j2" {act[1]}/>
  </actuator>
</mujoco>"""


def _mujoco_run(mujoco, models, u):
    out = np.empty((len(models), u.shape[0], 2))
    for b, (m, d) in enumerate(models):
        mujoco.mj_resetData(m, d)
        for k in range(u.shape[0]):
            d.ctrl[:] = u[k]
            mujoco.mj_step(m, d, nstep=SUBSTEPS)
            out[b, k] = d.qpos
    return out


def main(argv=None):
    """Run the benchmark and write its JSON (see the module docstring)."""
    args = C.parse_args(__doc__.splitlines()[0], argv)
    q = 100 if args.quick else 1000
    batches = [1, 64, 512] if args.quick else [1, 64, 4096]
    repeats = 3 if args.quick else 5
    servo = jaxdrn.PDServo()
    u = jaxdrn.aprbs(0, q, amplitude=9.0, hold_min=10, hold_max=40, channels=2)
    rows = []
    for label, robot in (
        ("jaxdrn, default M_u", jaxdrn.default_robot()),
        ("jaxdrn, no M_u", jaxdrn.default_robot(uncertainty=False)),
    ):
        run = _jaxdrn_runner(robot, u, servo)
        for b in batches:
            payloads = jnp.linspace(0.0, 2.0, b)
            t0 = time.perf_counter()
            jax.block_until_ready(run(payloads))
            first = time.perf_counter() - t0
            t = C.time_median(
                lambda run=run, p=payloads: run(p), repeats=repeats, warmup=0, max_seconds=60
            )
            rate = b * q / t["median_s"]
            rows.append(
                dict(
                    simulator=label,
                    batch=b,
                    samples=q,
                    median_s=t["median_s"],
                    first_call_s=first,
                    robot_samples_per_s=rate,
                )
            )
            print(f"{label:22s} B={b:5d}  {rate:12.4g} robot-samples/s  ({t['median_s']:.4g} s)")

    result = {"quick": bool(args.quick), "dt": DT, "substeps": SUBSTEPS, "rows": rows}
    try:
        import mujoco
    except ImportError:
        mujoco = None
        result["mujoco"] = "not installed"
    if mujoco is not None:
        robot = jaxdrn.default_robot(uncertainty=False)
        un = np.asarray(u)
        # Agreement check on three payloads.
        check = [0.0, 1.0, 2.0]
        models = []
        for mT in check:
            m = mujoco.MjModel.from_xml_string(_mjcf(robot, servo, mT))
            models.append((m, mujoco.MjData(m)))
        mj = _mujoco_run(mujoco, models, un)
        jx = np.asarray(_jaxdrn_runner(robot, u, servo)(jnp.asarray(check)))
        result["max_abs_theta_difference_rad"] = float(np.max(np.abs(mj - jx)))
        print(
            f"MuJoCo vs jaxdrn (no M_u), max |theta| difference: "
            f"{result['max_abs_theta_difference_rad']:.3g} rad"
        )
        mj_batches = [1, 64] if not args.quick else [1, 16]
        mj_rates = {}
        for b in mj_batches:
            models = []
            for mT in np.linspace(0.0, 2.0, b):
                m = mujoco.MjModel.from_xml_string(_mjcf(robot, servo, float(mT)))
                models.append((m, mujoco.MjData(m)))
            t = C.time_median(
                lambda models=models: _mujoco_run(mujoco, models, un),
                repeats=repeats,
                warmup=1,
                max_seconds=60,
            )
            mj_rates[b] = b * q / t["median_s"]
            rows.append(
                dict(
                    simulator="MuJoCo (serial, same model, no M_u)",
                    batch=b,
                    samples=q,
                    median_s=t["median_s"],
                    robot_samples_per_s=mj_rates[b],
                )
            )
            print(f"{'MuJoCo serial':22s} B={b:5d}  {mj_rates[b]:12.4g} robot-samples/s")
        # MuJoCo steps robots one after another, so its rate at larger B is that of its largest
        # measured batch; the ratio uses it.
        best_mj = mj_rates[max(mj_batches)]
        ratios = {}
        for r in rows:
            if r["simulator"] == "jaxdrn, no M_u":
                ratios[str(r["batch"])] = (
                    r["robot_samples_per_s"] / best_mj
                    if r["batch"] > 1
                    else r["robot_samples_per_s"] / mj_rates[1]
                )
        result["ratio_jaxdrn_no_Mu_over_mujoco"] = ratios
        result["mujoco_note"] = (
            "MuJoCo serial rate at B=1 compares with jaxdrn B=1; at larger B with MuJoCo's "
            f"B={max(mj_batches)} rate (serial: it does not grow with B)."
        )
        print(
            "ratio jaxdrn/MuJoCo (same model, no M_u):", {k: round(v, 3) for k, v in ratios.items()}
        )
    result["summary"] = {
        f"{r['simulator']} B={r['batch']} [robot-samples/s]": r["robot_samples_per_s"] for r in rows
    }
    C.write_json("plant", result, args.out)
    print(markdown(result))
    return result


def markdown(result: dict) -> str:
    """The plant section of RESULTS.md: one table row per simulator and batch."""
    lines = [
        "| simulator | batch B | samples Q | median s | robot-samples/s |",
        "|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['simulator']} | {r['batch']} | {r['samples']} | {r['median_s']:.4g} | "
            f"{r['robot_samples_per_s']:.4g} |"
        )
    if "ratio_jaxdrn_no_Mu_over_mujoco" in result:
        lines.append("")
        lines.append(
            "jaxdrn / MuJoCo (same model without M_u): "
            + ", ".join(
                f"B={k}: {v:.3g}x" for k, v in result["ratio_jaxdrn_no_Mu_over_mujoco"].items()
            )
        )
        lines.append(
            f"Max |theta| difference between the two: "
            f"{result['max_abs_theta_difference_rad']:.3g} rad. {result['mujoco_note']}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
