"""Track a robot whose payload changes: a DRN trained off line, then identified on line.

1. Off line: one SISO DRN per joint (m = 10, 61 parameters) trained with Levenberg-Marquardt on
   the default servo experiment at the nominal payload (`make_dataset`, dt = 0.05 s, the default
   M_u), stopped on a separate validation record; the best of a few initialisations is kept.
2. Reference: the same network re-trained off line (LM, from the frozen one) on a record at a
   constant heavy payload (1.75 kg on top of the default M_u) and scored on another such record:
   what this network can reach at that payload.
3. On line: two further records of the same experiment, each simulated on its own, in which the
   payload changes on top of the default M_u (`jaxdrn.PayloadSchedule`): a slow drift from 0 to
   2 kg over the record, and a 1.5 kg step at its middle. The frozen network runs in free run;
   `jaxdrn.fit_online` runs the same network in free run and updates it at every sample (RLS
   with forgetting on the RTRL sensitivities of eq. 14).

Writes `online_payload.png` (payload, error of the frozen and the online model over time, and the
tracked FIT% over sliding windows) and `online_payload.json` (per-quarter RMSE and FIT%, and the
last-quarter RMSE on the drift record for several forgetting factors) to `--out` (default `out/`).

    python examples/online_payload.py --out out/
"""

import argparse
import json
import pathlib
import sys
import time

import jax

if "--float32" not in sys.argv:  # a script may choose its precision; LM wants float64
    jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxdrn as jd  # noqa: E402

DT = 0.05
SCALING = dict(input_scaling=(0.0, 10.0), output_scaling=(0.0, 1.57))


def parse_args(argv=None):
    """Command-line options (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out", help="output directory (default: out/)")
    p.add_argument("--samples", type=int, default=4000, help="samples per online record")
    p.add_argument("--seeds", type=int, default=4, help="initialisations per joint")
    p.add_argument("--epochs", type=int, default=200, help="LM epochs off line")
    p.add_argument("--forgetting", type=float, default=0.998, help="RLS forgetting factor")
    p.add_argument("--init-cov", type=float, default=0.01, help="initial RLS covariance")
    p.add_argument("--window", type=int, default=200, help="samples per tracked-FIT window")
    p.add_argument(
        "--sweep",
        type=float,
        nargs="*",
        default=[0.99, 0.995, 0.998, 0.999, 0.9995, 1.0],
        help="forgetting factors tried on the drift record (last-quarter RMSE)",
    )
    p.add_argument(
        "--reference-payload",
        type=float,
        default=1.75,
        help="payload [kg] of the reference: a DRN re-trained off line at that constant payload",
    )
    p.add_argument("--quick", action="store_true", help="a small, fast run")
    p.add_argument("--float32", action="store_true", help="run in float32")
    args = p.parse_args(argv)
    if args.quick:
        args.samples, args.seeds, args.epochs = min(args.samples, 800), 1, 20
    return args


def robot_with(schedule):
    """The default robot with `schedule` added to its M_u (the default robot is not changed)."""
    robot = jd.default_robot()
    return jd.Robot(
        arm=robot.arm, motors=robot.motors, B_d=robot.B_d,
        uncertainty=robot.uncertainty + schedule,
    )  # fmt: skip


def train_frozen(args, data, joint, start=None):
    """The best of `args.seeds` LM runs by validation FIT (the validation record never trains);
    from `start` (one run) when given."""
    best = None
    for seed in range(args.seeds if start is None else 1):
        model = jd.DRN(10, key=jax.random.PRNGKey(seed), **SCALING) if start is None else start
        u, y = data.u_train[:, joint], data.y_train[:, joint]
        val = (data.u_val[:, joint], data.y_val[:, joint])
        result = jd.fit(
            model, u, y, optimiser=jd.LevenbergMarquardt(),
            stopping=jd.Stopping(epochs=args.epochs), validation=val,
        )  # fmt: skip
        fit = float(jd.evaluate(result.model, *val)["fit"][0])
        if best is None or fit > best[0]:
            best = (fit, result.model)
    return best


def quarters(err, y):
    """RMSE [rad] and FIT% of each quarter of the record."""
    out = {"rmse": [], "fit": []}
    for e, yy in zip(np.array_split(err, 4), np.array_split(y, 4), strict=True):
        rmse = float(np.sqrt(np.mean(e * e)))
        out["rmse"].append(rmse)
        out["fit"].append(float(100.0 * (1.0 - rmse / np.std(yy))))
    return out


def last_quarter_rmse(model, u, y, rule):
    """RMSE [rad] of the on-line free-run error in the last quarter of the record."""
    return quarters(jd.fit_online(model, u, y, rule=rule).history["error"], y)["rmse"][3]


def windowed_fit(err, y, window):
    """FIT% over consecutive windows of `window` samples (the tracked FIT)."""
    n = len(err) // window
    e, yy = err[: n * window].reshape(n, window), y[: n * window].reshape(n, window)
    return 100.0 * (1.0 - np.sqrt(np.mean(e * e, 1)) / np.std(yy, 1))


def main(argv=None):
    """Train off line, run on line on the two payload records, write the figure and the JSON.

    **Arguments:**

    - `argv`: command-line arguments (default: `sys.argv[1:]`).

    **Returns:** the results dict written to `online_payload.json`.
    """
    args = parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    nominal = jd.make_dataset(jd.default_robot(), key=0, n_train=1000, n_val=1000)
    span = args.samples * DT
    schedules = {
        "drift": jd.PayloadSchedule((0.0, span), (0.0, 2.0)),
        "step": jd.PayloadSchedule((span / 2, span / 2), (0.0, 1.5)),
    }
    # each record its own experiment (other seeds), starting at rest: never overlaps the others
    records = {
        name: jd.make_dataset(robot_with(s), key=10 + i, n_train=args.samples, n_val=1)
        for i, (name, s) in enumerate(schedules.items())
    }
    # what an off-line re-fit at a heavy payload reaches: the network's own limit there
    heavy = robot_with(jd.PayloadSchedule((0.0,), (args.reference_payload,)))
    heavy_train = jd.make_dataset(heavy, key=20, n_train=1000, n_val=1000)
    heavy_test = jd.make_dataset(heavy, key=21, n_train=1000, n_val=1)
    rule = jd.OnlineRLS(args.forgetting, init_cov=args.init_cov)
    results = {"settings": {k: v for k, v in vars(args).items() if k != "out"}, "records": {}}
    curves = {}
    for joint in (0, 1):
        val_fit, frozen = train_frozen(args, nominal, joint)
        results.setdefault("validation_fit_nominal", []).append(val_fit)
        print(f"joint {joint + 1}: frozen DRN, validation FIT {val_fit:.2f}%", flush=True)
        refit = train_frozen(args, heavy_train, joint, start=frozen)[1]
        u, y = heavy_test.u_train[:, joint], heavy_test.y_train[:, joint]
        ref = {
            "payload_kg": args.reference_payload,
            "refit_rmse": float(jd.evaluate(refit, u, y)["rmse"][0]),
            "frozen_rmse": float(jd.evaluate(frozen, u, y)["rmse"][0]),
        }
        results.setdefault("reference", {})[f"joint {joint + 1}"] = ref
        for name, rec in records.items():
            u, y = rec.u_train[:, joint], np.asarray(rec.y_train[:, joint])
            err_frozen = y - np.asarray(frozen(u))
            online = jd.fit_online(frozen, u, y, rule=rule)
            err_online = online.history["error"]
            entry = {
                "frozen": quarters(err_frozen, y),
                "online": quarters(err_online, y),
                "interventions": online.interventions,
            }
            entry["last_quarter_ratio"] = entry["online"]["rmse"][3] / entry["frozen"]["rmse"][3]
            # the same rule feeding back c(t) recomputed after each update
            post = jd.OnlineRLS(args.forgetting, init_cov=args.init_cov, feedback="a posteriori")
            entry["a_posteriori_last_quarter_rmse"] = last_quarter_rmse(frozen, u, y, post)
            results["records"].setdefault(name, {})[f"joint {joint + 1}"] = entry
            curves[(name, joint)] = (err_frozen, err_online, y)
            if name == "drift":  # a new forgetting factor is a new value, not a new program
                sweep = results.setdefault("forgetting_sweep", {"forgetting": args.sweep})
                sweep.setdefault("frozen_last_quarter_rmse", []).append(entry["frozen"]["rmse"][3])
                sweep[f"joint {joint + 1}"] = [
                    last_quarter_rmse(frozen, u, y, jd.OnlineRLS(lam, init_cov=args.init_cov))
                    for lam in args.sweep
                ]
    results["wall_s"] = time.perf_counter() - t0
    t = jnp.arange(args.samples) * DT
    masses = {name: np.asarray(s.extra_mass(t)) for name, s in schedules.items()}
    plot(out / "online_payload.png", curves, masses, args.window)
    (out / "online_payload.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out / 'online_payload.png'} and {out / 'online_payload.json'}")
    return results


def plot(path, curves, masses, window):
    """Payload, moving-RMS error of the frozen and online models, and the tracked FIT%."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(masses)
    fig, ax = plt.subplots(3, len(names), figsize=(11, 8), sharex=True, squeeze=False)
    for col, name in enumerate(names):
        t = np.arange(len(masses[name])) * DT
        ax[0, col].plot(t, masses[name], "k")
        ax[0, col].set_title(f"{name}: extra payload on top of the default M_u")
        ax[0, col].set_ylabel("payload [kg]")
        for joint, color in ((0, "C0"), (1, "C1")):
            err_frozen, err_online, y = curves[(name, joint)]
            # trailing window (causal, as a monitor on line would see it)
            rms = lambda e: np.sqrt(
                np.convolve(e * e, np.ones(window) / window)[: len(e)]
                * window / np.minimum(np.arange(1, len(e) + 1), window)
            )  # fmt: skip
            label = f"joint {joint + 1}"
            ax[1, col].plot(t, rms(err_frozen), color=color, ls="--", label=f"{label} frozen")
            ax[1, col].plot(t, rms(err_online), color=color, label=f"{label} online")
            tw = (np.arange(len(err_online) // window) + 0.5) * window * DT
            ax[2, col].plot(tw, windowed_fit(err_frozen, y, window), color=color, ls="--")
            ax[2, col].plot(tw, windowed_fit(err_online, y, window), color=color, marker=".")
        ax[1, col].set_ylabel(f"moving RMS error [rad] ({window} samples)")
        ax[1, col].legend(fontsize=7)
        ax[2, col].set_ylabel(f"FIT% per {window} samples")
        ax[2, col].set_xlabel("time [s]")
        for a in ax[:, col]:
            a.grid(True, alpha=0.3)
    fig.suptitle("frozen DRN (dashed) against the DRN identified on line (solid), free run")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
