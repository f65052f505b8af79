"""Grey-box identification of the default robot: physical parameters, then a hybrid physics + DRN.

    python examples/identify_physics.py [--out DIR] [--quick]

1. The main job's data: `jaxdrn.make_dataset()` with its defaults (the default robot with its
   M_u, the P servo (kd = 0), 1000 APRBS training observations, and an APRBS validation record
   that stops training of the DRN and of the hybrid).
2. `fit_physics`: payload, Coulomb friction and motor constants (armature resistance, back-EMF
   constant and rotor inertia, per joint) from the training block, starting 20-60 % away from the
   values of the plant's deterministic part; everything else is the nominal robot.
3. DRN-only: one MIMO DRN (m = 10) on the same block, an ensemble, best member by the validation
   record. 4. The hybrid: the fitted physics with a DRN torque (`HybridModel`), trained by
   `fit_hybrid` on the same block, (a) stopped on the validation record, (b) without
   validation stopping (all epochs, the last weights), and the joint fit: the physical
   parameters and the network trained together by the same engine, (c) stopped on the
   validation record, (d) without validation stopping.
5. Test records, one window of time each after the training and validation records (each settled
   at the home command first): three per input class (APRBS, random steps, multisine, chirp).
   Each model, and the reference (`deterministic_part` of the plant, the practical limit of a
   model driven by the command alone), is run from the record's initial state; FIT per joint.
Writes DIR/physics.json, DIR/physics.md (the table) and DIR/identify_physics.png (the figure).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # LM's normal equations want float64

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxdrn as jd  # noqa: E402

DT, SETTLE = 0.05, 100
CLASSES = ("aprbs", "random_steps", "multisine", "chirp")
WHERE = lambda r: (r.arm.mT, r.motors.R, r.motors.K_b, r.motors.J_a, r.uncertainty.Fc)  # noqa: E731
# the starting guess: each fitted value times these factors (20-60 % away from the truth)
FACTORS = (1.6, (0.7, 1.4), (1.3, 0.8), (1.4, 0.6), 0.6)
COLUMNS = {"physics": "physics", "drn": "DRN", "hybrid": "hybrid", "hybrid_nostop":
           "hybrid, no val. stop", "joint": "joint", "joint_nostop": "joint, no val. stop",
           "reference": "reference"}  # fmt: skip


def test_records(robot, servo, n, per_class, t_start):
    """Three records per class, each in its own time window, settled at the home command."""
    det = jd.deterministic_part(robot)
    home = jnp.broadcast_to(jd.home_command(robot, servo), (SETTLE, 2))
    out, t0 = {}, t_start
    for c, cls in enumerate(CLASSES):
        out[cls] = []
        for i in range(per_class):
            u = jd.make_signal(cls, 1000 + 10 * c + i, n, dt=DT, amplitude=9.0, hold_min=5,
                               hold_max=20)  # fmt: skip
            tr = jd.simulate(robot, jnp.concatenate([home, u]), dt=DT, servo=servo, t0=t0)
            x0 = jnp.concatenate([tr.theta[SETTLE - 1], tr.dtheta[SETTLE - 1]])
            t_rec = t0 + SETTLE * DT
            ref = jd.simulate(det, u, dt=DT, servo=servo, x0=x0, t0=t_rec).theta
            out[cls].append(dict(u=u, y=tr.theta[SETTLE:], x0=x0, t0=t_rec, ref=ref))
            t0 = t_rec + n * DT
    return out


def fit_markdown(table: dict) -> str:
    """The FIT table (records x joints, one column per model and the reference) as Markdown."""
    lines = ["| record | joint | " + " | ".join(COLUMNS.values()) + " |",
             "|---|---|" + "---|" * len(COLUMNS)]  # fmt: skip
    for rec, row in table.items():
        for j in range(2):
            cells = " | ".join(f"{row[m][j]:.1f}" for m in COLUMNS)
            lines.append(f"| {rec} | {j + 1} | {cells} |")
    return "\n".join(lines)


def fit_percent(y, y_hat):
    return [float(v) for v in jd.metrics(y, y_hat)["fit"]]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out")
    p.add_argument("--quick", action="store_true", help="small and fast (for tests)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_test, per_class = (200, 1) if args.quick else (1000, 3)
    n_train = 300 if args.quick else 1000
    timings = {}

    plant, servo = jd.default_robot(), jd.PDServo()
    ds = jd.make_dataset(plant, n_train=n_train, n_val=n_train)
    u_tr, y_tr, u_va, y_va = ds.u_train, ds.y_train, ds.u_val, ds.y_val
    t_val = n_train * DT  # make_dataset's validation record starts there

    # 2. physics-only
    truth = jd.deterministic_part(plant)
    guess_values = tuple(
        jnp.asarray(v) * jnp.asarray(f) for v, f in zip(WHERE(truth), FACTORS, strict=True)
    )
    guess = eqx.tree_at(WHERE, truth, guess_values)
    t = time.perf_counter()
    phys = jd.fit_physics(guess, u_tr, y_tr, dt=DT, where=WHERE, servo=servo,
                          validation=(u_va, y_va, None, t_val))  # fmt: skip
    timings["fit_physics_s"] = time.perf_counter() - t
    print(f"fit_physics: {timings['fit_physics_s']:.1f} s, stop {phys.stop_reason}", flush=True)
    params = {}
    flat = lambda tree: np.concatenate([np.ravel(x) for x in tree])  # noqa: E731
    rows = zip(phys.names, flat(phys.params), flat(phys.std), flat(guess_values),
               flat(WHERE(truth)), strict=True)  # fmt: skip
    for name, v, s, g, tv in rows:
        params[name] = dict(start=float(g), fitted=float(v), std=float(s), deterministic=float(tv))
        print(f"  {name:16s} start {g:.4g}  fitted {v:.5g} +- {s:.2g}  (plant {tv:.5g})")

    # 3. DRN-only: MIMO, m = 10, an ensemble, the best by the validation record
    members = 2 if args.quick else 8
    keys = jax.random.split(jax.random.PRNGKey(0), members)
    models = jd.init_ensemble(keys, 10, n_in=2, n_out=2, input_scaling=(0.0, 10.0),
                              output_scaling=(0.0, 1.57))  # fmt: skip
    t = time.perf_counter()
    ens = jd.fit_ensemble(models, u_tr, y_tr, validation=(u_va, y_va),
                          stopping=jd.Stopping(epochs=5 if args.quick else 200))  # fmt: skip
    timings["fit_drn_s"] = time.perf_counter() - t
    drn = ens.best_model
    print(f"DRN ensemble: {timings['fit_drn_s']:.1f} s", flush=True)

    # 4. the hybrid on the fitted physics: with and without validation stopping, and the joint
    # fit (physics parameters and network together), with and without
    hyb0 = jd.HybridModel(phys.robot, key=jax.random.PRNGKey(1), hidden=4, servo=servo, dt=DT)
    hyb_epochs = jd.Stopping(epochs=5 if args.quick else 100)
    variants = {
        "hybrid": dict(validation=(u_va, y_va, None, t_val)),
        "hybrid_nostop": dict(stopping=hyb_epochs),
        "joint": dict(validation=(u_va, y_va, None, t_val), where=WHERE),
        "joint_nostop": dict(stopping=hyb_epochs, where=WHERE),
    }
    hybs = {}
    for name, kw in variants.items():
        t = time.perf_counter()
        hybs[name] = jd.fit_hybrid(hyb0, u_tr, y_tr, **kw)
        timings[f"fit_{name}_s"] = time.perf_counter() - t
        h = hybs[name]
        kept = int(np.argmin(h.history.get("val_loss", h.history["loss"])))
        print(f"fit_hybrid {name}: {timings[f'fit_{name}_s']:.1f} s, stop {h.stop_reason}, "
              f"{len(h.history['loss']) - 1} epochs, kept epoch {kept}", flush=True)  # fmt: skip

    # 5. scores
    def sim_phys(u, x0, t0):
        return jd.simulate(phys.robot, u, dt=DT, servo=servo, x0=x0, t0=t0).theta

    def sim_of(h):
        return lambda u, x0, t0: h.model.simulate(u, x0=x0, t0=t0)[0]

    sim_drn = lambda u, x0, t0: drn(u)  # noqa: E731 -- a DRN starts from zero histories
    sims = {"physics": sim_phys, "drn": sim_drn} | {k: sim_of(h) for k, h in hybs.items()}
    det_val = jd.simulate(truth, u_va, dt=DT, servo=servo, t0=t_val).theta
    det_tr = jd.simulate(truth, u_tr, dt=DT, servo=servo).theta
    table = {
        "training": {k: fit_percent(y_tr, f(u_tr, None, 0.0)) for k, f in sims.items()},
        "validation": {k: fit_percent(y_va, f(u_va, None, t_val)) for k, f in sims.items()},
    }
    table["training"]["reference"] = fit_percent(y_tr, det_tr)
    table["validation"]["reference"] = fit_percent(y_va, det_val)
    recs = test_records(plant, servo, n_test, per_class, t_val + n_train * DT)
    for cls, items in recs.items():
        row = {}
        for name, sim in sims.items():
            row[name] = np.mean(
                [fit_percent(r["y"], sim(r["u"], r["x0"], r["t0"])) for r in items], 0
            ).tolist()
        row["reference"] = np.mean([fit_percent(r["y"], r["ref"]) for r in items], 0).tolist()
        table[cls] = row

    md = fit_markdown(table)
    print(md)
    # the joint fit's physical values, beside fit_physics' ones
    joint_params = {
        k: dict(zip(hybs[k].names, flat(WHERE(hybs[k].model.robot)).tolist(), strict=True))
        for k in ("joint", "joint_nostop")
    }
    result = dict(params=params, joint_params=joint_params, fit=table, timings=timings,
                  physics_stop=str(phys.stop_reason), sigma=phys.sigma,
                  hybrid_stop={k: str(h.stop_reason) for k, h in hybs.items()},
                  physics_history=phys.history,
                  hybrid_history={k: h.history for k, h in hybs.items()}, n_train=n_train,
                  n_test=n_test, per_class=per_class, jax=jax.__version__)  # fmt: skip
    (out / "physics.json").write_text(json.dumps(result, indent=1))
    (out / "physics.md").write_text(md + "\n")
    plot(table, out / "identify_physics.png")
    return result


def plot(table: dict, path) -> None:
    """The FIT figure: bars per model, the reference as black marks, one panel per joint."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    recs_names = list(table)
    xs = np.arange(len(recs_names))
    bars = (("physics", "physics"), ("drn", "DRN"), ("hybrid", "hybrid"),
            ("hybrid_nostop", "hybrid, no val. stop"), ("joint", "joint"))  # fmt: skip
    # one lower limit for both panels (they share the axis); negative FITs are clipped
    low = min(table[r][m][j] for r in recs_names for m, _ in bars for j in range(2))
    for j, ax in enumerate(axes):
        for k, (m, label) in enumerate(bars):
            ax.bar(xs + (k - 2) * 0.16, [table[r][m][j] for r in recs_names], 0.16, label=label)
        ax.plot(xs, [table[r]["reference"][j] for r in recs_names], "k_", ms=28, mew=2,
                label="reference")  # fmt: skip
        ax.set_xticks(xs, recs_names, rotation=15)
        ax.set_title(f"joint {j + 1}")
        ax.set_ylim(max(0.0, min(50.0, low - 5)), 100)
    axes[0].set_ylabel("free-run FIT [%]")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=6, fontsize=8)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
