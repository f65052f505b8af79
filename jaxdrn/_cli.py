"""The `jaxdrn` command line: `jaxdrn identify` and `jaxdrn evaluate` on CSV logs.

    jaxdrn identify TRAIN.csv --input COL[,COL] --output COL[,COL] [--dt S | --time COL]
                    [--validation FILE] [--out DIR]
    jaxdrn evaluate MODEL DATA.csv --input ... --output ... [--k K]

Training runs in float64 (Levenberg-Marquardt's normal equations are ill-conditioned in float32)
unless `--float32` is given; the command enables it in JAX for its own process only.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

TIME_COLUMNS = ("t", "time", "Time", "TIME", "t[s]", "time[s]")


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers; got {text!r}"
        ) from None


def _orders(text: str) -> tuple[tuple[int, int], ...]:
    try:
        out = []
        for part in text.split(","):
            a, b = part.split(":")
            out.append((int(a), int(b)))
        return tuple(out)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected pairs INPUTS:OUTPUTS separated by commas (e.g. 2:2,3:3); got {text!r}"
        ) from None


def _horizon(text: str):
    if text.lower() in ("inf", "infinity", "free", "free-run"):
        return math.inf
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a positive integer or 'inf'; got {text!r}"
        ) from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'inf'; got {text!r}")
    return k


def _word_or_number(word: str, what: str):
    """An argparse type: `word` itself, or a finite number >= 0 (`what` names it)."""

    def parse(text: str):
        if text == word:
            return text
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (value >= 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"expected {word!r} or {what} >= 0; got {text!r}")
        return value

    return parse


_regularisation = _word_or_number("bayes", "a decay")  # `--regularisation`
_margin = _word_or_number("none", "a share")  # `--output-margin`: 'none' = no bounds


def _bounds_line(result) -> str:
    """The report's line on the output bounds and the members the stress run excluded."""
    s = result.settings
    if s.get("output_bounds") is None:
        return "- output bounds: none (`--output-margin none`)"
    low, high = s["output_bounds"]
    excluded = sum(row.get("stress_excluded", 0) for row in result.candidates)
    text = (
        f"- output bounds: the simulated outputs saturate at {low} to {high} (the training "
        f"range widened by {s['output_margin']:.0%} of it each side); {excluded} member(s) "
        "left the wider stress band on the stress run (the training inputs twice, and held at "
        "their quantiles) and were not chosen"
    )
    if s.get("stress_fallback"):
        text += " (every member did, so the choice was among them all)"
    return text


def _data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--input", required=True, help="input column name(s) or index(es), comma-separated"
    )
    p.add_argument("--output", required=True, help="output column name(s) or index(es)")
    p.add_argument("--dt", type=float, default=None, help="sample time in seconds")
    p.add_argument(
        "--time", default=None,
        help="time column giving the sample time (default: a column named t or time, if any)",
    )  # fmt: skip
    p.add_argument("--float32", action="store_true", help="train and run in float32")
    p.add_argument(
        "--no-compile-cache", action="store_true",
        help="do not keep compiled programs on disk between runs (default: kept, see "
        "jaxdrn.enable_compile_cache; a second run on records of the same lengths compiles "
        "little)",
    )  # fmt: skip


def _read(path, args, what: str):
    from ._csv import read_csv

    time_col = args.time
    if args.dt is None and time_col is None:
        with open(path) as f:
            first = f.readline()
        names = [c.strip() for c in first.replace(";", ",").replace("\t", ",").split(",")]
        found = [c for c in TIME_COLUMNS if c in names]
        if not found:
            raise SystemExit(
                f"jaxdrn: error: {what} {path!r}: give --dt (sample time in seconds) or --time "
                "(the time column); no column named t or time was found."
            )
        time_col = found[0]
    try:
        return read_csv(path, input=args.input, output=args.output, dt=args.dt, time=time_col)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"jaxdrn: error: {what}: {err}") from None


def _jsonable(metrics: dict) -> dict:
    return {
        k: [float(v) for v in vals] for k, vals in metrics.items() if k in ("rmse", "nrmse", "fit")
    }


def _metrics_text(title: str, names, m: dict) -> str:
    lines = [f"{title}:"]
    for o, name in enumerate(names):
        lines.append(
            f"  {name}: RMSE {m['rmse'][o]:.5g}  NRMSE {m['nrmse'][o]:.4f}  FIT {m['fit'][o]:.2f}%"
        )
    return "\n".join(lines)


def _describe(data) -> str:
    return (
        f"{data.name or 'record'}: {data.n_samples} samples, dt {data.dt:g} s, inputs "
        f"{', '.join(data.input_names)}, outputs {', '.join(data.output_names)}"
    )


def _baseline_text(result) -> str | None:
    base = result.metrics.get("linear_baseline")
    if base is None:
        return None
    part = "validation" if "validation" in result.metrics else "holdout"
    drn = result.metrics[part]["free_run"]["fit"]
    na, nb, nk = base["orders"]
    lines = [
        f"ARX na={na}, nb={nb}, nk={nk} with a constant term (orders chosen on the hold-out "
        f"part), free run on the {part} data:",
        "",
        "| output | ARX FIT % | DRN FIT % |",
        "|---|---|---|",
    ]
    for o, name in enumerate(result.settings["output_names"]):
        lines.append(f"| {name} | {base['free_run']['fit'][o]:.2f} | {drn[o]:.2f} |")
    return "\n".join(lines)


def _initialisation(s: dict) -> str:
    """The report's line on the linear initialisation and which family the choice kept."""
    share = s.get("linear_init", 0.0)
    if not share:
        return "random weights"
    text = f"{share:.0%} of the members from the best ARX model their delays hold"
    fam = s.get("initialisation")
    if fam is not None:
        text += (
            f"; {fam['chosen']}-initialised members kept (median score {fam['linear_median']:.4g}"
            f" linear, {fam['random_median']:.4g} random; random kept only if lower by more than"
            f" {fam.get('margin', 0):g} standard errors of the difference,"
            f" {fam.get('difference_se', float('nan')):.2g})"
        )
    return text + ("; the chosen network started linear" if s.get("chosen_from_linear") else "")


def _report(result, train, test, resid) -> str:
    s = result.settings
    lines = ["# jaxdrn identification report", "", "## Data", "", f"- training: {_describe(train)}"]
    if test is not None:
        lines.append(f"- validation (test, used for no decision): {_describe(test)}")
    lines += [
        f"- hold-out: the last {s['holdout']:.0%} of the training record (early stopping and "
        "model selection)",
        f"- normalisation: inputs offset {s['input_scaling'][0]} scale {s['input_scaling'][1]}; "
        f"outputs offset {s['output_scaling'][0]} scale {s['output_scaling'][1]}",
        f"- initial window: the first {s['initial_window']} samples of every record are the "
        "network's initial inputs and outputs (the records need not start at rest); they are "
        "not scored",
        "",
        "## Candidates",
        "",
        result.table(),
        "",
        "## Chosen model",
        "",
    ]
    m = result.model
    lines += [
        f"- hidden neurons {m.hidden}, input delays {list(m.input_delays)}, feedback delays "
        f"{list(m.feedback_delays)}, {m.n_params} parameters",
        f"- training: {s['training']}; selection: {s['selection']}",
        f"- ensemble of {s['ensemble']} per candidate, at most {s['search_epochs']} closed-loop "
        f"epochs each, the better half of the chosen one's then at most {s['epochs']}, "
        f"max_fail {s['max_fail']}, seed {s['seed']}, regularisation "
        f"{s['regularisation'] or 'none'}"
        + (", refined on all samples" if s["refined"] else ""),  # fmt: skip
        f"- initialisation: {_initialisation(s)}",
        _bounds_line(result),
    ]
    chosen = s.get("chosen_committee")
    if chosen is not None:
        scores = ", ".join(f"{v:.4g}" for v in chosen["scores"])
        lines.append(
            f"- committee (`--committee {s['committee']}`): the delivered network averages the "
            f"best {chosen['size']} member(s) of the chosen candidate (selection scores of 1, "
            f"2, ... members: {scores})"
        )
    lines += [
        f"- wall time {result.seconds:.1f} s",
        "",
        "## Metrics",
        "",
        "| part | horizon | output | RMSE | NRMSE | FIT % |",
        "|---|---|---|---|---|---|",
    ]
    for part, by_h in result.metrics.items():
        if part == "linear_baseline":
            continue
        for horizon, vals in by_h.items():
            for o, name in enumerate(s["output_names"]):
                lines.append(
                    f"| {part} | {horizon.replace('_', '-')} | {name} | {vals['rmse'][o]:.5g} | "
                    f"{vals['nrmse'][o]:.4f} | {vals['fit'][o]:.2f} |"
                )
    baseline = _baseline_text(result)
    if baseline is not None:
        lines += ["", "## Best linear model", "", baseline]
    lines += [
        "",
        f"## Residual analysis ({'validation' if test is not None else 'hold-out'} data, "
        "one-step-ahead residuals)",
        "",
        "```",
        resid.verdict(),
        "```",
        "",
        "![compare](compare.png)",
        "",
        "![residuals](residuals.png)",
        "",
    ]
    return "\n".join(lines)


def _identify(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._identify import identify
    from ._io import save_model
    from ._predict import prediction_metrics
    from ._resid import compare, plot_residuals, residual_analysis

    train = _read(args.train, args, "training data")
    test = _read(args.validation, args, "validation data") if args.validation else None
    os.makedirs(args.out, exist_ok=True)
    print(f"jaxdrn identify: {_describe(train)}", file=sys.stderr, flush=True)
    kw = {}
    for name in ("hidden", "orders", "ensemble", "epochs", "holdout", "seed", "training",
                 "regularisation", "linear_init", "committee"):  # fmt: skip
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    if args.output_margin is not None:
        kw["output_margin"] = None if args.output_margin == "none" else args.output_margin
    try:
        result = identify(train, validation=test, progress=not args.quiet, **kw)
    except (ValueError, TypeError) as err:
        raise SystemExit(f"jaxdrn: error: {err}") from None
    model = result.model
    save_model(os.path.join(args.out, "model.jaxdrn"), model)
    scored = test if test is not None else train.split(1.0 - result.settings["holdout"])[1]
    resid = residual_analysis(model, scored, k=1)
    fig = plot_residuals(resid, os.path.join(args.out, "residuals.png"))
    plt.close(fig)
    fig, _ = compare(model, scored, path=os.path.join(args.out, "compare.png"))
    plt.close(fig)
    out = {
        "candidates": result.candidates,
        "chosen": result.chosen,
        "settings": result.settings,
        "seconds": result.seconds,
        "metrics": result.metrics,
        "residuals": {
            "white": resid.white,
            "independent": resid.independent,
            "autocorrelation_lags_outside": resid.auto_outside,
            "cross_correlation_lags_outside": resid.cross_outside,
        },
    }
    if test is not None:
        out["validation"] = _jsonable(prediction_metrics(model, test))
    with open(os.path.join(args.out, "metrics.json"), "w") as f:
        json.dump(out, f, indent=1)
    with open(os.path.join(args.out, "report.md"), "w") as f:
        f.write(_report(result, train, test, resid))
    if test is not None:
        print(_metrics_text("validation (free run)", train.output_names, out["validation"]))
    print(f"wrote {args.out}/model.jaxdrn, metrics.json, report.md, compare.png, residuals.png")
    return 0


def _evaluate(args) -> int:
    from ._io import load_model
    from ._predict import prediction_metrics

    try:
        model = load_model(args.model)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"jaxdrn: error: model: {err}") from None
    data = _read(args.data, args, "data")
    horizons = [1, math.inf] if args.k is None else sorted({1, args.k, math.inf})
    out = {"model": os.fspath(args.model), "data": os.fspath(args.data), "horizons": {}}
    try:
        for k in horizons:
            label = "free_run" if k == math.inf else f"k={k}"
            m = _jsonable(prediction_metrics(model, data, k))
            out["horizons"][label] = m
            title = "free run" if k == math.inf else f"{k}-step-ahead"
            print(_metrics_text(title, data.output_names, m))
    except ValueError as err:
        raise SystemExit(f"jaxdrn: error: {err}") from None
    path = args.out or os.path.splitext(os.fspath(args.data))[0] + ".metrics.json"
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {path}")
    return 0


def parser() -> argparse.ArgumentParser:
    """The argument parser of the `jaxdrn` command."""
    p = argparse.ArgumentParser(prog="jaxdrn", description="Identify dynamic systems with DRNs.")
    sub = p.add_subparsers(dest="command", required=True)
    pi = sub.add_parser("identify", help="identify a DRN from a CSV log")
    pi.add_argument("train", help="training CSV file")
    _data_args(pi)
    pi.add_argument("--validation", default=None, help="test CSV file (reported, never used)")
    pi.add_argument("--out", default="jaxdrn-out", help="output folder (default jaxdrn-out)")
    pi.add_argument("--hidden", type=_ints, default=None, help="hidden sizes to try, e.g. 4,10")
    pi.add_argument("--orders", type=_orders, default=None, help="delay orders, e.g. 2:2,3:3")
    pi.add_argument("--ensemble", type=int, default=None, help="initialisations per candidate")
    pi.add_argument("--epochs", type=int, default=None, help="most epochs per candidate")
    pi.add_argument("--holdout", type=float, default=None, help="hold-out share (default 0.2)")
    pi.add_argument("--seed", type=int, default=None, help="seed of the initialisations")
    pi.add_argument(
        "--training", choices=("open-closed", "closed"), default=None,
        help="open-loop warm start then closed loop (default), or closed loop only",
    )  # fmt: skip
    pi.add_argument(
        "--regularisation", type=_regularisation, default=None,
        help="'bayes' (trainbr) or a weight decay; default none (early stopping only)",
    )  # fmt: skip
    pi.add_argument(
        "--linear-init", type=float, default=None,
        help="share of members started from the best ARX model (default 0.5; 0: all random)",
    )  # fmt: skip
    pi.add_argument(
        "--output-margin", type=_margin, default=None,
        help="outputs saturate at the training range widened by this share each side, and "
        "members that leave it on the stress run are not chosen (default 0.5; 'none': off)",
    )  # fmt: skip
    pi.add_argument(
        "--committee", type=int, default=None,
        help="deliver the average of up to this many of the chosen candidate's best members "
        "where that scores better on the hold-out part (default 1: the best member)",
    )  # fmt: skip
    pi.add_argument("--quiet", action="store_true", help="no progress lines")
    pe = sub.add_parser("evaluate", help="score a saved model on a CSV log")
    pe.add_argument("model", help="model file written by jaxdrn identify")
    pe.add_argument("data", help="CSV file")
    _data_args(pe)
    pe.add_argument("--k", type=_horizon, default=None, help="also a K-step-ahead prediction")
    pe.add_argument("--out", default=None, help="metrics JSON (default DATA.metrics.json)")
    return p


def main(argv=None) -> int:
    """Run the `jaxdrn` command.

    **Arguments:**

    - `argv`: the arguments (default `sys.argv[1:]`).

    **Returns:** the exit status.
    """
    args = parser().parse_args(argv)
    if not args.float32:
        import jax

        jax.config.update("jax_enable_x64", True)
    if not args.no_compile_cache:
        from ._compile import enable_compile_cache

        enable_compile_cache()
    t0 = time.perf_counter()
    status = _identify(args) if args.command == "identify" else _evaluate(args)
    print(f"done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
