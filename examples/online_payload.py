"""Track a robot whose payload changes: a DRN trained off line, then identified on line.

1. Off line: one MIMO DRN for both joints (m = 10, 112 parameters; `--model siso` for one SISO
   DRN per joint, 61 parameters each, or `miso` for one two-input DRN per joint) trained with
   Levenberg-Marquardt on the default servo experiment at the nominal payload (`make_dataset`,
   dt = 0.05 s, the default M_u), stopped on a separate validation record; the best of a few
   initialisations is kept.
2. Reference: the same network re-trained off line (LM, from the frozen one) on a record at a
   constant heavy payload (1.75 kg on top of the default M_u) and scored on another such record:
   what this network can reach at that payload.
3. On line: two further records of the same experiment, each simulated on its own, in which the
   payload changes on top of the default M_u (`jaxdrn.PayloadSchedule`): a slow drift from 0 to
   2 kg over the record, and a 1.5 kg step at its middle. The frozen network runs in free run;
   `jaxdrn.fit_online` runs the same network in free run and updates it at every sample (RLS
   with forgetting on the RTRL sensitivities of eq. 14, a-posteriori feedback).
4. Floor: the plant's deterministic part (`jaxdrn.deterministic_part`: the default M_u's payload
   variation at its mean, no disturbance torque) with the payload schedule known, run on the
   same commands against the full plant: what any model driven by the command alone can reach.
5. With `--variants`: the other model structures and rules on further drift records (the
   last-quarter ratio online / frozen per joint, each variant against its own frozen network),
   and the chosen default on records kept for confirmation.

Writes `online_payload.png` (payload, error of the frozen and the online model over time, and the
tracked FIT% over sliding windows) and `online_payload.json` (per-quarter RMSE and FIT%, the
floor, the last-quarter RMSE on the drift record for several forgetting factors, and the
variants) to `--out` (default `out/`).

    python examples/online_payload.py --out out/ [--variants]
"""

import argparse
import json
import pathlib
import sys
import time

import jax

if "--float32" not in sys.argv:  # a script may choose its precision; LM wants float64
    jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import jaxdrn as jd  # noqa: E402

DT = 0.05
SCALING = dict(input_scaling=(0.0, 10.0), output_scaling=(0.0, 1.57))
# which command channels drive which network, and which joints it gives (see --model)
STRUCTURES = {
    "siso": (((0,), (0,)), ((1,), (1,))),
    "miso": (((0, 1), (0,)), ((0, 1), (1,))),
    "mimo": (((0, 1), (0, 1)),),
}
# Further drift records (command seeds) for --variants: the first ones chose the default
# (the 4000-sample record of seed 10 is the headline), the others only confirm it.
SELECTION_KEYS = (10, 30, 31)
CONFIRMATION_KEYS = (40, 41, 42, 43, 44)


def parse_args(argv=None):
    """Command-line options (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out", help="output directory (default: out/)")
    p.add_argument("--samples", type=int, default=4000, help="samples per online record")
    p.add_argument("--seeds", type=int, default=4, help="initialisations per network")
    p.add_argument("--epochs", type=int, default=200, help="LM epochs off line")
    p.add_argument("--model", choices=tuple(STRUCTURES), default="mimo", help="DRN structure")
    p.add_argument("--forgetting", type=float, default=0.998, help="RLS forgetting factor")
    p.add_argument("--init-cov", type=float, default=0.001, help="initial RLS covariance")
    p.add_argument(
        "--feedback", choices=("a priori", "a posteriori"), default="a posteriori",
        help="which c(t) the online network feeds back (see jaxdrn.OnlineRLS)",
    )  # fmt: skip
    p.add_argument("--window", type=int, default=200, help="samples per tracked-FIT window")
    p.add_argument(
        "--sweep",
        type=float,
        nargs="*",
        default=[0.99, 0.995, 0.997, 0.998, 0.999, 0.9995, 1.0],
        help="forgetting factors tried on the drift record (last-quarter RMSE)",
    )
    p.add_argument(
        "--reference-payload",
        type=float,
        default=1.75,
        help="payload [kg] of the reference: a DRN re-trained off line at that constant payload",
    )
    p.add_argument(
        "--variants", action="store_true",
        help="also run the other structures and rules on further drift records",
    )  # fmt: skip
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


def columns(a, idx):
    """The channels `idx` of a (Q, 2) array: (Q,) for one channel, (Q, k) otherwise."""
    a = np.asarray(a)
    return a[:, idx[0]] if len(idx) == 1 else a[:, list(idx)]


def train_frozen(args, data, kind, start=None):
    """The networks of structure `kind`, each the best of `args.seeds` LM runs by validation FIT
    (the validation record never trains); from `start` (one run each) when given.

    **Returns:** (validation FIT% per joint, list of (network, input channels, joints)).
    """
    fits, units = [], []
    for k, (ins, outs) in enumerate(STRUCTURES[kind]):
        best = None
        for seed in range(args.seeds if start is None else 1):
            key = jax.random.PRNGKey(seed)
            model = (
                jd.DRN(10, key=key, n_in=len(ins), n_out=len(outs), **SCALING)
                if start is None
                else start[k][0]
            )
            u, y = columns(data.u_train, ins), columns(data.y_train, outs)
            val = (columns(data.u_val, ins), columns(data.y_val, outs))
            result = jd.fit(
                model, u, y, optimiser=jd.LevenbergMarquardt(),
                stopping=jd.Stopping(epochs=args.epochs), validation=val,
            )  # fmt: skip
            fit = np.asarray(jd.evaluate(result.model, *val)["fit"]).reshape(-1)
            if best is None or fit.mean() > best[0].mean():
                best = (fit, result.model)
        fits += [float(f) for f in best[0]]
        units.append((best[1], ins, outs))
    return fits, units


def _errors(units, u, y, run):
    """(Q, 2) errors y - c of `run(network, u, y) -> c` over the networks of a structure."""
    err = np.zeros(np.shape(y))
    for model, ins, outs in units:
        yy = columns(y, outs)
        err[:, list(outs)] = np.reshape(
            yy - np.asarray(run(model, columns(u, ins), yy)), (-1, len(outs))
        )
    return err


def frozen_error(units, u, y):
    """Free-run error of the networks as trained off line."""
    return _errors(units, u, y, lambda m, uu, yy: m(uu))


def online_error(units, u, y, rule, counts=None):
    """Free-run error of the networks identified on line; safeguard counts added to `counts`."""

    def run(model, uu, yy):
        result = jd.fit_online(model, uu, yy, rule=rule)
        for name, n in result.interventions.items():
            if counts is not None:
                counts[name] = counts.get(name, 0) + n
        return result.predictions

    return _errors(units, u, y, run)


def quarters(err, y):
    """RMSE [rad] and FIT% of each quarter of the record."""
    out = {"rmse": [], "fit": []}
    for e, yy in zip(np.array_split(err, 4), np.array_split(y, 4), strict=True):
        rmse = float(np.sqrt(np.mean(e * e)))
        out["rmse"].append(rmse)
        out["fit"].append(float(100.0 * (1.0 - rmse / np.std(yy))))
    return out


def last_quarter(err):
    """RMSE [rad] per joint of an error (Q, 2) over the last quarter of the record."""
    e = np.array_split(err, 4)[3]
    return [float(v) for v in np.sqrt(np.mean(e * e, axis=0))]


def windowed_fit(err, y, window):
    """FIT% over consecutive windows of `window` samples (the tracked FIT)."""
    n = len(err) // window
    e, yy = err[: n * window].reshape(n, window), y[: n * window].reshape(n, window)
    return 100.0 * (1.0 - np.sqrt(np.mean(e * e, 1)) / np.std(yy, 1))


def experiment(schedule, key, samples):
    """Commands and outputs (Q, 2) of one record of the full plant, and the outputs of its
    deterministic part with the payload schedule known (the floor) on the same commands."""
    full = jd.make_dataset(robot_with(schedule), key=key, n_train=samples, n_val=1)
    det = jd.deterministic_part(robot_with(schedule))
    known = jd.make_dataset(det, key=key, n_train=samples, n_val=1)
    return np.asarray(full.u_train), np.asarray(full.y_train), np.asarray(known.y_train)


def rule_of(args, forgetting=None):
    """The online rule of the command line (another forgetting factor when given)."""
    lam = args.forgetting if forgetting is None else forgetting
    return jd.OnlineRLS(lam, init_cov=args.init_cov, feedback=args.feedback)


def output_layer_only(units, value):
    """Per-parameter initial covariances of the structure's networks: `value` on the output
    layer (w2, b2), zero (held) on the hidden layer (w1, w3, b1)."""
    masks = []
    for model, _, _ in units:
        ones = jax.tree_util.tree_map(jnp.ones_like, model)
        mask = eqx.tree_at(lambda m: (m.w1, m.w3, m.b1), ones, replace_fn=jnp.zeros_like)
        masks.append(value * np.asarray(ravel_pytree(mask)[0]))
    return masks


def variants(args, nominal, span, trained):
    """Structures and rules on several drift records: last-quarter ratio online / frozen per
    joint, each variant against its own frozen network; the default on confirmation records."""
    drift = jd.PayloadSchedule((0.0, span), (0.0, 2.0))
    rls = lambda lam, p0, fb: jd.OnlineRLS(lam, init_cov=p0, feedback=fb)
    post = "a posteriori"
    table = [  # (label, structure, rule); the last is the command line's own
        ("SISO, a priori, λ 0.998, P0 0.01", "siso", rls(0.998, 0.01, "a priori")),
        ("SISO, a posteriori, λ 0.998, P0 0.01", "siso", rls(0.998, 0.01, post)),
        ("SISO, a posteriori, λ 0.998, P0 0.001", "siso", rls(0.998, 0.001, post)),
        ("MISO, a posteriori, λ 0.998, P0 0.001", "miso", rls(0.998, 0.001, post)),
        ("MIMO, a priori, λ 0.998, P0 0.001", "mimo", rls(0.998, 0.001, "a priori")),
        ("MIMO, a posteriori, λ 0.999, P0 0.01", "mimo", rls(0.999, 0.01, post)),
        ("MIMO, a posteriori, λ 0.997, P0 0.001", "mimo", rls(0.997, 0.001, post)),
        ("MIMO, output layer only, a posteriori, λ 0.998, P0 0.01", "mimo", "output"),
        ("MIMO, normalised gradient 0.1, a posteriori", "mimo",
         jd.OnlineGradient(0.1, normalised=True, feedback=post)),
        (f"{args.model.upper()}, {args.feedback}, λ {args.forgetting}, P0 {args.init_cov} "
         "(default)", args.model, rule_of(args)),
    ]  # fmt: skip
    # the command line's structure is the one already trained; the others are trained the same way
    nets = {args.model: trained}
    for kind in sorted({v[1] for v in table} - {args.model}):
        nets[kind] = train_frozen(args, nominal, kind)[1]
    (mimo,) = output_layer_only(nets["mimo"], 0.01)
    table = [
        (label, kind, rls(0.998, mimo, post) if rule == "output" else rule)
        for label, kind, rule in table
    ]
    keys = SELECTION_KEYS[: 1 if args.quick else None]
    recs = {key: experiment(drift, key, args.samples) for key in keys}
    frozen = {
        (kind, key): last_quarter(frozen_error(nets[kind], u, y))
        for kind in nets
        for key, (u, y, _) in recs.items()
    }
    out = {"keys": list(keys), "rows": []}
    for label, kind, rule in table:
        ratios = [
            np.divide(last_quarter(online_error(nets[kind], u, y, rule)), frozen[(kind, key)])
            for key, (u, y, _) in recs.items()
        ]
        row = {"variant": label, "model": kind, "ratios": np.asarray(ratios).tolist()}
        row["mean"] = np.mean(ratios, axis=0).tolist()
        out["rows"].append(row)
        print(f"{label}: last-quarter ratio per joint {np.round(row['mean'], 3)}", flush=True)
    confirm = {"keys": [], "ratio": [], "online": [], "frozen": [], "floor": []}
    for key in CONFIRMATION_KEYS[: 1 if args.quick else None]:
        u, y, y_known = experiment(drift, key, args.samples)
        fro = last_quarter(frozen_error(nets[args.model], u, y))
        onl = last_quarter(online_error(nets[args.model], u, y, rule_of(args)))
        confirm["keys"].append(key)
        confirm["frozen"].append(fro)
        confirm["online"].append(onl)
        confirm["ratio"].append(np.divide(onl, fro).tolist())
        confirm["floor"].append(last_quarter(y - y_known))
    out["confirmation"] = confirm
    return out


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
        name: experiment(s, 10 + i, args.samples) for i, (name, s) in enumerate(schedules.items())
    }
    # what an off-line re-fit at a heavy payload reaches: the network's own limit there
    heavy = robot_with(jd.PayloadSchedule((0.0,), (args.reference_payload,)))
    heavy_train = jd.make_dataset(heavy, key=20, n_train=1000, n_val=1000)
    heavy_test = jd.make_dataset(heavy, key=21, n_train=1000, n_val=1)
    rule = rule_of(args)
    results = {"settings": {k: v for k, v in vars(args).items() if k != "out"}, "records": {}}
    val_fit, frozen = train_frozen(args, nominal, args.model)
    results["validation_fit_nominal"] = val_fit
    print(f"frozen {args.model.upper()} DRN, validation FIT {np.round(val_fit, 2)}%", flush=True)
    refit = train_frozen(args, heavy_train, args.model, start=frozen)[1]
    u, y = heavy_test.u_train, heavy_test.y_train
    rmse = lambda e: np.sqrt(np.mean(e * e, axis=0))
    ref_refit, ref_frozen = rmse(frozen_error(refit, u, y)), rmse(frozen_error(frozen, u, y))
    results["reference"] = {
        f"joint {j + 1}": {
            "payload_kg": args.reference_payload,
            "refit_rmse": float(ref_refit[j]),
            "frozen_rmse": float(ref_frozen[j]),
        }
        for j in (0, 1)
    }
    curves = {}
    for name, (u, y, y_known) in records.items():
        counts = {}
        err_frozen = frozen_error(frozen, u, y)
        err_online = online_error(frozen, u, y, rule, counts)
        for j in (0, 1):
            entry = {
                "frozen": quarters(err_frozen[:, j], y[:, j]),
                "online": quarters(err_online[:, j], y[:, j]),
                "floor": quarters(y[:, j] - y_known[:, j], y[:, j]),
            }
            entry["last_quarter_ratio"] = entry["online"]["rmse"][3] / entry["frozen"]["rmse"][3]
            results["records"].setdefault(name, {})[f"joint {j + 1}"] = entry
            curves[(name, j)] = (err_frozen[:, j], err_online[:, j], y[:, j])
        results.setdefault("interventions", {})[name] = counts
        if name == "drift":  # a new forgetting factor is a new value, not a new program
            results["forgetting_sweep"] = {
                "forgetting": args.sweep,
                "frozen_last_quarter_rmse": last_quarter(err_frozen),
                "online_last_quarter_rmse": [
                    last_quarter(online_error(frozen, u, y, rule_of(args, lam)))
                    for lam in args.sweep
                ],
            }
    if args.variants:
        results["variants"] = variants(args, nominal, span, frozen)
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
