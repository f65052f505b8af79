"""Reproduce the paper's identification of the two-link robot (Section 4, Figs. 4-5, Tables 1-2).

    python examples/reproduce_paper.py [--out DIR] [--quick] [--mimo] [--method lm|adam|gd]
                                       [--gradient rtrl|bptt] [--members K] [--epochs N]

Steps (README, "Reproducing the paper" and "Reading the paper"):
1. the default robot with the uncertainty M_u of eq. (8): time-varying payload, Coulomb friction
   and an external disturbance torque, under the decentralized PD joint servo;
2. a block of 1000 training observations (commands within +-10 V, angles within +-1.57 rad), a
   stopping record for validation stopping and model selection, and a validation record driven by
   another input that is never used in training or selection;
3. DRN 1 (joint 1) and DRN 2 (joint 2), m = 10, trained by dynamic backpropagation: an ensemble of
   random initialisations trained at once, Levenberg-Marquardt on exact RTRL Jacobians by default,
   the best member chosen on the stopping record;
4. figures in the layout of Figs. 4 and 5; 5. the learned parameters in the layout of Tables 1-2;
6. DIR/metrics.json; 7. the paper's own Table 1-2 networks on the same validation input;
8. optionally (--mimo) one DRN for both joints.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

# A script may choose its precision; the library never does. LM's normal equations want float64.
if "--float32" not in sys.argv:
    jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxdrn as jd  # noqa: E402

JOINTS = ("joint 1", "joint 2")
# The trained networks see commands / 10 V and emit angles in units of 1.57 rad (scaling stored
# inside the model, so a saved model is self-contained); the paper's tables work in raw units.
INPUT_SCALING = (0.0, 10.0)
OUTPUT_SCALING = (0.0, 1.57)
SIGNALS = ("aprbs", "random_steps", "multisine", "chirp")


def parse_args(argv=None) -> argparse.Namespace:
    """Command-line options (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out", help="output directory (default: out/)")
    p.add_argument("--quick", action="store_true", help="a small, fast run (for tests)")
    p.add_argument("--mimo", action="store_true", help="also train one MIMO DRN for both joints")
    p.add_argument("--method", default="lm", choices=("lm", "adam", "gd"))
    p.add_argument("--gradient", default="rtrl", choices=("rtrl", "bptt"))
    p.add_argument("--members", type=int, default=None, help="random initialisations per DRN")
    p.add_argument("--epochs", type=int, default=None, help="maximum training epochs")
    p.add_argument("--hidden", type=int, default=10, help="hidden neurons m (paper: 10)")
    p.add_argument("--n-train", type=int, default=1000, help="training observations (paper: 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of signals and initialisations")
    p.add_argument("--learning-rate", type=float, default=None, help="step size for adam/gd")
    p.add_argument(
        "--val-signal",
        default="aprbs",
        choices=SIGNALS,
        help="kind of the validation input (its own seed), never used in training",
    )
    p.add_argument("--float32", action="store_true", help="train in float32 (default float64)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    args = p.parse_args(argv)
    if args.members is None:
        args.members = 4 if args.quick else 16
    if args.epochs is None:
        args.epochs = 15 if args.quick else 300
    if args.quick:
        args.n_train = min(args.n_train, 300)
    if args.learning_rate is None:
        args.learning_rate = 1e-2 if args.method == "adam" else 1e-4
    for name in ("members", "epochs", "hidden", "n_train"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def make_data(args):
    """Training block + stopping record (one experiment) and the never-used validation record."""
    robot = jd.default_robot()
    n = args.n_train
    main = jd.make_dataset(robot, key=args.seed, n_train=n, n_val=n)
    unseen = jd.make_dataset(
        robot, key=args.seed + 1000, n_train=n, n_val=n, val_signal=args.val_signal
    )
    records = {
        "train": (main.u_train, main.y_train),
        "stopping": (main.u_val, main.y_val),
        "validation": (unseen.u_val, unseen.y_val),
    }
    return robot, records, (main, unseen)


def _column(a, cols):
    return a[:, cols[0]] if len(cols) == 1 else a[:, list(cols)]


def train(args, data, cols, key):
    """Train an ensemble for the joints `cols` (one joint: SISO; both: MIMO); best by stopping."""
    n = len(cols)
    models = jd.init_ensemble(
        jax.random.split(key, args.members),
        args.hidden,
        n_in=n,
        n_out=n,
        input_scaling=INPUT_SCALING,
        output_scaling=OUTPUT_SCALING,
        dtype=jnp.float32 if args.float32 else None,
    )
    (u, y), (us, ys) = data["train"], data["stopping"]
    t0 = time.perf_counter()
    result = jd.fit_ensemble(
        models,
        _column(u, cols),
        _column(y, cols),
        validation=(_column(us, cols), _column(ys, cols)),
        method=args.method,
        gradient=args.gradient,
        epochs=args.epochs,
        learning_rate=args.learning_rate,
        progress=True,
    )
    return result, time.perf_counter() - t0


def scores(model, data, cols) -> dict:
    """FIT%, NRMSE, RMSE, ... of the free-run output on each record (per channel for MIMO)."""
    out = {}
    for name, (u, y) in data.items():
        m = jd.evaluate(model, _column(u, cols), _column(y, cols))
        entry = {k: [float(v) for v in np.atleast_1d(m[k])] for k in m}
        out[name] = {k: v[0] for k, v in entry.items()} if len(cols) == 1 else entry
    return out


def table_markdown(model, title: str) -> str:
    """The learned parameters in the layout of the paper's Tables 1-2 (SISO networks)."""
    w1, w3 = np.asarray(model.w1), np.asarray(model.w3)
    b1, w2, b2 = np.asarray(model.b1), np.asarray(model.w2), float(model.b2)
    lines = [
        f"### {title}",
        "",
        "| j | ω¹₁ⱼ | ω¹₂ⱼ | ω³₁ⱼ | ω³₂ⱼ | b¹ⱼ | ω²ⱼ |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for j in range(w1.shape[0]):
        vals = [w1[j, 0], w1[j, 1], w3[j, 0], w3[j, 1], b1[j], w2[j]]
        lines.append(f"| {j + 1} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    lines += [
        "",
        f"b⁽²⁾ = {b2:.4f}",
        "",
        f"(In normalised units: p/{INPUT_SCALING[1]:g} V in, c/{OUTPUT_SCALING[1]:g} rad out.)",
        "",
    ]
    return "\n".join(lines)


def plot_figure(path, t, u, y, c, title):
    """Fig. 4/5 layout: (a) input, (b) DRN response (plant dashed), (c) error, (d) the plant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].plot(t, u, "k", lw=1)
    ax[0].set_ylabel("p(t) [V]")
    ax[0].set_title(f"{title}\n(a) input signal")
    ax[1].plot(t, c, "C0", lw=1.2, label="DRN c(t)")
    ax[1].plot(t, y, "k--", lw=0.8, label="plant θ(t)")
    ax[1].set_ylabel("[rad]")
    ax[1].set_title("(b) response of the DRN")
    ax[1].legend(loc="upper right", fontsize=8)
    ax[2].plot(t, y - c, "C3", lw=1)
    ax[2].set_ylabel("e(t) [rad]")
    ax[2].set_title("(c) the error e(t) = θ(t) − c(t)")
    ax[3].plot(t, y, "k", lw=1)
    ax[3].set_ylabel("θ(t) [rad]")
    ax[3].set_title("(d) response of the model (the simulated robot)")
    ax[3].set_xlabel("t [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate_paper_tables(data) -> dict:
    """The paper's Table 1-2 networks, free run on the validation input (V in, rad out)."""
    paper = {}
    u, y = data["validation"]
    for which, col in ((1, 0), (2, 1)):
        c = np.asarray(jd.paper_drn(which)(u[:, col]))
        finite = bool(np.all(np.isfinite(c)))
        m = jd.metrics(y[:, col], c) if finite else None
        paper[f"drn{which}"] = {
            "joint": col + 1,
            "fit": float(m["fit"][0]) if finite else None,
            "rmse": float(m["rmse"][0]) if finite else None,
            "nrmse": float(m["nrmse"][0]) if finite else None,
            "output_range": [float(np.nanmin(c)), float(np.nanmax(c))],
            "finite": finite,
        }
    paper["note"] = (
        "The paper's robot parameters, sample time and data scaling are not given, so its networks "
        "are run on this robot's validation input only to show what they do with the same input "
        "in the same units (V in, rad out); a poor fit here says nothing about the paper's robot."
    )
    return paper


def results_markdown(results: dict, nets) -> str:
    """The metrics table (FIT%, NRMSE, RMSE per record) as markdown, as in the README."""
    lines = [
        "| network | record | FIT % | NRMSE | RMSE [rad] |",
        "|---|---|---:|---:|---:|",
    ]
    for name, cols in nets:
        for record in ("train", "stopping", "validation"):
            fit, nrmse, rmse = (
                np.atleast_1d(results[name][record][k]) for k in ("fit", "nrmse", "rmse")
            )
            for c, j in enumerate(cols):
                who = name.upper() if len(cols) == 1 else f"MIMO, {JOINTS[j]}"
                lines.append(
                    f"| {who} | {record} | {fit[c]:.2f} | {nrmse[c]:.4f} | {rmse[c]:.4f} |"
                )
    for k in ("drn1", "drn2"):
        p = results["paper_tables"][k]
        fit = "n/a" if p["fit"] is None else f"{p['fit']:.1f}"
        rmse = "n/a" if p["rmse"] is None else f"{p['rmse']:.3f}"
        nrmse = "n/a" if p["nrmse"] is None else f"{p['nrmse']:.3f}"
        lines.append(f"| paper Table {k[-1]} as printed | validation | {fit} | {nrmse} | {rmse} |")
    return "\n".join(lines) + "\n"


def _robot_settings(robot) -> dict:
    """The robot's physical parameters as plain numbers (for metrics.json)."""
    out = {}
    for part in ("arm", "motors"):
        obj = getattr(robot, part)
        for f in obj.__dataclass_fields__:
            v = getattr(obj, f)
            if hasattr(v, "shape"):
                out[f"{part}.{f}"] = np.asarray(v).tolist()
    out["B_d"] = np.asarray(robot.B_d).tolist()
    out["uncertainty"] = repr(robot.uncertainty)
    out["inductance"] = bool(robot.inductance)
    return out


def main(argv=None) -> dict:
    """Run the whole reproduction; returns the metrics also written to DIR/metrics.json."""
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    log = lambda msg: print(msg, flush=True)
    n_steps = 5 + int(args.mimo)

    log(f"[1/{n_steps}] robot and data ({args.n_train} training observations)")
    t0 = time.perf_counter()
    robot, data, (main_ds, unseen_ds) = make_data(args)
    timings = {"data_s": time.perf_counter() - t0}
    for ds in (main_ds, unseen_ds):
        for msg in ds.report.messages:
            log(f"      data: {msg}")
    dt = main_ds.dt
    log(f"      simulated in {timings['data_s']:.1f} s; dt = {dt} s; "
        f"peak |θ| {main_ds.report.max_abs_theta:.3f} rad")  # fmt: skip

    results = {}
    tables = ["# Learned parameters (layout of the paper's Tables 1-2)", ""]
    key = jax.random.PRNGKey(args.seed)
    nets = [("drn1", (0,)), ("drn2", (1,))] + ([("mimo", (0, 1))] if args.mimo else [])
    for i, (name, cols) in enumerate(nets):
        what = "both joints (MIMO)" if len(cols) == 2 else JOINTS[cols[0]]
        log(f"[{2 + i}/{n_steps}] {name.upper()}: {what}, {args.members} initialisations, "
            f"{args.method} ({args.gradient})")  # fmt: skip
        res, secs = train(args, data, cols, jax.random.fold_in(key, i))
        best = res.best_model
        timings[f"{name}_train_s"] = secs
        sc = scores(best, data, cols)
        sc["ensemble"] = {
            "members": args.members,
            "best": int(res.best),
            "best_epoch": int(res.best_epoch[res.best]),
            "stop_reasons": list(res.stop_reasons),
            "diverged": int(np.sum(res.diverged)),
        }
        results[name] = sc
        jd.save_model(out / f"{name}.eqx", best)
        log(f"      trained in {secs:.1f} s; FIT% train {sc['train']['fit']}, "
            f"validation {sc['validation']['fit']}")  # fmt: skip
        if len(cols) == 1:
            tables.append(table_markdown(best, f"{name.upper()} ({JOINTS[cols[0]]})"))
            if not args.no_plots:
                u, y = data["validation"]
                j = cols[0]
                fig = "fig4_drn1.png" if name == "drn1" else "fig5_drn2.png"
                title = f"{name.upper()}, {JOINTS[j]}: validation input, never used in training"
                t = np.arange(u.shape[0]) * dt
                c = np.asarray(best(u[:, j]))
                plot_figure(out / fig, t, np.asarray(u[:, j]), np.asarray(y[:, j]), c, title)

    log(f"[{n_steps - 1}/{n_steps}] the paper's Table 1-2 networks on the same validation input")
    results["paper_tables"] = evaluate_paper_tables(data)
    for k in ("drn1", "drn2"):
        log(f"      paper {k}: {results['paper_tables'][k]}")
    (out / "tables.md").write_text("\n".join(tables))
    log("\n".join(tables))

    timings["total_s"] = time.perf_counter() - t_start
    results["settings"] = {
        "robot": _robot_settings(robot),
        "dt": dt,
        "mode": main_ds.mode,
        "n_train": args.n_train,
        "signals": {
            "train": f"aprbs, seed {args.seed} (training block)",
            "stopping": f"aprbs, seed {args.seed} (validation record of the same experiment)",
            "validation": f"{args.val_signal}, seed {args.seed + 1000}, never used in training",
        },
        "seed": args.seed,
        "members": args.members,
        "epochs": args.epochs,
        "method": args.method,
        "gradient": args.gradient,
        "learning_rate": args.learning_rate if args.method != "lm" else None,
        "hidden": args.hidden,
        "precision": "float32" if args.float32 else "float64",
        "input_scaling": INPUT_SCALING,
        "output_scaling": OUTPUT_SCALING,
        "quick": args.quick,
        "data_report": {
            "max_abs_theta": max(main_ds.report.max_abs_theta, unseen_ds.report.max_abs_theta),
            "saturated_fraction": main_ds.report.saturated_fraction,
            "messages": list(main_ds.report.messages + unseen_ds.report.messages),
        },
    }
    results["environment"] = {
        "jax": jax.__version__,
        "jaxdrn": jd.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    results["timings"] = timings
    (out / "metrics.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(results_markdown(results, nets))
    log(f"[{n_steps}/{n_steps}] wrote {out}/metrics.json, tables.md, figures and models "
        f"in {timings['total_s']:.1f} s")  # fmt: skip
    for name, _ in nets:
        log(f"      {name}: validation FIT% {results[name]['validation']['fit']}")
    log(results_markdown(results, nets))
    return results


if __name__ == "__main__":
    main()
